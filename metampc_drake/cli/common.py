"""What every command shares: argument types (argparse exits 2 on a bad value), the thread limits,
the shared options and their checks.  The one-line errors and exit statuses are in :mod:`.errors`,
the checks of output paths, the JSON output and the loaders of input files in :mod:`.io` (both
re-exported here).

Library modules are imported inside the functions of the CLI: numpy and torch must not load
before :func:`single_thread` has set the thread limits, and ``--help`` stays quick.
"""

from __future__ import annotations

import argparse
import os

from .errors import (EXIT_BAD_FILE, EXIT_ENVIRONMENT, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_NOT_COMPLETED,  # noqa: F401
                     EXIT_OK, EXIT_USAGE, UsageError, UserError)
from .io import (PathRoles, check_output_dir, check_output_file, check_plot,  # noqa: F401
                 load_model, load_track, plot_extensions, write_json)

#: seeds: Drake's RandomGenerator is a 32-bit Mersenne twister (a larger seed wraps round to a
#: smaller one), so every seed a command uses (seed + i included) is in [0, 2**32)
SEED_LIMIT = 2 ** 32
#: MPC horizons (stages) a command accepts: the MPCC needs 2; beyond 200 the NLP's memory grows
#: past what a laptop has
HORIZON_RANGE = (2, 200)
MAX_LAPS, MAX_REALIZATIONS = 20, 100_000


def single_thread():
    """BLAS/OpenMP/torch to one thread inside MPC processes (oversubscription on 2 cores costs 10×)."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import torch
    torch.set_num_threads(1)


# ----------------------------------------------------------------------------- argument types

def positive_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def seed_arg(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer seed, got {text!r}") from None
    if not 0 <= value < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**32) (Drake's 32-bit random generator), got {value}")
    return value


def check_seed_range(seed, count, what):
    """``seed`` to ``seed + count - 1`` must all be seeds (the commands use consecutive seeds)."""
    if seed + count > SEED_LIMIT:
        raise UsageError(f"--seed {seed} with {count} {what} uses seeds up to {seed + count - 1}, beyond 2**32 - 1")


def int_range(lo, hi, why=""):
    """An argparse type: an integer in [lo, hi]."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo}..{hi}{why}, got {value}")
        return value
    return parse


horizon_arg = int_range(*HORIZON_RANGE, " (MPC stages)")
laps_arg = int_range(1, MAX_LAPS)  # (bench's; a race's laps are the setting's)
realizations_arg = int_range(1, MAX_REALIZATIONS)


def workers_arg(text):
    return int_range(1, 4 * (os.cpu_count() or 1), f" (4 × the {os.cpu_count()} CPUs)")(text)


def finite_float(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text):
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def nonnegative_float(text):
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be ≥ 0, got {value}")
    return value


# ----------------------------------------------------------------------------- shared arguments

def add_common(p, solvers=("snopt", "ipopt"), default="snopt"):
    """``--json`` and ``--solver``."""
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    p.add_argument("--solver", choices=solvers, default=default,
                   help="snopt or ipopt: the full NLP" + (", rti: the real-time iteration (QPs per step)"
                                                          if "rti" in solvers else "") + f" (default {default})")


# ----------------------------------------------------------------------------- input and output
# (in .io; re-exported here for the commands)
