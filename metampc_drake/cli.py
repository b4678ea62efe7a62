"""Command line ``metampc`` (also ``python -m metampc_drake``); DESIGN §4.

Every subcommand takes ``--json PATH`` for its figures.  Bad arguments exit 2 with a message
(argparse); bad input files (checkpoints, datasets) exit 1 with a one-line message naming the
problem, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from .bench_variants import RTI_TIGHTENING, SOLVERS as BENCH_SOLVERS
from .defaults import GRIP_FORGETTING, RTI_QP_FORMS, SHIPPED, SHIPPED_DATASET, UNSEEN_TIRE, data_path

METHODS = ("cosine", "mmpc", "mmpc-gp", "alpaca")
__all__ = ["GRIP_FORGETTING", "SHIPPED", "SHIPPED_DATASET", "UNSEEN_TIRE", "data_path", "main"]


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit status 1."""


def _single_thread():
    """BLAS/OpenMP/torch to one thread inside MPC processes (oversubscription on 2 cores costs 10×)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import torch
    torch.set_num_threads(1)


def _positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def _finite_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def _positive_float(text):
    value = _finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def _nonnegative_float(text):
    value = _finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be ≥ 0, got {value}")
    return value


def _forgetting_arg(text):
    value = _finite_float(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {value}")
    return value


def _write_json(path, payload):
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    os.replace(tmp, path)
    print(f"wrote {path}")


def _load_model(path):
    from .features.checkpoint import CheckpointError, feature_model_from_checkpoint, load_checkpoint
    try:
        return feature_model_from_checkpoint(load_checkpoint(path))
    except CheckpointError as e:
        raise UserError(str(e)) from None


def _load_mountain_car_data(path):
    from .experiments import mountain_car as exp
    try:
        return exp.load_dataset(path)
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"cannot load dataset {path}: {e}") from None


def _collected_or_shipped(args):
    from .experiments import mountain_car as exp
    from .models import mountain_car as mc
    if args.data:
        return _load_mountain_car_data(args.data)
    if args.collect:
        return exp.collect(mc.TRAIN_THETA1, solver=args.solver)
    return _load_mountain_car_data(data_path(SHIPPED_DATASET))


# ----------------------------------------------------------------------------- subcommands

def cmd_collect(args):
    from .experiments import mountain_car as exp
    from .models import mountain_car as mc
    data = exp.collect(mc.TRAIN_THETA1, seed0=args.seed, solver=args.solver)
    exp.save_dataset(data, args.out)
    summary = {"tasks": [{"theta1": t["theta1"], "seed": t["seed"], "points": len(t["y"]), "steps": t["steps"]}
                         for t in data["tasks"]], "out": str(args.out)}
    print(f"collected {len(data['tasks'])} tasks -> {args.out}")
    _write_json(args.json, summary)


def cmd_meta_train(args):
    from .experiments import mountain_car as exp
    from .features.checkpoint import save_checkpoint
    from .features.training import meta_train
    t0 = time.perf_counter()
    if args.system == "race-car":
        # 14 single-output tasks (7 front + 7 rear) over one basis -> 2-output checkpoint (experiments/tires.py)
        from .experiments import tires
        if args.method not in tires.METHODS:
            raise UserError(f"--system race-car supports --method {', '.join(tires.METHODS)}, not {args.method}")
        if args.data:
            try:
                data = tires.load_tire_data(args.data)
            except (OSError, ValueError, KeyError) as e:
                raise UserError(f"cannot load dataset {args.data}: {e}") from None
        elif args.collect:
            data = tires.collect_tire_data(seed0=args.seed, solver=args.solver, progress=not args.quiet)
        else:
            data = tires.load_tire_data(data_path("race_car_tire_tasks.npz"))
        ckpt = tires.meta_train_tires(data, args.method, num_features=args.features, seed=args.seed,
                                      prior_spread=args.prior_spread, progress=not args.quiet)
    else:
        data = _collected_or_shipped(args)
        ckpt = meta_train(exp.training_tasks(data), args.method, num_features=args.features, seed=args.seed,
                          system=args.system, progress=not args.quiet, prior_spread=args.prior_spread)
    save_checkpoint(ckpt, args.out)
    info = ckpt["training"]
    summary = {"method": args.method, "system": args.system, "features": int(ckpt["num_features"]),
               "seed": args.seed, "steps": int(info["steps"]), "final_loss": float(info["final_loss"]),
               "seconds": float(info["seconds"]), "param_count": int(info["param_count"]),
               "wall_seconds": time.perf_counter() - t0, "out": str(args.out)}
    print(f"{args.method}: {summary['steps']} steps, final loss {summary['final_loss']:.4f}, "
          f"{summary['param_count']} parameters, {summary['seconds']:.1f} s -> {args.out}")
    _write_json(args.json, summary)


def cmd_collect_tires(args):
    _single_thread()  # numpy/torch are not loaded yet at this point
    from .experiments import tires
    data = tires.collect_tire_data(seed0=args.seed, points_per_task=args.points, solver=args.solver,
                                   progress=not args.quiet)
    tires.save_tire_data(data, args.out)
    summary = {"tasks": [{"tires": t["tires"].tolist(), "seed": t["seed"], "points": int(len(t["s"])),
                          "steps": int(len(t["t"])), "valid_steps": t["valid"], "progress_m": t["lap_progress_m"]}
                         for t in data["tasks"]], "info": data["info"], "out": str(args.out)}
    print(f"collected {len(data['tasks'])} tire tasks x {args.points} points -> {args.out}")
    _write_json(args.json, summary)


def cmd_elbo_landscape(args):
    import numpy as np
    from .features.objectives import neg_elbo_cosine_landscape
    from .models import mountain_car as mc
    if args.num < 2:
        raise UserError("--num must be at least 2")
    if args.sigma_max <= args.sigma_min:
        raise UserError("--sigma-max must be greater than --sigma-min")
    data = _collected_or_shipped(args)
    tasks = [(t["X"], t["y"]) for t in data["tasks"]]
    sigma = np.linspace(args.sigma_min, args.sigma_max, args.num)
    neg = neg_elbo_cosine_landscape(tasks, sigma, mc.TS, prior_var=args.prior_var, noise_var=args.noise_std**2)
    order = np.argsort(neg)
    minima = sorted(float(sigma[i]) for i in order[:2])
    payload = {"sigma": sigma.tolist(), "neg_elbo": neg.tolist(), "argmin_negative": float(sigma[sigma < 0][np.argmin(neg[sigma < 0])]) if np.any(sigma < 0) else None,
               "argmin_positive": float(sigma[sigma > 0][np.argmin(neg[sigma > 0])]) if np.any(sigma > 0) else None,
               "prior_var": args.prior_var, "noise_std": args.noise_std, "tasks": len(tasks)}
    print(f"-ELBO minima at sigma = {payload['argmin_negative']}, {payload['argmin_positive']} (two lowest: {minima})")
    _write_json(args.json, payload)
    if args.plot:
        from .plotting import plot_elbo_landscape
        plot_elbo_landscape(payload, args.plot)
        print(f"wrote {args.plot}")


def cmd_mountain_car(args):
    from .experiments import mountain_car as exp
    ckpt = args.checkpoint or data_path(SHIPPED["mountain-car"]["mmpc"])
    model = _load_model(ckpt)
    if model.features.input_dim != 1 or model.output_dim != 1:
        raise UserError(f"{ckpt}: not a mountain-car checkpoint (input_dim {model.features.input_dim}, "
                        f"output_dim {model.output_dim}; expected 1 and 1)")
    result = exp.evaluate(model, args.theta1, seed=args.seed, realizations=args.realizations,
                          solver=args.solver, horizon=args.horizon, noise=args.noise)
    result["checkpoint"] = str(ckpt)
    cl = result["closed_loop"]
    steps = ", ".join(f"{r['steps']}/{r['steps_perfect_model']}" for r in result["realizations"])
    print(f"theta1 = {args.theta1} ({args.realizations} noise realizations): residual RMSE "
          f"{result['residual_rmse']:.5f} ({100 * result['residual_rmse'] / result['residual_peak']:.2f} % of peak "
          f"{result['residual_peak']:.4f}), ±2σ coverage {100 * result['coverage_2sigma']:.1f} %; closed loop "
          f"{'reached the goal every time' if cl['reached_goal'] else 'did NOT always reach the goal'}, "
          f"steps MMPC/perfect model: {steps} (worst ratio {cl['max_step_ratio']})")
    _write_json(args.json, result)
    if args.plot:
        from .plotting import plot_mountain_car
        plot_mountain_car(result, args.plot)
        print(f"wrote {args.plot}")


def _tire_arg(text):
    parts = text.split(",")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(v == v and abs(v) != float("inf") and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected three positive numbers B,C,D, got {text!r}")
    return values


def _load_track(path):
    from .models.track import Track, TrackError
    if path is None:
        return Track.paper()
    try:
        return Track.from_orca_json(path)
    except (TrackError, ValueError, FloatingPointError) as e:  # geometry failures too, named
        raise UserError(str(e) if isinstance(e, TrackError) else f"track {path}: degenerate geometry: {e}") from None


def _race_meshcat(args):
    """A recording Meshcat for ``--meshcat`` / ``--meshcat-html``, else None."""
    if not (args.meshcat or args.meshcat_html):
        return None
    if args.meshcat_html and Path(args.meshcat_html).is_dir():
        raise UserError(f"--meshcat-html {args.meshcat_html}: is a directory")
    from pydrake.geometry import Meshcat
    from .systems.race_visualizer import start_recording
    try:
        meshcat = Meshcat()
    except RuntimeError as e:
        raise UserError(f"cannot start Meshcat: {e}") from None
    if args.meshcat:
        print(f"Meshcat: watch the race at {meshcat.web_url()}", flush=True)
    start_recording(meshcat)
    return meshcat


def _finish_meshcat(meshcat, args):
    """Publish the replay; write ``--meshcat-html``; with ``--meshcat`` on a terminal, wait for Enter."""
    from .systems.race_visualizer import publish_recording, save_html
    if args.meshcat_html:
        try:
            save_html(meshcat, args.meshcat_html)
        except OSError as e:
            raise UserError(f"cannot write --meshcat-html {args.meshcat_html}: {e.strerror or e}") from None
        print(f"wrote {args.meshcat_html}")
    else:
        publish_recording(meshcat)
    if args.meshcat and sys.stdin.isatty():
        input(f"Meshcat replay at {meshcat.web_url()}; press Enter to quit ")


def race_config(args, **fields):
    """The :class:`RaceConfig` of ``race``/``evaluate`` arguments (``fields``: the rest)."""
    from .experiments.race_config import RaceConfig
    return RaceConfig(track=args.track, tire=tuple(args.tire), grip_change=args.grip_change, forgetting=args.forgetting,
                      solver=args.solver, horizon=args.horizon, rti_qp=args.rti_qp, rti_tightening=args.rti_tightening,
                      **fields)


def cmd_race(args):
    from .experiments import race as exp
    track = _load_track(args.track)
    config = race_config(args, laps=args.laps, seed=args.seed)
    model = None
    if args.controller in exp.LEARNED:
        ckpt = args.checkpoint or data_path(SHIPPED["race-car"][args.controller])
        model = _load_model(ckpt)
        if model.output_dim != 2 or model.features.input_dim != 1:
            raise UserError(f"{ckpt}: not a race-car tire checkpoint (input_dim {model.features.input_dim}, "
                            f"output_dim {model.output_dim}; expected 1 and 2)")
    elif args.checkpoint:
        raise UserError(f"--checkpoint is for the learning controllers ({', '.join(exp.LEARNED)})")
    _check_rti_options(args)
    meshcat = _race_meshcat(args)
    result, run = exp.race(args.controller, config, model=model, track=track, meshcat=meshcat)
    laps = ", ".join(f"{t:.2f} s" for t in result["lap_times"]) or "none"
    ms = result["solve_ms"] or {}
    print(f"{args.controller} on {track.name} ({track.length:.2f} m): "
          f"{'completed' if result['completed'] else 'did NOT complete'} {result['laps_completed']}/{args.laps} laps "
          f"[{laps}], peak speed {result['peak_speed']:.2f} m/s, max boundary violation "
          f"{result['max_boundary_violation_m']:.4f} m, solve ms median {ms.get('median', float('nan')):.1f} "
          f"p95 {ms.get('p95', float('nan')):.1f} max {ms.get('max', float('nan')):.1f}, "
          f"{result['solver_failures']} solver failures")
    if result["rmse_vs_ground_truth"] is not None:
        print(f"first-lap RMSE vs ground truth: {result['rmse_vs_ground_truth']:.4f} m at equal progress, "
              f"{result['rmse_vs_ground_truth_time']:.4f} m at equal time")
    for ev in (result.get("grip") or {}).get("changes", []):
        rec = (f"not within the {ev['observed_s']:.2f} s observed" if ev["recovery_s"] is None
               else f"{ev['recovery_s']:.2f} s")
        pre = "n/a" if ev["pre_error_N"] is None else f"{ev['pre_error_N']:.4f} N"
        print(f"grip -> {ev['grip_to']:g} at t = {ev['t_s']:.2f} s: tire error before {pre}, back within 2x after {rec}")
    _write_json(args.json, result)
    if args.plot:
        from .plotting import plot_grip_change, plot_race
        (plot_grip_change if config.grip_change is not None else plot_race)(track, run, result, args.plot)
        print(f"wrote {args.plot}")
    if meshcat is not None:
        _finish_meshcat(meshcat, args)


def cmd_diagrams(args):
    from . import diagram_pictures as pics
    try:
        paths = pics.write_svgs(args.out, max_depth=args.max_depth)
    except pics.DotNotFound as e:
        raise UserError(str(e)) from None
    except OSError as e:
        raise UserError(f"cannot write to {args.out}: {e.strerror or e}") from None
    for path in paths:
        print(f"wrote {path}")
    _write_json(args.json, {"diagrams": [{"name": p.stem, "svg": str(p)} for p in paths],
                            "max_depth": args.max_depth})


def _methods_arg(text):
    from .experiments.race import CONTROLLERS
    methods = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in methods if m not in CONTROLLERS]
    if bad or not methods:
        raise argparse.ArgumentTypeError(f"unknown method(s) {', '.join(bad) or '(none)'}; "
                                         f"choose from {', '.join(CONTROLLERS)}")
    return methods


def _check_rti_options(args):
    if args.rti_qp != "auto" and args.solver != "rti":
        raise UserError(f"--rti-qp {args.rti_qp} is for --solver rti (got --solver {args.solver})")
    if args.rti_tightening and args.solver != "rti":
        raise UserError(f"--rti-tightening is for --solver rti (got --solver {args.solver})")


def cmd_evaluate(args):
    from .experiments import evaluate as ev
    _check_rti_options(args)
    if args.track:
        _load_track(args.track)  # a clear error before any worker starts
    ckpts = {}
    for item in args.checkpoint or []:
        name, _, path = item.partition("=")
        if not path:
            raise UserError(f"--checkpoint takes METHOD=PATH, got {item!r}")
        _load_model(path)
        ckpts[name] = path
    try:
        config = ev.evaluation_config(args.methods, race_config(args, laps=1, seed=args.seed, time_limit=args.time_limit),
                                      ckpts)
        summary = ev.evaluate(config, args.realizations, args.out, workers=args.workers,
                              scheduler=args.scheduler, progress=not args.quiet)
    except ev.EvaluationError as e:
        raise UserError(str(e)) from None
    for name, entry in summary["methods"].items():
        if name == "ground-truth":
            print(f"{name:>12}: n {entry['n']}, lap 1 median {entry['lap_time_s']['median']:.3f} s")
            continue
        paper = entry["paper"]
        print(f"{name:>12}: n {entry['n_rmse']}/{entry['n']}, RMSE median {entry['median'] or float('nan'):.4f} m "
              f"IQR [{entry['q1'] or float('nan'):.4f}, {entry['q3'] or float('nan'):.4f}]"
              + (f" (paper {paper['median']:.4f})" if paper else "")
              + f", solver failures {entry['solver_failures']}")
    print(f"wall time {summary['wall_time_s']:.0f} s for {summary['computed']} realizations ({summary['engine']}, "
          f"{args.workers} workers); wrote {Path(args.out) / 'summary.json'}")
    _write_json(args.json, summary)


def cmd_bench(args):
    _single_thread()  # BLAS/OpenMP/torch threads = 1 before numpy loads
    from . import bench
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    bad = [s for s in solvers if s not in bench.SOLVERS]
    if bad:
        raise UserError(f"unknown solver(s) {', '.join(bad)}; choose from {', '.join(bench.SOLVERS)}")
    result = bench.run_bench(solvers=solvers, horizon=args.horizon, laps=args.laps, steps=args.steps,
                             seed=args.seed, meta_train=not args.no_meta_train)
    _write_json(args.json, result)


def cmd_figures(args):
    _single_thread()  # numpy/torch are not loaded yet at this point
    from .figures import FigureConfig, FigureInputError, make_figures
    overrides = {"seed": args.seed} if args.solver is None else {"seed": args.seed, "solver": args.solver}
    config = FigureConfig.quick(**overrides) if args.quick else FigureConfig(**overrides)
    try:
        manifest = make_figures(args.out, quick=args.quick, evaluate_dir=args.evaluate_dir, config=config,
                                only=None if args.only is None else [n.strip() for n in args.only.split(",")])
    except FigureInputError as e:
        raise UserError(str(e)) from None
    print(f"{len(manifest['figures'])} figures in {args.out} ({manifest['seconds']:.0f} s)"
          + "".join(f"; skipped {name}: {why}" for name, why in manifest["skipped"].items()))
    _write_json(args.json, manifest)


# ----------------------------------------------------------------------------- parser

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="metampc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(p, solvers=("snopt", "ipopt")):
        p.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
        p.add_argument("--solver", choices=solvers, default="snopt",
                       help="snopt or ipopt: the full NLP" + (", rti: one QP per step (real-time iteration)"
                                                              if "rti" in solvers else "") + " (default snopt)")

    def _rti_tightening_arg(p, what="the controller's track band"):
        p.add_argument("--rti-tightening", type=_nonnegative_float, default=0.0, metavar="M",
                       help=f"with --solver rti, narrow {what} by M metres on each side (the "
                            f"violation is still measured against the nominal margin; {RTI_TIGHTENING} kept "
                            "the ground-truth RTI within the NLP's violation: README, \"Real-time "
                            "figures\"; default 0)")

    def _rti_qp_arg(p, what="of the controller"):
        p.add_argument("--rti-qp", choices=RTI_QP_FORMS, default="auto",
                       help=f"with --solver rti, the QP form {what}: deviation (Δ = z − z̄, solved to "
                            "its tolerance), plan (the plan's variables, whose interior point stops "
                            "early), auto (deviation for the ground truth, plan for the others: "
                            "README, \"Real-time figures\"; default)")

    p = sub.add_parser("collect", help="collect mountain-car meta-training data with the perfect-model MPC")
    p.add_argument("--out", required=True, metavar="NPZ")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the first task (task i uses seed+i)")
    common(p)
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("collect-tires", help="collect race-car tire (slip, force) data: nominal MPCC, 7 tasks, 1 lap")
    p.add_argument("--out", required=True, metavar="NPZ")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the first task (task i uses seed+i)")
    p.add_argument("--points", type=_positive_int, default=200, help="samples per task (default 200)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    p.add_argument("--solver", choices=("snopt", "ipopt", "rti"), default="rti",
                   help="MPCC solver (default rti, as for the shipped dataset)")
    p.set_defaults(func=cmd_collect_tires)

    p = sub.add_parser("meta-train", help="meta-train features and write a checkpoint")
    p.add_argument("--system", choices=("mountain-car", "race-car"), default="mountain-car")
    p.add_argument("--method", choices=METHODS, default="mmpc")
    p.add_argument("--features", type=_positive_int, default=4, metavar="E", help="number of basis functions E")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="CKPT")
    p.add_argument("--data", metavar="NPZ", help="dataset from `metampc collect` (default: the shipped one)")
    p.add_argument("--collect", action="store_true", help="collect the data afresh by simulation instead")
    p.add_argument("--prior-spread", type=_positive_float, default=4.0, metavar="K",
                   help="widen the between-task spread of the online prior by K (std factor; default 4)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    common(p)
    p.set_defaults(func=cmd_meta_train)

    p = sub.add_parser("elbo-landscape", help="-ELBO of the known cosine basis over its frequency sigma")
    p.add_argument("--sigma-min", type=_finite_float, default=-5.0)
    p.add_argument("--sigma-max", type=_finite_float, default=5.0)
    p.add_argument("--num", type=_positive_int, default=201)
    p.add_argument("--prior-var", type=_finite_float, default=1.0, help="prior variance λ of α (fixed)")
    p.add_argument("--noise-std", type=_finite_float, default=0.001, help="noise std σ_w (fixed)")
    p.add_argument("--data", metavar="NPZ")
    p.add_argument("--collect", action="store_true")
    p.add_argument("--plot", metavar="PNG")
    common(p)
    p.set_defaults(func=cmd_elbo_landscape)

    p = sub.add_parser("mountain-car", help="residual prediction and closed-loop MMPC on one test slope")
    p.add_argument("--checkpoint", metavar="CKPT", help="default: the shipped MMPC (SoR, E = 4) checkpoint")
    p.add_argument("--theta1", type=_finite_float, default=1.3)
    p.add_argument("--seed", type=int, default=100, help="noise seed of the first realization")
    p.add_argument("--realizations", type=_positive_int, default=10, metavar="R",
                   help="noise realizations (seeds seed..seed+R-1); residual figures pool them")
    p.add_argument("--noise", choices=("evidence", "meta"), default="evidence",
                   help="σ² of the residual prediction: re-estimated on the task by type-II ML (default) "
                        "or the meta-trained one")
    p.add_argument("--horizon", type=_positive_int, default=40)
    p.add_argument("--plot", metavar="PNG")
    common(p)
    p.set_defaults(func=cmd_mountain_car)

    p = sub.add_parser("race", help="race the miniature car with an MPCC on a track (the main job: "
                                    "`metampc race` races an unseen tire with MMPC from the shipped checkpoint)")
    p.add_argument("--controller", choices=("ground-truth", "nominal", "mmpc", "mmpc-gp", "alpaca"),
                   default="mmpc",
                   help="ground-truth: perfect tire knowledge; nominal: the base tire, no learning; "
                        "mmpc, mmpc-gp, alpaca: meta-trained tire features adapted online by BLR")
    p.add_argument("--checkpoint", metavar="CKPT", help="tire checkpoint of a learning controller "
                                                        "(default: the shipped one of that method)")
    p.add_argument("--track", metavar="JSON", help="track in the ORCA format {X,Y,X_i,Y_i,X_o,Y_o} "
                                                   "(default: the paper's track)")
    p.add_argument("--tire", type=_tire_arg, metavar="B,C,D", default=list(UNSEEN_TIRE),
                   help="rear Pacejka tire of the plant (front: same B, C and D·l_r/l_f); default: "
                        f"{','.join(map(str, UNSEEN_TIRE))}, the base tire with B, C, D × 1.2, none of the "
                        "7 meta-training tasks")
    p.add_argument("--grip-change", type=_positive_float, metavar="F",
                   help="scale tire D by F over the second half of every lap (paper: 0.64)")
    p.add_argument("--laps", type=_positive_int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=_positive_int, metavar="N", help="MPCC horizon (default: the MPCC's)")
    p.add_argument("--plot", metavar="PNG", default="out/race.png", help="default out/race.png")
    p.add_argument("--forgetting", type=_forgetting_arg, metavar="LAMBDA",
                   help=f"forgetting factor of the tire BLR per 120 Hz update, in (0, 1] (default 1, no "
                        f"forgetting; with --grip-change {GRIP_FORGETTING}: a memory of about 10 samples)")
    p.add_argument("--meshcat", action="store_true", help="show the race live in Drake's Meshcat (prints its URL)")
    p.add_argument("--meshcat-html", metavar="FILE",
                   help="save a recorded Meshcat replay of the race as a self-contained HTML file")
    _rti_qp_arg(p)
    _rti_tightening_arg(p)
    common(p, solvers=("snopt", "ipopt", "rti"))
    p.set_defaults(func=cmd_race, json="out/race.json")

    p = sub.add_parser("evaluate", help="Monte Carlo over noise realizations: first-lap RMSE of each "
                                        "controller w.r.t. the ground-truth MPCC (paper Fig. car_lap_rmse)")
    p.add_argument("--realizations", type=_positive_int, default=20, metavar="N",
                   help="noise seeds seed..seed+N-1 (default 20)")
    p.add_argument("--methods", type=_methods_arg, default=["ground-truth", "nominal", "mmpc", "mmpc-gp", "alpaca"],
                   metavar="A,B,...", help="default ground-truth,nominal,mmpc,mmpc-gp,alpaca")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="K", help="local processes (default 1)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler (e.g. tcp://host:8786): run there")
    p.add_argument("--tire", type=_tire_arg, metavar="B,C,D", default=list(UNSEEN_TIRE),
                   help="rear tire of the plant (default: the unseen tire of `metampc race`)")
    p.add_argument("--grip-change", type=_positive_float, metavar="F")
    p.add_argument("--track", metavar="JSON")
    p.add_argument("--checkpoint", action="append", metavar="METHOD=CKPT", help="override a shipped checkpoint")
    p.add_argument("--forgetting", type=_forgetting_arg, metavar="LAMBDA",
                   help=f"tire BLR forgetting factor (default 1; with --grip-change {GRIP_FORGETTING})")
    p.add_argument("--seed", type=int, default=0, help="first noise seed (default 0)")
    p.add_argument("--horizon", type=_positive_int, metavar="N")
    p.add_argument("--time-limit", type=_positive_float, metavar="S",
                   help="stop every race after S simulated seconds (quick checks: an unfinished lap has no RMSE)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _rti_qp_arg(p, "of the compared controllers (the ground-truth reference keeps deviation)")
    _rti_tightening_arg(p, "the compared controllers' track band (not the ground-truth reference's)")
    common(p, solvers=("snopt", "ipopt", "rti"))
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("bench", help="performance figures: MPCC solvers side by side on one closed-loop lap, "
                                     "BLR update, meta-training")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    p.add_argument("--solvers", default=",".join(BENCH_SOLVERS),
                   help=f"comma-separated subset of {','.join(BENCH_SOLVERS)} "
                        "(default: all; snopt_full: SNOPT from the shifted plan, without the 2 RTI QPs "
                        "that warm-start the default; rti_absolute: RTI with the QP in the plan's "
                        "variables, as the learned controllers run it; rti_tight: RTI with the track "
                        f"band narrowed by {1e3 * RTI_TIGHTENING:g} mm; casadi_ipopt is skipped when casadi "
                        "is not installed)")
    p.add_argument("--horizon", type=_positive_int, default=30, metavar="N", help="MPCC stages (default 30)")
    p.add_argument("--laps", type=_positive_int, default=1)
    p.add_argument("--steps", type=_positive_int, metavar="K",
                   help="stop after K control steps (1/30 s each) instead of the laps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-meta-train", action="store_true", help="skip the meta-training timings")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("diagrams", help="render the Drake diagrams to SVG with Graphviz's dot "
                                        "(docs/diagrams/*.svg)")
    p.add_argument("--out", metavar="DIR", default="docs/diagrams", help="default docs/diagrams")
    p.add_argument("--max-depth", type=_positive_int, default=1, metavar="D",
                   help="depth of nested diagrams to expand (default 1)")
    p.add_argument("--json", metavar="PATH", help="write the list of pictures as JSON here")
    p.set_defaults(func=cmd_diagrams)

    p = sub.add_parser("figures", help="regenerate the paper's figures (PNG) from this project's own runs")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNGs and figures.json")
    p.add_argument("--quick", action="store_true",
                   help="fewer points, the RTI solver and a 15-stage MPCC horizon: the whole set in about a minute")
    p.add_argument("--evaluate-dir", metavar="DIR",
                   help="output folder of `metampc evaluate` (its summary.json feeds the RMSE box plot; "
                        "without it that figure is skipped)")
    p.add_argument("--only", metavar="NAME[,NAME]",
                   help="only these figures: mc_trajectories, mc_neg_elbo, mc_residuals, tire_fits, race_laps, "
                        "rmse_boxplot, grip_change (default: all)")
    p.add_argument("--seed", type=int, default=0, help="noise seed of the race runs")
    p.add_argument("--solver", choices=("snopt", "ipopt", "rti"),
                   help="MPCC solver of the race runs (default snopt, rti with --quick)")
    p.add_argument("--json", metavar="PATH", help="also write the manifest (figures.json) here")
    p.set_defaults(func=cmd_figures)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in ("collect", "mountain-car", "race", "evaluate"):
        _single_thread()  # before numpy/torch load their thread pools
    try:
        args.func(args)
    except UserError as e:
        print(f"metampc: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
