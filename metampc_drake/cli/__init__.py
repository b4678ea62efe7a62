"""Command line ``metampc`` (also ``python -m metampc_drake``).

Every subcommand takes ``--json PATH`` for its figures and writes only the outputs it is asked
for.  One rule for the exit status, every command: 0 done; 2 a bad argument (argparse's usage
errors, values out of their documented range, options that conflict, an output path that cannot
be written: all checked before any work); 1 a bad input file (track, checkpoint, dataset,
evaluation directory); 3 the run finished but its result is not what was asked for (a race that
did not complete its laps, a mountain car that did not always reach the goal, an evaluation with
races that did not complete); 4 an unexpected error (a bug: ``METAMPC_DEBUG=1`` shows its
traceback); 130 interrupted.  Every error is one line on stderr, never a traceback.  One module
per command family: :mod:`.mountain_car`, :mod:`.training`, :mod:`.race`, :mod:`.cart_pole`, :mod:`.tools`; shared
argument types, checks and loaders in :mod:`.common`.
"""

from __future__ import annotations

import argparse
import os
import sys

from ..data import SHIPPED, SHIPPED_DATASET, data_path
from ..config.defaults import UNSEEN_TIRE
from . import cart_pole, mountain_car, race, tools, training
from .common import (EXIT_BAD_FILE, EXIT_INTERNAL, EXIT_OK, EXIT_USAGE, UsageError, UserError,
                     single_thread)

__all__ = ["SHIPPED", "SHIPPED_DATASET", "UNSEEN_TIRE", "data_path", "main"]
#: commands that run MPCs in this process: one BLAS/OpenMP/torch thread, set before numpy loads
SINGLE_THREADED = ("collect", "mountain-car", "race", "evaluate", "meta-test", "collect-cart-pole", "cart-pole")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="metampc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (mountain_car.add_collect, race.add_collect_tires, training.add_meta_train, training.add_meta_test,
                mountain_car.add_elbo_landscape, mountain_car.add_mountain_car, race.add_race, race.add_evaluate,
                cart_pole.add_collect_cart_pole, cart_pole.add_cart_pole, tools.add_bench, tools.add_diagrams,
                race.add_figures):
        add(sub)
    return parser


#: exceptions that input a user can give may still raise deep inside a library (an I/O error, a
#: solver's refusal): one line and exit 4, not a traceback
UNEXPECTED = (OSError, ValueError, TypeError, KeyError, IndexError, RuntimeError, ArithmeticError, MemoryError,
              AssertionError)


def main(argv=None) -> int:
    """Run one command; returns its exit status (argparse's own usage errors raise ``SystemExit(2)``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in SINGLE_THREADED:
        single_thread()  # before numpy/torch load their thread pools
    try:
        status = args.func(args)
    except UsageError as e:
        print(f"metampc {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except UserError as e:
        print(f"metampc: error: {e}", file=sys.stderr)
        return EXIT_BAD_FILE
    except KeyboardInterrupt:
        print("metampc: interrupted", file=sys.stderr)
        return 130
    except UNEXPECTED as e:
        if os.environ.get("METAMPC_DEBUG"):
            raise
        text = " ".join(str(e).split())[:300] or "(no message)"
        print(f"metampc {args.command}: unexpected error {type(e).__name__}: {text} "
              "(a bug, please report it; METAMPC_DEBUG=1 shows the traceback)", file=sys.stderr)
        return EXIT_INTERNAL
    return EXIT_OK if status is None else status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
