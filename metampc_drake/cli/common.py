"""What every command shares: argument types (argparse exits 2 on a bad value), the one-line
user error (exit 1), the thread limits, the JSON output and the loaders of input files that
turn a bad file into a :class:`UserError`.

Library modules are imported inside the functions of the CLI: numpy and torch must not load
before :func:`single_thread` has set the thread limits, and ``--help`` stays quick.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from ..bench_variants import RTI_TIGHTENING
from ..defaults import RTI_QP_FORMS


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit status 1."""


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


def forgetting_arg(text):
    value = finite_float(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {value}")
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

def add_common(p, solvers=("snopt", "ipopt")):
    """``--json`` and ``--solver``."""
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON here")
    p.add_argument("--solver", choices=solvers, default="snopt",
                   help="snopt or ipopt: the full NLP" + (", rti: one QP per step (real-time iteration)"
                                                          if "rti" in solvers else "") + " (default snopt)")


def add_rti_tightening(p, what="the controller's track band"):
    p.add_argument("--rti-tightening", type=nonnegative_float, default=0.0, metavar="M",
                   help=f"with --solver rti, narrow {what} by M metres on each side (the "
                        f"violation is still measured against the nominal margin; {RTI_TIGHTENING} kept "
                        "the ground-truth RTI within the NLP's violation: docs/results.md; default 0)")


def add_rti_qp(p, what="of the controller"):
    p.add_argument("--rti-qp", choices=RTI_QP_FORMS, default="auto",
                   help=f"with --solver rti, the QP form {what}: deviation (Δ = z − z̄, solved to "
                        "its tolerance), plan (the plan's variables, whose interior point stops "
                        "early), auto (deviation for the ground truth, plan for the others: "
                        "docs/mpcc.md; default)")


def check_rti_options(args):
    if args.rti_qp != "auto" and args.solver != "rti":
        raise UserError(f"--rti-qp {args.rti_qp} is for --solver rti (got --solver {args.solver})")
    if args.rti_tightening and args.solver != "rti":
        raise UserError(f"--rti-tightening is for --solver rti (got --solver {args.solver})")


# ----------------------------------------------------------------------------- input and output

def write_json(path, payload):
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    os.replace(tmp, path)
    print(f"wrote {path}")


def load_model(path):
    from ..features.checkpoint import CheckpointError, feature_model_from_checkpoint, load_checkpoint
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
