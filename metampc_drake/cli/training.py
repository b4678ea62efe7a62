"""``meta-train``: meta-train features on a task dataset (a user's, docs/method.md "Task datasets"),
the mountain car's or the race-car tires', and write a checkpoint; ``meta-test``: replay a
checkpoint's online regression on a task dataset beside the zero and linear baselines.
Library modules are imported inside the commands (see :mod:`.common`)."""

from __future__ import annotations

import time

from ..data import SHIPPED_DATASET, data_path
from .common import (PathRoles, UsageError, UserError, add_common, check_output_file, check_plot, int_range,
                     nonnegative_float, positive_float, positive_int, seed_arg, write_json)
from .io import naming, print_wrote
from .mountain_car import check_data_source, collected_or_shipped

METHODS = ("cosine", "mmpc", "mmpc-gp", "alpaca")
#: the methods of ``--data`` with a task dataset
DATA_METHODS = ("mmpc", "mmpc-gp", "alpaca")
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
    from ..learning.training import meta_train
    check_data_source(args)
    check_output_file(args.out, "--out")
    check_output_file(args.json, "--json")
    system = args.system or "mountain-car"
    data_file = None if args.collect else (args.data or data_path(TIRE_DATASET if system == "race-car"
                                                                  else SHIPPED_DATASET))
    PathRoles().input("--data", data_file).output("--out", args.out).output("--json", args.json).check()
    if _is_user_data(args):
        return _meta_train_data(args)
    _refuse_data_options(args)
    args.system = system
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
    _save(ckpt, args, data_file)
    info = ckpt["training"]
    summary = {"method": args.method, "system": args.system, "features": int(ckpt["num_features"]),
               "seed": args.seed, "steps": int(info["steps"]), "final_loss": float(info["final_loss"]),
               "seconds": float(info["seconds"]), "param_count": int(info["param_count"]),
               "wall_seconds": time.perf_counter() - t0, "out": str(args.out)}
    wrote = write_json(args.json, summary)
    print(f"{args.method}: {summary['steps']} steps, final loss {summary['final_loss']:.4f}, "
          f"{summary['param_count']} parameters, {summary['seconds']:.1f} s -> {args.out}")
    print_wrote(wrote)


def _save(ckpt, args, data_file):
    """Write the checkpoint (atomically); a checkpoint that training made unusable (a dataset it could
    not fit) is the data's fault: exit 1."""
    from ..learning.checkpoint import CheckpointError, save_checkpoint
    try:
        save_checkpoint(ckpt, args.out)
    except CheckpointError as e:
        raise UserError(f"meta-training on {data_file or 'the collected data'} gave no usable checkpoint: {e}") from None


def _is_user_data(args) -> bool:
    """``--data`` names a task dataset (CSV, or an .npz with x, y, task), not the package's own layouts."""
    if not args.data:
        return False
    from pathlib import Path
    from ..learning.datasets import is_task_dataset
    path = Path(args.data)
    if not path.exists():
        raise UserError(f"cannot load dataset {path}: no such file")
    if not path.is_file():  # a FIFO, a device, a directory: refused at once, never opened
        from ..files import file_kind
        raise UserError(f"cannot load dataset {path}: it is {file_kind(path.stat().st_mode)}, not a regular file")
    return path.suffix.lower() == ".csv" or is_task_dataset(path)


_DATA_ONLY = ("inputs", "outputs", "task_column", "time_column", "max_steps", "batch_size", "gp_points", "holdout")


def _refuse_data_options(args):
    for name in _DATA_ONLY:
        if getattr(args, name, None) is not None:
            raise UsageError(f"--{name.replace('_', '-')} is for --data with a task dataset (docs/method.md)")


def load_task_data(args):
    """The task dataset of ``--data`` (with the CSV options); a bad file is a :class:`UserError`."""
    from ..learning.datasets import DatasetError, load_dataset
    is_csv = str(args.data).lower().endswith(".csv")
    if is_csv and not (args.inputs and args.outputs and args.task_column):
        raise UsageError("a CSV dataset needs --inputs, --outputs and --task-column")
    if not is_csv and (args.inputs or args.outputs or args.task_column or args.time_column):
        raise UsageError("--inputs, --outputs, --task-column and --time-column are for a CSV dataset")
    try:
        return load_dataset(args.data, inputs=args.inputs, outputs=args.outputs, task_column=args.task_column,
                            time_column=args.time_column)
    except DatasetError as e:
        raise UserError(f"bad dataset: {e}") from None


