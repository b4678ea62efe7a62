"""Mountain-car commands (paper §4.1): ``collect``, ``elbo-landscape``, ``mountain-car``.
Library modules are imported inside the commands (see :mod:`.common`)."""

from __future__ import annotations

import sys

from ..data import SHIPPED, SHIPPED_DATASET, data_path
from .common import (EXIT_NOT_COMPLETED, UsageError, UserError, add_common, check_npz, check_output_file, check_plot,
                     check_seed_range, finite_float, horizon_arg, int_range, load_model, positive_float,
                     realizations_arg, seed_arg, write_json)

#: ``--theta1``: at most this factor times the steepest training slope (paper §4.1: θ1 of the
#: training tasks 0.3..0.6; far beyond, the car is not the one the features were learned for)
THETA1_FACTOR = 10.0


def load_dataset(path):
    from ..experiments import mountain_car as exp
    check_npz(path)
    try:
        return exp.load_dataset(path)
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"cannot load dataset {path}: {e}") from None


def check_data_source(args):
    if args.data and args.collect:
        raise UsageError("--data and --collect exclude each other (load a dataset or simulate one)")


def collected_or_shipped(args):
    """``--data``, else ``--collect`` (simulated afresh), else the shipped dataset."""
    from ..experiments import mountain_car as exp
    from ..models import mountain_car as mc
    if args.data:
        return load_dataset(args.data)
    if args.collect:
        return exp.collect(mc.TRAIN_THETA1, solver=args.solver)
    return load_dataset(data_path(SHIPPED_DATASET))


def cmd_collect(args):
    from ..experiments import mountain_car as exp
    from ..models import mountain_car as mc
    check_seed_range(args.seed, len(mc.TRAIN_THETA1), "tasks")
    check_output_file(args.out, "--out")
    check_output_file(args.json, "--json")
    data = exp.collect(mc.TRAIN_THETA1, seed0=args.seed, solver=args.solver)
    exp.save_dataset(data, args.out)
    summary = {"tasks": [{"theta1": t["theta1"], "seed": t["seed"], "points": len(t["y"]), "steps": t["steps"]}
                         for t in data["tasks"]], "out": str(args.out)}
    print(f"collected {len(data['tasks'])} tasks -> {args.out}")
    write_json(args.json, summary)


def cmd_elbo_landscape(args):
    from ..experiments import mountain_car as exp
    if args.sigma_max <= args.sigma_min:
        raise UsageError("--sigma-max must be greater than --sigma-min")
    check_data_source(args)
    check_output_file(args.json, "--json")
    check_plot(args.plot)
    data = collected_or_shipped(args)
    payload, minima = exp.elbo_landscape(data, args.sigma_min, args.sigma_max, args.num, prior_var=args.prior_var,
                                         noise_std=args.noise_std)
    print(f"-ELBO minima at sigma = {payload['argmin_negative']}, {payload['argmin_positive']} (two lowest: {minima})")
    write_json(args.json, payload)
    if args.plot:
        from ..analysis.plotting import plot_elbo_landscape
        plot_elbo_landscape(payload, args.plot)
        print(f"wrote {args.plot}")


def cmd_mountain_car(args):
    """Exit 3 when the closed loop did not reach the goal in every realization."""
    from ..experiments import mountain_car as exp
    from ..models import mountain_car as mc
    limit = THETA1_FACTOR * max(abs(t) for t in mc.TRAIN_THETA1)
    if abs(args.theta1) > limit:
        raise UsageError(f"--theta1 {args.theta1:g} is implausible: |θ1| ≤ {limit:g} ({THETA1_FACTOR:g} × the "
                         f"steepest training slope {max(mc.TRAIN_THETA1):g})")
    check_seed_range(args.seed, args.realizations, "realizations")
    check_output_file(args.json, "--json")
    check_plot(args.plot)
    ckpt = args.checkpoint or data_path(SHIPPED["mountain-car"]["mmpc"])
    model = load_model(ckpt)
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
    write_json(args.json, result)
    if args.plot:
        from ..analysis.plotting import plot_mountain_car
        plot_mountain_car(result, args.plot)
        print(f"wrote {args.plot}")
    if not cl["reached_goal"]:
        print(f"metampc mountain-car: the closed loop did not always reach the goal (exit {EXIT_NOT_COMPLETED})",
              file=sys.stderr)
        return EXIT_NOT_COMPLETED
    return None


# ----------------------------------------------------------------------------- parsers

def add_collect(sub):
    p = sub.add_parser("collect", help="collect mountain-car meta-training data with the perfect-model MPC")
    p.add_argument("--out", required=True, metavar="NPZ")
    p.add_argument("--seed", type=seed_arg, default=0, help="noise seed of the first task (task i uses seed+i)")
    add_common(p)
    p.set_defaults(func=cmd_collect)


def add_elbo_landscape(sub):
    p = sub.add_parser("elbo-landscape", help="-ELBO of the known cosine basis over its frequency sigma")
    p.add_argument("--sigma-min", type=finite_float, default=-5.0)
    p.add_argument("--sigma-max", type=finite_float, default=5.0)
    p.add_argument("--num", type=int_range(2, 100_000), default=201, help="grid points, 2..100000 (default 201)")
    p.add_argument("--prior-var", type=positive_float, default=1.0, help="prior variance λ of α (fixed)")
    p.add_argument("--noise-std", type=positive_float, default=0.001, help="noise std σ_w (fixed)")
    p.add_argument("--data", metavar="NPZ")
    p.add_argument("--collect", action="store_true")
    p.add_argument("--plot", metavar="PNG")
    add_common(p)
    p.set_defaults(func=cmd_elbo_landscape)


def add_mountain_car(sub):
    p = sub.add_parser("mountain-car", help="residual prediction and closed-loop MMPC on one test slope")
    p.add_argument("--checkpoint", metavar="CKPT", help="default: the shipped MMPC (SoR, E = 4) checkpoint")
    p.add_argument("--theta1", type=finite_float, default=1.3,
                   help=f"test slope, |θ1| ≤ {THETA1_FACTOR:g} × the steepest training slope (default 1.3)")
    p.add_argument("--seed", type=seed_arg, default=100, help="noise seed of the first realization")
    p.add_argument("--realizations", type=realizations_arg, default=10, metavar="R",
                   help="noise realizations (seeds seed..seed+R-1); residual figures pool them")
    p.add_argument("--noise", choices=("evidence", "meta"), default="evidence",
                   help="σ² of the residual prediction: re-estimated on the task by type-II ML (default) "
                        "or the meta-trained one")
    p.add_argument("--horizon", type=horizon_arg, default=40, help="MPC stages, 2..200 (default 40)")
    p.add_argument("--plot", metavar="PNG")
    add_common(p)
    p.set_defaults(func=cmd_mountain_car)
