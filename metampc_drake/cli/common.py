"""What every command shares: argument types (argparse exits 2 on a bad value), the one-line
errors (:class:`UsageError`: a bad argument, exit 2; :class:`UserError`: a bad file, exit 1), the
thread limits, the checks of output paths (before any work), the JSON output and the loaders of
input files that turn a bad file into a :class:`UserError`.

Library modules are imported inside the functions of the CLI: numpy and torch must not load
before :func:`single_thread` has set the thread limits, and ``--help`` stays quick.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from ..bench.variants import RTI_TIGHTENING
from ..config.defaults import MODEL_BACKENDS, RACE_BAND, RACE_SOLVER, RACE_V_MAX, RTI_EXTRA_ITERATIONS, RTI_ITERATIONS, RTI_QP_SOLVERS, SLIP_MAX


#: exit statuses of every command (the README's table)
EXIT_OK, EXIT_BAD_FILE, EXIT_USAGE, EXIT_NOT_COMPLETED, EXIT_INTERNAL = 0, 1, 2, 3, 4
#: seeds: Drake's RandomGenerator is a 32-bit Mersenne twister (a larger seed wraps round to a
#: smaller one), so every seed a command uses (seed + i included) is in [0, 2**32)
SEED_LIMIT = 2 ** 32
#: MPC horizons (stages) a command accepts: the MPCC needs 2; beyond 200 the NLP's memory grows
#: past what a laptop has
HORIZON_RANGE = (2, 200)
MAX_LAPS, MAX_REALIZATIONS = 20, 100_000


class UserError(Exception):
    """A problem with an input file (track, checkpoint, dataset, directory): one line, exit 1."""


class UsageError(Exception):
    """A bad argument (a value out of range, options that conflict, an output path that cannot be
    written): one line, exit 2, like argparse's own errors."""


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
    """``seed .. seed + count - 1`` must all be seeds (the commands use consecutive seeds)."""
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
laps_arg = int_range(1, MAX_LAPS)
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


def grip_change_arg(text):
    value = finite_float(text)
    if not 0.0 < value <= 1.5:
        raise argparse.ArgumentTypeError(f"must be in (0, 1.5] (a factor on the tire's peak force D), got {value}")
    return value


def forgetting_arg(text):
    value = finite_float(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {value}")
    return value


def change_alarm_arg(text):
    value = finite_float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1) (a false-alarm probability; 0: off), got {value}")
    return value


def tire_arg(text):
    parts = text.split(",")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(v == v and abs(v) != float("inf") and v > 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected three positive numbers B,C,D, got {text!r}")
    return values


def methods_arg(text):
    from ..experiments.race import CONTROLLERS
    methods = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in methods if m not in CONTROLLERS]
    if bad or not methods:
        raise argparse.ArgumentTypeError(f"unknown method(s) {', '.join(bad) or '(none)'}; "
                                         f"choose from {', '.join(CONTROLLERS)}")
    return methods


# ----------------------------------------------------------------------------- shared arguments

def add_common(p, solvers=("snopt", "ipopt"), default="snopt"):
    """``--json`` and ``--solver``."""
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    p.add_argument("--solver", choices=solvers, default=default,
                   help="snopt or ipopt: the full NLP" + (", rti: the real-time iteration (QPs per step)"
                                                          if "rti" in solvers else "") + f" (default {default})")


def add_rti_tightening(p):
    p.add_argument("--rti-tightening", type=nonnegative_float, default=0.0, metavar="M",
                   help="with --solver rti, narrow every controller's track band (the reference's too) by M "
                        "metres on each side (the violation is still measured against the nominal margin; "
                        f"{RTI_TIGHTENING} kept the ground-truth RTI within the NLP's violation: docs/results.md; "
                        "default 0)")


def slip_max_arg(text):
    """``--slip-max``: an angle in (0, 1.5) rad, or ``none``."""
    if text.strip().lower() == "none":
        return None
    value = positive_float(text)
    if not value < 1.5:
        raise argparse.ArgumentTypeError(f"a slip angle below 1.5 rad (or none), got {text!r}")
    return value


def add_slip_max(p):
    p.add_argument("--slip-max", type=slip_max_arg, default=SLIP_MAX, metavar="RAD",
                   help=f"soft bound on the front and rear slip angles in every controller's MPCC and the "
                        f"reference's (rad, or none; default {SLIP_MAX}: the slips the meta-training data cover)")


