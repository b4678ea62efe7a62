"""Command line ``metampc`` (also ``python -m metampc_drake``).

Every subcommand takes ``--json PATH`` for its figures and writes only the outputs it is asked
for, each atomically, before its summary on stdout.  One rule for the exit status, every command
(:mod:`~metampc_drake.cli.errors`): 0 done; 2 a bad argument (argparse's usage errors, values out of their
documented range, options that conflict, an output path that cannot be written or that is an
input or another output: all checked before any work); 1 a bad input file (track, checkpoint,
dataset, evaluation directory); 3 the run finished but its result is not what was asked for (a
race that did not complete its laps, a mountain car that did not always reach the goal, an
evaluation with races that did not complete); 4 an unexpected error (a bug: ``METAMPC_DEBUG=1``
shows its traceback); 5 the environment failed (a package that does not import, an output that
could not be written after the work); 130 interrupted; 141 stdout's reader went away.  Every
error is one line on stderr, never a traceback.  One module per command family:
:mod:`~metampc_drake.cli.mountain_car`, :mod:`~metampc_drake.cli.training`,
:mod:`~metampc_drake.cli.race`, :mod:`~metampc_drake.cli.cart_pole`, :mod:`~metampc_drake.cli.tools`; shared argument types and
checks in :mod:`~metampc_drake.cli.common`,
files in :mod:`~metampc_drake.cli.io`.
"""

from __future__ import annotations

import argparse
import sys

from ..data import SHIPPED, SHIPPED_DATASET, data_path
from . import cart_pole, mountain_car, race, tools, training
from .common import single_thread
from .errors import EXIT_OK, OneLineParser, ProcessGuard, UsageError

__all__ = ["SHIPPED", "SHIPPED_DATASET", "data_path", "main"]
#: commands that run MPCs in this process: one BLAS/OpenMP/torch thread, set before numpy loads
SINGLE_THREADED = ("collect", "mountain-car", "race", "evaluate", "meta-test", "collect-cart-pole", "cart-pole")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="metampc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in (mountain_car.add_collect, race.add_collect_tires, training.add_meta_train, training.add_meta_test,
                mountain_car.add_elbo_landscape, mountain_car.add_mountain_car, race.add_race, race.add_evaluate,
                cart_pole.add_collect_cart_pole, cart_pole.add_cart_pole, tools.add_bench, tools.add_diagrams,
                race.add_figures):
        add(sub)
    return parser


def main(argv=None) -> int:
    """Run one command; returns its exit status (the README's table), every failure one line on
    stderr (:class:`~.errors.ProcessGuard`: Ctrl-C, stdout, imports and bugs included)."""
    command = None
    with ProcessGuard(entry=argv is None) as guard:  # (argv None: the process's own command line)
        try:
            parser = build_parser()
            args, extra = parser.parse_known_args(argv)
            command = args.command
            if extra:
                e = UsageError(f"unrecognized arguments: {' '.join(extra)} (see metampc {command} --help)")
                e.prog = f"metampc {command}"
                raise e
            if command in SINGLE_THREADED:
                single_thread()  # before numpy/torch load their thread pools
            status = args.func(args)
            status = EXIT_OK if status is None else status
        except BaseException as e:  # noqa: B036  (every end of the process has its status)
            status = guard.status(e, command)
        return guard.finish(status)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
