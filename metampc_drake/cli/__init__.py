"""Command line ``metampc`` (also ``python -m metampc_drake``).

Every subcommand takes ``--json PATH`` for its figures.  Bad arguments exit 2 with a message
(argparse); bad input files (checkpoints, datasets) exit 1 with a one-line message naming the
problem, never a traceback.  One module per command family: :mod:`.mountain_car`,
:mod:`.training`, :mod:`.race`, :mod:`.tools`; shared argument types and loaders in :mod:`.common`.
"""

from __future__ import annotations

import argparse
import sys

from ..defaults import GRIP_FORGETTING, SHIPPED, SHIPPED_DATASET, UNSEEN_TIRE, data_path
from . import mountain_car, race, tools, training
from .common import UserError, single_thread

__all__ = ["GRIP_FORGETTING", "SHIPPED", "SHIPPED_DATASET", "UNSEEN_TIRE", "data_path", "main"]
#: commands that run MPCs in this process: one BLAS/OpenMP/torch thread, set before numpy loads
SINGLE_THREADED = ("collect", "mountain-car", "race", "evaluate")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="metampc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (mountain_car.add_collect, race.add_collect_tires, training.add_meta_train,
                mountain_car.add_elbo_landscape, mountain_car.add_mountain_car, race.add_race, race.add_evaluate,
                tools.add_bench, tools.add_diagrams, race.add_figures):
        add(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in SINGLE_THREADED:
        single_thread()  # before numpy/torch load their thread pools
    try:
        args.func(args)
    except UserError as e:
        print(f"metampc: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