def band_arg(text):
    """``--band``: a positive distance (m), or ``none``."""
    return None if text.strip().lower() == "none" else positive_float(text)


#: m/s, the range of ``--v-max`` (the 1:43 car: below 0.5 it barely leaves the start's low-speed
#: region, above 20 no bound is active)
V_MAX_RANGE = (0.5, 20.0)


def v_max_arg(text):
    value = finite_float(text)
    lo, hi = V_MAX_RANGE
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"must be in [{lo:g}, {hi:g}] m/s, got {value:g}")
    return value


def add_band_and_speed(p):
    p.add_argument("--band", type=band_arg, default=RACE_BAND, metavar="M",
                   help=f"every controller's MPCC and the reference's keep the car's centre within M of the "
                        f"centre line (m, at the track's narrowest; at least 0.03 m from each edge), or none: the "
                        f"whole track less 0.03 m (default {RACE_BAND:g}: Liniger's ORCA MPCC)")
    p.add_argument("--v-max", type=v_max_arg, default=RACE_V_MAX, metavar="MPS",
                   help=f"the MPCC's bound on the speed v_x and the progress speed (m/s, default {RACE_V_MAX:g}: "
                        f"Liniger's ORCA MPCC)")


def add_qp_solver(p):
    p.add_argument("--qp-solver", choices=RTI_QP_SOLVERS, default=None,
                   help="with --solver rti, the QP solver of every controller and of the reference: clarabel "
                        "(through Drake), piqp (on the MPCC's own sparse arrays, no Drake round trip; pip "
                        "install piqp) or riccati (the same QP in stage form, a Riccati interior point; pip "
                        "install numba); default: riccati where numba is installed, else piqp if installed, "
                        "else clarabel")


def add_model_backend(p):
    p.add_argument("--model-backend", choices=MODEL_BACKENDS, default=None,
                   help="how every controller's RTI (and the reference's) evaluates the model: numpy or numba "
                        "(compiled, equal to round-off; pip install numba; default with --solver rti: numba "
                        "if installed, else numpy)")


def add_rti_iterations(p):
    p.add_argument("--rti-iterations", type=int_range(1, 10), default=RTI_ITERATIONS, metavar="K",
                   help=f"with --solver rti, QPs per control step, 1..10 (default {RTI_ITERATIONS})")
    p.add_argument("--rti-extra-iterations", type=int_range(0, 10), default=RTI_EXTRA_ITERATIONS, metavar="K",
                   help=f"with --solver rti, QPs added while a step's plan breaks the model's dynamics (the SQP "
                        f"continued instead of a failed step), 0..10 (default {RTI_EXTRA_ITERATIONS})")


def add_cautious(p):
    p.add_argument("--cautious", type=nonnegative_float, default=0.0, metavar="K",
                   help="a learning controller's cautious mode: tighten its slip bound and track band by K "
                        "standard deviations of the predicted tire force (default 0: off; docs/mpcc.md)")


def add_mpcc_configuration(p):
    """The options of the MPCC configuration that every controller of a race and its reference share:
    ``--json``, ``--solver`` and the RTI, slip-bound, band, speed and cautious options."""
    add_rti_tightening(p)
    add_rti_iterations(p)
    add_qp_solver(p)
    add_model_backend(p)
    add_slip_max(p)
    add_band_and_speed(p)
    add_cautious(p)
    add_common(p, solvers=("snopt", "ipopt", "rti"), default=RACE_SOLVER)


def check_rti_options(args):
    if args.rti_iterations != RTI_ITERATIONS and args.solver != "rti":
        raise UsageError(f"--rti-iterations is for --solver rti (got --solver {args.solver})")
    if args.rti_extra_iterations != RTI_EXTRA_ITERATIONS and args.solver != "rti":
        raise UsageError(f"--rti-extra-iterations is for --solver rti (got --solver {args.solver})")
    if args.rti_tightening and args.solver != "rti":
        raise UsageError(f"--rti-tightening is for --solver rti (got --solver {args.solver})")
    if args.qp_solver not in (None, "clarabel"):
        if args.solver != "rti":
            raise UsageError(f"--qp-solver {args.qp_solver} is for --solver rti (got --solver {args.solver})")
        from ..control.qp import qp_solver_available
        if args.qp_solver == "piqp" and not qp_solver_available("piqp"):
            raise UsageError("--qp-solver piqp needs the piqp package: pip install piqp")
        if args.qp_solver == "riccati" and not qp_solver_available("riccati"):
            raise UsageError("--qp-solver riccati needs the numba package: pip install numba")
    if args.model_backend == "numba":
        from ..compiled import available
        if not available():
            raise UsageError("--model-backend numba needs the numba package: pip install numba")


