"""Tool commands: ``bench`` (performance figures) and ``diagrams`` (SVG pictures of the Drake
diagrams).  Library modules are imported inside the commands (see :mod:`.common`)."""

from __future__ import annotations

from ..bench.variants import RTI_TIGHTENING, SOLVERS
from .common import (UsageError, UserError, check_output_dir, check_output_file, horizon_arg, int_range, laps_arg,
                     positive_int, seed_arg, single_thread, write_json)


def cmd_bench(args):
    single_thread()  # BLAS/OpenMP/torch threads = 1 before numpy loads
    check_output_file(args.json, "--json")
    from ..bench import runner as bench
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    bad = [s for s in solvers if s not in bench.SOLVERS]
    if bad or not solvers:
        raise UsageError(f"unknown solver(s) {', '.join(bad) or '(none)'}; choose from {', '.join(bench.SOLVERS)}")
    result = bench.run_bench(solvers=solvers, horizon=args.horizon, laps=args.laps, steps=args.steps,
                             seed=args.seed, meta_train=not args.no_meta_train)
    write_json(args.json, result)


def cmd_diagrams(args):
    check_output_dir(args.out, "--out")
    check_output_file(args.json, "--json")
    from ..analysis import diagram_pictures as pics
    try:
        paths = pics.write_svgs(args.out, max_depth=args.max_depth)
    except pics.DotNotFound as e:
        raise UserError(str(e)) from None
    except OSError as e:
        raise UserError(f"cannot write to {args.out}: {e.strerror or e}") from None
    for path in paths:
        print(f"wrote {path}")
    write_json(args.json, {"diagrams": [{"name": p.stem, "svg": str(p)} for p in paths],
                           "max_depth": args.max_depth})


def add_bench(sub):
    p = sub.add_parser("bench", help="performance figures: MPCC solvers side by side on one closed-loop lap, "
                                     "BLR update, meta-training")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    p.add_argument("--solvers", default=",".join(SOLVERS),
                   help=f"comma-separated subset of {','.join(SOLVERS)} "
                        "(default: all; snopt_full: SNOPT from the shifted plan, without the 2 RTI QPs "
                        "that warm-start the default; rti_tight: RTI with the track "
                        f"band narrowed by {1e3 * RTI_TIGHTENING:g} mm; casadi_ipopt_warm: CasADi's IPOPT "
                        "with its warm start; casadi_rti: an SQP-RTI in CasADi (one OSQP QP per step); "
                        "mmpc_*: the main job's controller, `metampc race`'s MMPC on the unseen tire at its "
                        "default horizon and laps (mmpc_rti_fast: its default with the fast extra, mmpc_rti: "
                        "without); rti, mmpc_rti: the RTI QP by Clarabel, the model in numpy; rti_piqp, "
                        "mmpc_rti_piqp: the RTI QP by PIQP; rti_fast, mmpc_rti_fast: and the model compiled by "
                        "numba; the casadi, piqp and numba variants are skipped when the package is not "
                        "installed)")
    p.add_argument("--horizon", type=horizon_arg, default=30, metavar="N",
                   help="MPCC stages of the ground-truth variants, 2..200 (default 30)")
    p.add_argument("--laps", type=laps_arg, default=None,
                   help="1..20 (default: 1 for the ground-truth variants, the main job's 2 for the mmpc_* ones)")
    p.add_argument("--steps", type=positive_int, metavar="K",
                   help="stop after K control steps (1/30 s each) instead of the laps")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument("--no-meta-train", action="store_true", help="skip the meta-training timings")
    p.set_defaults(func=cmd_bench)


def add_diagrams(sub):
    p = sub.add_parser("diagrams", help="render the Drake diagrams to SVG with Graphviz's dot "
                                        "(docs/diagrams/*.svg)")
    p.add_argument("--out", metavar="DIR", default="docs/diagrams", help="default docs/diagrams")
    p.add_argument("--max-depth", type=int_range(1, 10), default=1, metavar="D",
                   help="depth of nested diagrams to expand, 1..10 (default 1)")
    p.add_argument("--json", metavar="PATH", help="write the list of pictures as JSON here")
    p.set_defaults(func=cmd_diagrams)