def _meta_train_data(args):
    """``meta-train --data`` on a task dataset with :data:`~metampc_drake.learning.training.DATA_SETTINGS`."""
    if args.system is not None:
        raise UsageError(f"--system {args.system} is for the package's own datasets; {args.data} is a task dataset")
    if args.method not in DATA_METHODS:
        raise UsageError(f"--data with a task dataset takes --method {', '.join(DATA_METHODS)}, not {args.method}")
    if args.collect or args.no_mirror:
        raise UsageError("--collect and --no-mirror are for --system mountain-car / race-car")
    ds = load_task_data(args)  # exit 1 on bad data, before any training
    from ..learning.training import DATA_SETTINGS, meta_train
    over = {"num_features": args.features, "seed": args.seed}
    for key in ("max_steps", "batch_size", "gp_points", "holdout"):
        if getattr(args, key) is not None:
            over[key] = getattr(args, key)
    if args.prior_spread is not None:
        over["prior_spread"] = args.prior_spread
    t0 = time.perf_counter()
    print(f"{args.data}: {ds.summary()}")
    ckpt = meta_train(ds.tasks(), args.method, DATA_SETTINGS, progress=not args.quiet,
                      task_labels=[lab for _, _, lab in ds.tasks()], **over)
    ckpt["training"]["dataset"] = {"path": str(args.data), "input_names": list(ds.input_names),
                                   "output_names": list(ds.output_names), "task_ids": ds.task_ids}
    _save(ckpt, args, args.data)
    info = ckpt["training"]
    hold = info.get("holdout")
    sub = info.get("subsample")
    mb = info.get("minibatch")
    summary = {"method": args.method, "data": str(args.data), "features": int(ckpt["num_features"]),
               "seed": args.seed, "steps": int(info["steps"]), "stopped": info["stopped"],
               "final_loss": float(info["final_loss"]), "seconds": float(info["seconds"]),
               "param_count": int(info["param_count"]), "wall_seconds": time.perf_counter() - t0,
               "prior_rule": ckpt["prior"]["rule"], "out": str(args.out),
               "held_out": None if hold is None else {"best_step": hold["best_step"],
                                                      "best_score": hold["best_score"], "rule": hold["rule"]},
               "subsample": sub, "minibatch": None if mb is None else {k: v for k, v in mb.items()}}
    wrote = write_json(args.json, summary)
    stop = info["stopped"] + (f"; the held-out score's best step {hold['best_step']} kept" if hold else "")
    print(f"{args.method}: {summary['steps']} steps ({stop}), {summary['param_count']} parameters, "
          f"{summary['seconds']:.1f} s -> {args.out}")
    if sub:
        print(f"{args.method}: the exact GP is trained on subsets: {sub['rule']}")
    print(f"online prior: {ckpt['prior']['rule']}")
    print_wrote(wrote)