def check_rti_tightening(args, track, config):
    """The band must leave room on the track (``config``: the race's
    :class:`~metampc_drake.experiments.race_config.RaceConfig`; exit 2 otherwise)."""
    try:
        config.check_track(track)
    except ValueError as e:
        raise UsageError(str(e)) from None


#: plausible tires: each of B, C, D within this factor of the paper's base rear tire
TIRE_FACTOR = 4.0


def check_tire(tire):
    """``--tire B,C,D`` within :data:`TIRE_FACTOR` of the base tire (the 7 training tasks scale it by
    0.8..1.2; a tire far outside is not a car this model describes)."""
    from ..models.tires import base_rear_tire
    base = base_rear_tire()
    for name, value, ref in zip("BCD", tire, (base.B, base.C, base.D)):
        if not ref / TIRE_FACTOR <= value <= ref * TIRE_FACTOR:
            raise UsageError(f"--tire: {name} = {value:g} is not within a factor {TIRE_FACTOR:g} of the base tire's "
                             f"{ref:g} ({ref / TIRE_FACTOR:.4g}..{ref * TIRE_FACTOR:.4g})")


# ----------------------------------------------------------------------------- input and output

def _writable_ancestor(path: Path, option: str):
    """The nearest existing ancestor of ``path`` must be a writable directory (the missing ones are
    created when the output is written)."""
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{option} {path}: {parent} is not a directory")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise UsageError(f"{option} {path}: directory {parent} is not writable")
            return


def check_output_file(path, option, extensions=None):
    """Refuse (exit 2) an output file that could not be written, before any work: a directory, a
    read-only file, a parent that is a file or not writable; ``extensions``: the allowed suffixes."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{option} {path}: is a directory")
    if path.exists() and not os.access(path, os.W_OK):
        raise UsageError(f"{option} {path}: file is not writable")
    if extensions is not None and path.suffix.lower().lstrip(".") not in extensions:
        raise UsageError(f"{option} {path}: {'no file extension' if not path.suffix else 'cannot write ' + path.suffix} "
                         f"(choose one of {', '.join('.' + e for e in sorted(extensions))})")
    _writable_ancestor(path, option)


def plot_extensions():
    """The file types matplotlib can write (its canvas says which)."""
    from matplotlib.backend_bases import FigureCanvasBase
    return set(FigureCanvasBase.get_supported_filetypes())


def check_plot(path, option="--plot"):
    if path is not None:
        check_output_file(path, option, plot_extensions())


def check_output_dir(path, option):
    """Refuse (exit 2) an output directory that is a file or cannot be written, before any work."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise UsageError(f"{option} {path}: exists and is not a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UsageError(f"{option} {path}: directory is not writable")
        return
    _writable_ancestor(path, option)


def write_json(path, payload):
    """Write ``payload`` atomically (temporary file + rename; no temporary file is left on failure)."""
    if path is None:
        return
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(payload, indent=2) + "\n")
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise UserError(f"cannot write --json {path}: {e.strerror or e}") from None
    print(f"wrote {path}")


def check_npz(path):
    """A dataset must be an ``.npz`` archive (numpy's own message for another file speaks of pickles)."""
    import zipfile
    path = Path(path)
    if path.is_file() and not zipfile.is_zipfile(path):
        raise UserError(f"cannot load dataset {path}: not an .npz archive (the format `metampc collect` writes)")


def load_model(path):
    from ..learning.checkpoint import CheckpointError, feature_model_from_checkpoint, load_checkpoint
    try:
        return feature_model_from_checkpoint(load_checkpoint(path))
    except CheckpointError as e:
        raise UserError(str(e)) from None


def load_track(path):
    from ..models.track import Track, TrackError
    if path is None:
        return Track.paper()
    try:
        return Track.from_orca_json(path)
    except (TrackError, ValueError, FloatingPointError) as e:  # geometry failures too, named
        raise UserError(str(e) if isinstance(e, TrackError) else f"track {path}: degenerate geometry: {e}") from None
