"""``meta-train``: meta-train features (mountain car or race-car tires) and write a checkpoint.
Library modules are imported inside the command (see :mod:`.common`)."""

from __future__ import annotations

import time

from ..data import SHIPPED_DATASET, data_path
from .common import (PathRoles, UsageError, UserError, add_common, check_output_file, int_range, positive_float,
                     seed_arg, write_json)
from .io import print_wrote
from .mountain_car import check_data_source, collected_or_shipped

METHODS = ("cosine", "mmpc", "mmpc-gp", "alpaca")
MOUNTAIN_CAR_PRIOR_SPREAD = 4.0


TIRE_DATASET = "race_car_tire_tasks.npz"


def _tire_data(args):
    from ..experiments import tires
    from ..experiments.dataset_file import DatasetError
    if args.collect:
        return tires.collect_tire_data(seed0=args.seed, solver=args.solver, progress=not args.quiet)
    path = args.data or data_path(TIRE_DATASET)
    try:
        return tires.load_tire_data(path)
    except DatasetError as e:  # it names the file itself
        raise UserError(f"cannot load dataset {e}") from None


def cmd_meta_train(args):
    from ..experiments import mountain_car as exp
    from ..learning.checkpoint import CheckpointError, save_checkpoint
    from ..learning.training import meta_train
    check_data_source(args)
    check_output_file(args.out, "--out")
    check_output_file(args.json, "--json")
    data_file = None if args.collect else (args.data or data_path(TIRE_DATASET if args.system == "race-car"
                                                                  else SHIPPED_DATASET))
    PathRoles().input("--data", data_file).output("--out", args.out).output("--json", args.json).check()
    t0 = time.perf_counter()
    if args.system == "race-car":
        # 14 single-output tasks (7 front + 7 rear) over one basis -> 2-output checkpoint (experiments/tires.py)
        from ..experiments import tires  # only here: it loads the race diagram's Drake modules
        if args.method not in tires.METHODS:
            raise UsageError(f"--system race-car supports --method {', '.join(tires.METHODS)}, not {args.method}")
        spread = tires.PRIOR_SPREAD if args.prior_spread is None else args.prior_spread
        ckpt = tires.meta_train_tires(_tire_data(args), args.method, num_features=args.features, seed=args.seed,
                                      prior_spread=spread, mirror=not args.no_mirror, progress=not args.quiet)
    else:
        data = collected_or_shipped(args)
        ckpt = meta_train(exp.training_tasks(data), args.method, num_features=args.features, seed=args.seed,
                          system=args.system, progress=not args.quiet,
                          prior_spread=MOUNTAIN_CAR_PRIOR_SPREAD if args.prior_spread is None else args.prior_spread)
    try:
        save_checkpoint(ckpt, args.out)
    except CheckpointError as e:  # training gave no usable model (a dataset it could not fit)
        raise UserError(f"meta-training on {data_file or 'the collected data'} gave no usable checkpoint: {e}") from None
    info = ckpt["training"]
    summary = {"method": args.method, "system": args.system, "features": int(ckpt["num_features"]),
               "seed": args.seed, "steps": int(info["steps"]), "final_loss": float(info["final_loss"]),
               "seconds": float(info["seconds"]), "param_count": int(info["param_count"]),
               "wall_seconds": time.perf_counter() - t0, "out": str(args.out)}
    wrote = write_json(args.json, summary)
    print(f"{args.method}: {summary['steps']} steps, final loss {summary['final_loss']:.4f}, "
          f"{summary['param_count']} parameters, {summary['seconds']:.1f} s -> {args.out}")
    print_wrote(wrote)


def add_meta_train(sub):
    p = sub.add_parser("meta-train", help="meta-train features and write a checkpoint")
    p.add_argument("--system", choices=("mountain-car", "race-car"), default="mountain-car")
    p.add_argument("--method", choices=METHODS, default="mmpc")
    p.add_argument("--features", type=int_range(1, 256), default=4, metavar="E",
                   help="number of basis functions E, 1..256 (default 4)")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument("--out", required=True, metavar="CKPT")
    p.add_argument("--data", metavar="NPZ", help="dataset from `metampc collect` (default: the shipped one)")
    p.add_argument("--collect", action="store_true", help="collect the data afresh by simulation instead")
    p.add_argument("--prior-spread", type=positive_float, metavar="K",
                   help="widen the between-task spread of the online prior by K (std factor; default "
                        f"{MOUNTAIN_CAR_PRIOR_SPREAD:g} for the mountain car, 1 for the race car)")
    p.add_argument("--no-mirror", action="store_true",
                   help="race car: train on the samples only, not also on their mirror images (-s, -F)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_common(p)
    p.set_defaults(func=cmd_meta_train)