def cmd_meta_test(args):
    """Replay the checkpoint's online regression on every task of ``--data`` beside both baselines."""
    check_output_file(args.json, "--json")
    check_plot(args.plot)
    (PathRoles().input("--checkpoint", args.checkpoint).input("--data", args.data).output("--json", args.json)
     .output("--plot", args.plot).check())
    from .common import load_model
    from pathlib import Path
    if not Path(args.data).exists():
        raise UserError(f"cannot load dataset {args.data}: no such file")
    model, record = load_model(args.checkpoint, system=None, input_dim=None)  # (any system: the data's dims below)
    ds = _meta_test_data(args)
    if ds.input_dim != model.features.input_dim or ds.output_dim != model.output_dim:
        raise UserError(f"{args.data}: {ds.input_dim} inputs and {ds.output_dim} outputs, but {args.checkpoint} "
                        f"takes {model.features.input_dim} inputs and {model.output_dim} outputs")
    import numpy as np
    from ..learning.baselines import linear_model
    from ..learning.replay import replay
    from ..learning.checkpoint import load_checkpoint
    ck = load_checkpoint(args.checkpoint)
    tasks = ds.tasks()
    results = replay(model, tasks)
    lin = ck.get("baselines", {}).get("linear")
    lin_results = replay(linear_model(lin), tasks) if lin is not None else [None] * len(tasks)
    rows = []
    for (X, Y, label), r, rl in zip(tasks, results, lin_results):
        rows.append({"task": label, "n": r.n, "rmse": r.rmse, "coverage_2sigma": r.coverage_2sigma,
                     "baseline_zero_rmse": float(np.sqrt(np.mean(Y ** 2))),
                     "baseline_linear_rmse": None if rl is None else rl.rmse,
                     "baseline_linear_coverage_2sigma": None if rl is None else rl.coverage_2sigma,
                     "rmse_per_output": [float(v) for v in r.rmse_per_output], "log_score": r.log_score})

    def mean(key):
        vals = [row[key] for row in rows]
        return None if any(v is None for v in vals) else float(np.mean(vals))
    payload = {"checkpoint": record, "data": str(args.data), "method": ck["method"],
               "tasks": rows, "mean": {"rmse": mean("rmse"), "baseline_zero_rmse": mean("baseline_zero_rmse"),
                                       "baseline_linear_rmse": mean("baseline_linear_rmse"),
                                       "coverage_2sigma": mean("coverage_2sigma")}}
    m = payload["mean"]
    cands = {ck["method"]: m["rmse"], "linear BLR": m["baseline_linear_rmse"], "zero": m["baseline_zero_rmse"]}
    cands = {k: v for k, v in cands.items() if v is not None}
    winner = min(cands, key=cands.get)
    wins = sum(row["rmse"] < min(v for v in (row["baseline_linear_rmse"], row["baseline_zero_rmse"]) if v is not None)
               for row in rows)
    payload["winner"] = winner
    payload["tasks_won"] = int(wins)
    wrote = [write_json(args.json, payload)]
    if args.plot:
        from ..analysis.plotting import plot_meta_test
        r0 = results[0]
        with naming("--plot", args.plot):
            plot_meta_test(payload, {"y": r0.y[:, 0].tolist(), "mean": r0.mean[:, 0].tolist(),
                                     "var": r0.var[:, 0].tolist(), "output": ds.output_names[0]}, args.plot)
        wrote.append(args.plot)
    print(f"{'task':>12} {'n':>7} {'RMSE':>10} {'±2σ cov.':>9} {'linear BLR':>11} {'zero':>10}")
    for row in rows:
        lin_txt = "n/a" if row["baseline_linear_rmse"] is None else f"{row['baseline_linear_rmse']:.5g}"
        print(f"{row['task']:>12} {row['n']:>7} {row['rmse']:>10.5g} {100 * row['coverage_2sigma']:>8.1f}% "
              f"{lin_txt:>11} {row['baseline_zero_rmse']:>10.5g}")
    print(f"mean over {len(rows)} tasks: {ck['method']} {m['rmse']:.5g}, linear BLR "
          f"{'n/a (the checkpoint stores no linear baseline)' if m['baseline_linear_rmse'] is None else format(m['baseline_linear_rmse'], '.5g')}"
          f", zero {m['baseline_zero_rmse']:.5g}: {winner} won ({ck['method']} best on {wins} of {len(rows)} tasks)")
    print_wrote(*wrote)


def _meta_test_data(args):
    if _is_user_data(args):
        return load_task_data(args)
    # the package's own layouts: the mountain car's tasks, the tires' 14 single-output tasks
    from ..learning.datasets import DatasetError, make_dataset
    import numpy as np
    from ..experiments import mountain_car as exp
    from ..experiments import tires
    from ..experiments.dataset_file import DatasetError as FileError, NpzReader
    try:
        fmt = NpzReader.format_of(args.data)
    except FileError as e:
        raise UserError(f"cannot load dataset {e}") from None
    try:
        if fmt == exp.DATASET_FORMAT:
            tasks = exp.training_tasks(exp.load_dataset(args.data))
        elif fmt == tires.DATASET_FORMAT:
            raise UserError(f"{args.data}: the tire dataset has two per-output inputs (front and rear slip); "
                            "meta-test takes one input shared by the outputs")
        else:
            raise UserError(f"cannot load dataset {args.data}: no 'x', 'y', 'task' arrays (docs/method.md)")
        X = np.vstack([np.asarray(t[0], float).reshape(len(t[1]), -1) for t in tasks])
        Y = np.concatenate([np.asarray(t[1], float).reshape(len(t[1]), -1) for t in tasks])
        ids = np.concatenate([np.full(len(t[1]), i) for i, t in enumerate(tasks)])
        return make_dataset(X, Y, ids, source=str(args.data))
    except (DatasetError, KeyError, ValueError) as e:
        if isinstance(e, UserError):
            raise
        raise UserError(f"cannot load dataset {args.data}: {e}") from None


