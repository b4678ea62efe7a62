"""Mountain-car commands (paper §4.1): ``collect``, ``elbo-landscape``, ``mountain-car``.
Library modules are imported inside the commands (see :mod:`.common`)."""

from __future__ import annotations

import math
import sys

from ..data import SHIPPED, SHIPPED_DATASET, data_path
from .common import (EXIT_NOT_COMPLETED, PathRoles, UsageError, UserError, add_common, check_output_file, check_plot,
                     check_seed_range, finite_float, horizon_arg, int_range, load_model, positive_float,
                     realizations_arg, seed_arg, write_json)
from .io import naming, print_wrote

#: ``--theta1``: at most this factor times the steepest training slope (paper §4.1: θ1 of the
#: training tasks 0.3..0.6; far beyond, the car is not the one the features were learned for)
THETA1_FACTOR = 10.0


def load_dataset(path):
    from ..experiments import mountain_car as exp
    from ..experiments.dataset_file import DatasetError
    try:
        return exp.load_dataset(path)
    except DatasetError as e:  # it names the file itself
        raise UserError(f"cannot load dataset {e}") from None


def check_data_source(args):
    if args.data and args.collect:
        raise UsageError("--data and --collect exclude each other (load a dataset or simulate one)")


def data_input(args):
    """The dataset file a command reads: ``--data``, else the shipped one (None with ``--collect``)."""
    return None if args.collect else (args.data or data_path(SHIPPED_DATASET))


def collected_or_shipped(args):
    """``--data``, else ``--collect`` (simulated afresh), else the shipped dataset."""
    from ..experiments import mountain_car as exp
    from ..models import mountain_car as mc
    if args.collect:
        return exp.collect(mc.TRAIN_THETA1, solver=args.solver)
    return load_dataset(data_input(args))


def cmd_collect(args):
    from ..experiments import mountain_car as exp
    from ..models import mountain_car as mc
    check_seed_range(args.seed, len(mc.TRAIN_THETA1), "tasks")
    check_output_file(args.out, "--out")
    check_output_file(args.json, "--json")
    PathRoles().output("--out", args.out).output("--json", args.json).check()
    data = exp.collect(mc.TRAIN_THETA1, seed0=args.seed, solver=args.solver)
    exp.save_dataset(data, args.out)
    summary = {"tasks": [{"theta1": t["theta1"], "seed": t["seed"], "points": len(t["y"]), "steps": t["steps"]}
                         for t in data["tasks"]], "out": str(args.out)}
    wrote = write_json(args.json, summary)
    print(f"collected {len(data['tasks'])} tasks -> {args.out}")
    print_wrote(wrote)


#: the float range in which the −ELBO's terms (σ_w², λ, their logarithms and reciprocals) are finite
#: and not denormal: a noise or prior variance outside it makes every value NaN or ±inf
ELBO_VARIANCE_RANGE = (1e-150, 1e150)


def check_elbo_arguments(args):
    """Refuse (exit 2) ELBO arguments whose −ELBO could not be finite: σ_w² = noise_std² and the
    prior variance λ outside :data:`ELBO_VARIANCE_RANGE`, a σ range whose width or grid step is
    not a finite number."""
    lo, hi = ELBO_VARIANCE_RANGE
    if not math.sqrt(lo) <= args.noise_std <= math.sqrt(hi):
        raise UsageError(f"--noise-std {args.noise_std:g}: its square, the noise variance σ_w², is outside "
                         f"[{lo:g}, {hi:g}], where the −ELBO is a finite number")
    if not lo <= args.prior_var <= hi:
        raise UsageError(f"--prior-var {args.prior_var:g}: the prior variance λ is outside [{lo:g}, {hi:g}], where "
                         "the −ELBO is a finite number")
    if args.sigma_max <= args.sigma_min:
        raise UsageError("--sigma-max must be greater than --sigma-min")
    width = args.sigma_max - args.sigma_min
    if not (math.isfinite(width) and math.isfinite(width / (args.num - 1))):
        raise UsageError(f"--sigma-min {args.sigma_min:g} .. --sigma-max {args.sigma_max:g}: the range's width is "
                         "not a finite number")


def cmd_elbo_landscape(args):
    from ..experiments import mountain_car as exp
    check_elbo_arguments(args)
    check_data_source(args)
    check_output_file(args.json, "--json")
    check_plot(args.plot)
    (PathRoles().input("--data", data_input(args)).output("--json", args.json).output("--plot", args.plot)
     .check())
    data = collected_or_shipped(args)
    payload, minima = exp.elbo_landscape(data, args.sigma_min, args.sigma_max, args.num, prior_var=args.prior_var,
                                         noise_std=args.noise_std)
    bad = sum(not math.isfinite(v) for v in payload["neg_elbo"])
    if bad:
        raise UsageError(f"the −ELBO is not a finite number at {bad} of the {args.num} σ (--noise-std "
                         f"{args.noise_std:g}, --prior-var {args.prior_var:g}): nothing written")
    wrote = [write_json(args.json, payload)]
    if args.plot:
        from ..analysis.plotting import plot_elbo_landscape
        with naming("--plot", args.plot):
            plot_elbo_landscape(payload, args.plot)
        wrote.append(args.plot)
    print(f"-ELBO minima at sigma = {payload['argmin_negative']}, {payload['argmin_positive']} (two lowest: {minima})")
    print_wrote(*wrote)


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
    PathRoles().input("--checkpoint", ckpt).output("--json", args.json).output("--plot", args.plot).check()
    model, record = load_model(ckpt, system="mountain-car", output_dim=1)
    result = exp.evaluate(model, args.theta1, seed=args.seed, realizations=args.realizations,
                          solver=args.solver, horizon=args.horizon, noise=args.noise)
    result["checkpoint"] = record  # its path, method, system and SHA-256
    cl = result["closed_loop"]
    wrote = [write_json(args.json, result)]
    if args.plot:
        from ..analysis.plotting import plot_mountain_car
        with naming("--plot", args.plot):
            plot_mountain_car(result, args.plot)
        wrote.append(args.plot)
    steps = ", ".join(f"{r['steps']}/{r['steps_perfect_model']}" for r in result["realizations"])
    print(f"theta1 = {args.theta1} ({args.realizations} noise realizations): residual RMSE "
          f"{result['residual_rmse']:.5f} ({100 * result['residual_rmse'] / result['residual_peak']:.2f} % of peak "
          f"{result['residual_peak']:.4f}), ±2σ coverage {100 * result['coverage_2sigma']:.1f} %; closed loop "
          f"{'reached the goal every time' if cl['reached_goal'] else 'did NOT always reach the goal'}, "
          f"steps MMPC/perfect model: {steps} (worst ratio {cl['max_step_ratio']})")
    print_wrote(*wrote)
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
