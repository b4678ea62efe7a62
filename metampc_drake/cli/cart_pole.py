"""Cart-pole commands (the third system, Drake's own cart-pole; docs/your_own_system.md):
``collect-cart-pole`` and ``cart-pole``.  Library modules are imported inside the commands (see
:mod:`.common`)."""

from __future__ import annotations

import sys

from ..data import CART_POLE_DATASETS, SHIPPED, data_path
from .common import (EXIT_NOT_COMPLETED, PathRoles, UsageError, UserError, add_common, check_output_file, check_plot,
                     check_seed_range, int_range, load_model, seed_arg, write_json)
from .io import naming, print_wrote

CONTROLLERS = ("nominal", "mmpc", "mmpc-gp", "alpaca", "perfect")
LEARNED = ("mmpc", "mmpc-gp", "alpaca")
#: MMPC's basis with α fixed: at the best fit to the task's own data, at the prior mean
SPLIT = ("mmpc-oracle", "mmpc-prior")
MAX_SEEDS = 1000


def _list_arg(choices, what):
    def parse(text):
        items = [t.strip() for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in choices]
        if bad or not items:
            import argparse
            raise argparse.ArgumentTypeError(f"unknown {what} {', '.join(bad) or '(none)'}; choose from "
                                             f"{', '.join(choices)}")
        return list(dict.fromkeys(items))
    return parse


def _tasks_arg(text):
    import argparse
    try:
        items = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected held-out task indices like 0,1,2, got {text!r}") from None
    if not items or any(not 0 <= i < 3 for i in items):
        raise argparse.ArgumentTypeError(f"held-out task indices are 0, 1 and 2, got {text!r}")
    return list(dict.fromkeys(items))


def _checkpoints(args):
    """method -> checkpoint path: the shipped ones, overridden by ``--checkpoint METHOD=CKPT``."""
    paths = {m: data_path(f) for m, f in SHIPPED["cart-pole"].items()}
    for item in args.checkpoint or []:
        method, sep, path = item.partition("=")
        if not sep or method not in LEARNED or not path:
            raise UsageError(f"--checkpoint {item!r}: expected METHOD=CKPT with METHOD one of {', '.join(LEARNED)}")
        paths[method] = path
    return paths


def _oracle_data(path, indices):
    """(X, Y) of each held-out task in ``indices`` from a task dataset whose task ids are the
    held-out tasks' indices (``collect-cart-pole --tasks test``)."""
    from ..learning.datasets import DatasetError, load_dataset
    try:
        ds = load_dataset(path)
    except DatasetError as e:
        raise UserError(f"bad dataset: {e}") from None
    if ds.input_dim != 5 or ds.output_dim != 2:
        raise UserError(f"{path}: not a cart-pole task dataset ({ds.input_dim} inputs, {ds.output_dim} outputs; "
                        "expected 5 and 2)")
    missing = [i for i in indices if i not in ds.task_ids]
    if missing:
        raise UserError(f"{path}: no data of held-out task {missing[0]}")
    return [(ds.x[ds.rows(i)], ds.y[ds.rows(i)]) for i in indices]


def cmd_collect_cart_pole(args):
    from ..experiments import cart_pole as exp
    tasks = exp.TRAIN_TASKS if args.tasks == "train" else exp.TEST_TASKS
    check_seed_range(args.seed, len(tasks) * len(exp.COLLECT_X0), "runs")
    check_output_file(args.out, "--out")
    check_output_file(args.json, "--json")
    PathRoles().output("--out", args.out).output("--json", args.json).check()
    setup = exp.CartPoleSetup(args.solver)
    with naming("--out", args.out):
        data = exp.collect(setup, tasks, seed=args.seed, out=args.out)
    summary = {"tasks": [task.as_dict() for task in tasks], "samples": data.n, "inputs": list(data.input_names),
               "outputs": list(data.output_names), "out": str(args.out)}
    write_json(args.json, summary)
    print(f"collected {len(tasks)} {args.tasks} tasks: {data.summary()} -> {args.out}")