def _add_csv_options(p):
    p.add_argument("--inputs", metavar="COLS", help="CSV: the input columns, comma-separated (a column of JSON "
                                                     "lists expands to several inputs)")
    p.add_argument("--outputs", metavar="COLS", help="CSV: the output columns, comma-separated")
    p.add_argument("--task-column", metavar="COL", help="CSV: the column of integer task ids")
    p.add_argument("--time-column", metavar="COL", help="CSV: the column of times (optional)")


def add_meta_train(sub):
    p = sub.add_parser("meta-train", help="meta-train features and write a checkpoint")
    p.add_argument("--system", choices=("mountain-car", "race-car"), default=None,
                   help="the package's own systems (default mountain-car); not with a task dataset")
    p.add_argument("--method", choices=METHODS, default="mmpc")
    p.add_argument("--features", type=int_range(1, 256), default=4, metavar="E",
                   help="number of basis functions E, 1..256 (default 4)")
    p.add_argument("--seed", type=seed_arg, default=0)
    p.add_argument("--out", required=True, metavar="CKPT")
    p.add_argument("--data", metavar="FILE", help="a task dataset (.npz with x, y, task or .csv: docs/method.md), "
                                                  "or a dataset from `metampc collect` / `collect-tires` "
                                                  "(default: the shipped one)")
    p.add_argument("--collect", action="store_true", help="collect the data afresh by simulation instead")
    p.add_argument("--prior-spread", type=positive_float, metavar="K",
                   help="widen the between-task spread of the online prior by K (std factor; default "
                        f"{MOUNTAIN_CAR_PRIOR_SPREAD:g} for the mountain car, 1 for the race car)")
    p.add_argument("--no-mirror", action="store_true",
                   help="race car: train on the samples only, not also on their mirror images (-s, -F)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_csv_options(p)
    p.add_argument("--max-steps", type=positive_int, metavar="K", help="task dataset: Adam steps at most (default 3000)")
    p.add_argument("--batch-size", type=positive_int, metavar="B",
                   help="task dataset, mmpc: rows per task and step of the minibatch ELBO (default 1000)")
    p.add_argument("--gp-points", type=int_range(2, 5000), metavar="P",
                   help="task dataset, mmpc-gp: rows per task and step of the exact GP (default 400)")
    p.add_argument("--holdout", type=_holdout_arg, metavar="F",
                   help="task dataset: fraction of each task held out for stopping, in [0, 0.5] (default 0.2; "
                        "0: the plateau rule)")
    add_common(p)
    p.set_defaults(func=cmd_meta_train)


def _holdout_arg(text):
    import argparse
    value = nonnegative_float(text)
    if value > 0.5:
        raise argparse.ArgumentTypeError(f"must be in [0, 0.5], got {value:g}")
    return value


def add_meta_test(sub):
    p = sub.add_parser("meta-test", help="replay a checkpoint's online regression on a task dataset beside the zero "
                                         "and linear-BLR baselines")
    p.add_argument("--checkpoint", required=True, metavar="CKPT")
    p.add_argument("--data", required=True, metavar="FILE", help="a task dataset (.npz or .csv: docs/method.md)")
    _add_csv_options(p)
    p.add_argument("--json", metavar="PATH", help="write the table as JSON here")
    p.add_argument("--plot", metavar="PNG", help="per-task RMSE bars and the first task's online prediction")
    p.set_defaults(func=cmd_meta_test)