def cmd_cart_pole(args):
    """Exit 3 when MMPC (if run) did not swing up and balance in every run."""
    from ..experiments import cart_pole as exp
    check_seed_range(args.seed, args.seeds, "seeds")
    check_output_file(args.json, "--json")
    check_plot(args.plot)
    paths = _checkpoints(args)
    used = [name for name in dict.fromkeys("mmpc" if c in SPLIT else c for c in args.controllers) if name in LEARNED]
    oracle_path = (args.oracle_data or data_path(CART_POLE_DATASETS["test"])) if "mmpc-oracle" in args.controllers \
        else None
    roles = PathRoles()
    for name in used:
        roles.input(f"--checkpoint {name}", paths[name])
    if oracle_path is not None:
        roles.input("--oracle-data", oracle_path)
    roles.output("--json", args.json).output("--plot", args.plot).check()
    models, records = {}, {}
    for name in used:
        models[name], records[name] = load_model(paths[name], system=None, method=name,
                                                 input_dim=len(exp.INPUT_NAMES), output_dim=len(exp.OUTPUT_NAMES),
                                                 label="cart-pole")
    oracle_data = None if oracle_path is None else _oracle_data(oracle_path, args.tasks)
    setup = exp.CartPoleSetup(args.solver)
    tasks = [exp.TEST_TASKS[i] for i in args.tasks]

    def progress(row):
        if not args.quiet:
            print(f"  task {args.tasks[row['task']]} {row['controller']:8s} seed {row['seed']}: "
                  f"t = {row['time_to_balance']:.1f} s, cost {row['cost']:.0f}", file=sys.stderr, flush=True)

    result = exp.evaluate(setup, models, tasks, range(args.seed, args.seed + args.seeds), args.controllers,
                          progress=progress, oracle_data=oracle_data)
    summary = exp.summarize(result)
    lines = []
    for entry, index in zip(summary["tasks"], args.tasks):
        lines.append(f"held-out task {index} ({exp.TEST_TASKS[index].label}):")
        for name, c in entry["controllers"].items():
            lines.append(f"  {name:8s} time to swing up and balance {c['time_median']:.1f} s "
                         f"[{c['time_q1']:.1f}, {c['time_q3']:.1f}], balanced {c['balanced']}/{c['runs']}, "
                         f"median cost {c['cost_median']:.0f}, {c['failures']} failed solves")
    payload = {"summary": summary, "runs": result["rows"], "checkpoints": records,
               "seed": args.seed, "seeds": args.seeds, "solver": args.solver,
               "tasks": [exp.TEST_TASKS[i].as_dict() for i in args.tasks]}
    wrote = [write_json(args.json, payload)]
    if args.plot:
        from ..analysis.plotting import plot_cart_pole
        with naming("--plot", args.plot):
            plot_cart_pole(payload, args.plot)
        wrote.append(args.plot)
    print("\n".join(lines))  # (the files first: stdout never costs one)
    print_wrote(*wrote)
    if "mmpc" in args.controllers and any(e["controllers"]["mmpc"]["balanced"] < e["controllers"]["mmpc"]["runs"]
                                          for e in summary["tasks"]):
        print(f"metampc cart-pole: MMPC did not swing up and balance in every run (exit {EXIT_NOT_COMPLETED})",
              file=sys.stderr)
        return EXIT_NOT_COMPLETED
    return None


def add_collect_cart_pole(sub):
    p = sub.add_parser("collect-cart-pole", help="collect cart-pole task data (Drake's cart-pole, the perfect-model "
                                                 "MPC on each task) in the task-dataset format")
    p.add_argument("--out", required=True, metavar="NPZ")
    p.add_argument("--tasks", choices=("train", "test"), default="train",
                   help="the 7 training tasks (default) or the 3 held-out ones")
    p.add_argument("--seed", type=seed_arg, default=0, help="noise seed of the first run (run i uses seed+i)")
    add_common(p)
    p.set_defaults(func=cmd_collect_cart_pole)


def add_cart_pole(sub):
    p = sub.add_parser("cart-pole", help="swing-up and balance of Drake's cart-pole on the held-out tasks: nominal, "
                                         "MMPC, MMPC-GP, ALPaCA and the perfect-model MPC over noise seeds")
    p.add_argument("--controllers", type=_list_arg(CONTROLLERS + SPLIT, "controller(s)"), default=list(CONTROLLERS),
                   metavar="A,B", help=f"default {','.join(CONTROLLERS)}; the oracle split of MMPC's error: "
                                       "mmpc-oracle (its basis, alpha fixed at the batch posterior of the task's own "
                                       "data, --oracle-data) and mmpc-prior (alpha fixed at the prior mean)")
    p.add_argument("--oracle-data", metavar="NPZ", help="task data of the held-out tasks for mmpc-oracle (default: "
                                                        "the shipped cart_pole_test_tasks.npz)")
    p.add_argument("--tasks", type=_tasks_arg, default=[0, 1, 2], metavar="I,J",
                   help="held-out task indices (0, 1: inside the training ranges, 2: outside; default all)")
    p.add_argument("--seeds", type=int_range(1, MAX_SEEDS), default=10, metavar="N",
                   help=f"noise seeds seed..seed+N-1, 1..{MAX_SEEDS} (default 10)")
    p.add_argument("--seed", type=seed_arg, default=0, help="first noise seed (default 0)")
    p.add_argument("--checkpoint", action="append", metavar="METHOD=CKPT", help="override a shipped checkpoint")
    p.add_argument("--plot", metavar="PNG")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    add_common(p)
    p.set_defaults(func=cmd_cart_pole)
