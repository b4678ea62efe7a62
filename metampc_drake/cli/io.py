"""The command line's files: output paths checked before any work (each on its own, then every
output against every input and every other output, by resolved path and by device and inode:
exit 2), outputs written atomically (:mod:`metampc_drake.files`), and the loaders of input files
that turn a bad file into a :class:`~.errors.UserError` (exit 1) naming it.

Library modules are imported inside the functions (see :mod:`.common`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from ..files import OutputError, file_kind, identity, write_target, write_text_atomic
from ..files.output import TEMP_SUFFIX
from .errors import UsageError, UserError

__all__ = ["check_output_file", "check_output_dir", "plot_extensions", "check_plot", "PathRoles", "write_json",
           "naming", "print_wrote", "load_model", "load_track"]


# ----------------------------------------------------------------------------- single outputs

def _probe_directory(directory: Path, path: Path, option: str):
    """Create and remove a temporary file in ``directory``: the one honest test that the output's
    temporary file can be made there (``os.access`` says yes to root on a read-only mount, and
    of /proc)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    probe = directory / f".{path.name or 'output'}.{os.getpid()}.probe{TEMP_SUFFIX}"
    try:
        os.close(os.open(probe, flags, 0o600))
    except OSError as e:
        raise UsageError(f"{option} {path}: cannot create a file in {directory}: {e.strerror or e}") from None
    with contextlib.suppress(OSError):
        os.unlink(probe)


def _writable_ancestor(path: Path, option: str):
    """The nearest existing ancestor of ``path`` must be a directory where a file can be created
    (the missing ones are created when the output is written)."""
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{option} {path}: {parent} is not a directory")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise UsageError(f"{option} {path}: directory {parent} is not writable")
            _probe_directory(parent, path, option)
            return


def check_output_file(path, option, extensions=None):
    """Refuse (exit 2) an output file that could not be written, before any work: a directory, a
    FIFO or device (outputs are renamed into place), a read-only file, a parent that is a file or
    where no file can be created; ``extensions``: the allowed suffixes."""
    if path is None:
        return
    path = Path(path)
    target = write_target(path)
    if target.is_dir():
        raise UsageError(f"{option} {path}: is a directory")
    if target.exists():
        mode = target.stat().st_mode
        kind = file_kind(mode)
        if kind != "a regular file":
            raise UsageError(f"{option} {path}: is {kind}, not a regular file (an output is written "
                             "completely, then renamed into place)")
        if not os.access(target, os.W_OK):
            raise UsageError(f"{option} {path}: file is not writable")
    if extensions is not None and path.suffix.lower().lstrip(".") not in extensions:
        raise UsageError(f"{option} {path}: {'no file extension' if not path.suffix else 'cannot write ' + path.suffix} "
                         f"(choose one of {', '.join('.' + e for e in sorted(extensions))})")
    _writable_ancestor(target, option)


def check_output_dir(path, option, files=(), trees=()):
    """Refuse (exit 2) an output directory that is a file or where no file can be created, and
    one whose ``files`` (names the command writes in it) are not regular files or whose ``trees``
    (subdirectories it writes) are not directories, before any work."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise UsageError(f"{option} {path}: exists and is not a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UsageError(f"{option} {path}: directory is not writable")
        _probe_directory(path, path / "x", option)
        for name in files:
            target = write_target(path / name)
            if target.exists() and not target.is_file():
                raise UsageError(f"{option} {path}: its {name} is {file_kind(target.stat().st_mode)}, not a regular "
                                 "file (the command writes that file)")
            if target.exists() and not os.access(target, os.W_OK):
                raise UsageError(f"{option} {path}: its {name} is not writable")
        for name in trees:
            sub = path / name
            if sub.exists() and not sub.is_dir():
                raise UsageError(f"{option} {path}: its {name} is {file_kind(sub.stat().st_mode)}, not a directory")
        return
    _writable_ancestor(path, option)


def plot_extensions():
    """The file types matplotlib can write (its canvas says which)."""
    from matplotlib.backend_bases import FigureCanvasBase
    return set(FigureCanvasBase.get_supported_filetypes())


def check_plot(path, option="--plot"):
    if path is not None:
        check_output_file(path, option, plot_extensions())


# ----------------------------------------------------------------------------- outputs against inputs

@dataclass(frozen=True)
class _Role:
    option: str
    path: Path
    output: bool
    tree: bool = False  #: a directory whose whole contents are this output
    owner: str | None = None  #: the output directory (option and path) that this file belongs to

    @property
    def resolved(self) -> Path:
        return Path(os.path.realpath(self.path))

    def label(self) -> str:
        if self.owner is None:
            return f"{self.option} {self.path}"
        return f"{self.path} ({'the folder' if self.tree else 'the file'} {self.owner} writes)"


class PathRoles:
    """The files a command reads and writes, checked against each other before any work: an output
    that is an input, or two outputs that are one file (the same resolved path, or the same device
    and inode: a hard link), or a file inside a directory that an output owns, is refused (exit 2)."""

    def __init__(self):
        self.roles: list[_Role] = []

    def input(self, option, path):
        if path is not None:
            self.roles.append(_Role(option, Path(path), False))
        return self

    def output(self, option, path):
        if path is not None:
            self.roles.append(_Role(option, Path(path), True))
        return self

    def output_dir(self, option, path, files=(), trees=()):
        """The files ``files`` and subdirectories ``trees`` that a command writes in the directory
        ``path``."""
        if path is None:
            return self
        path = Path(path)
        for name in files:
            self.roles.append(_Role(option, path / name, True, owner=f"{option} {path}"))
        for name in trees:
            self.roles.append(_Role(option, path / name, True, tree=True, owner=f"{option} {path}"))
        return self

    @staticmethod
    def _clash(a: _Role, b: _Role) -> str | None:
        ra, rb = a.resolved, b.resolved
        for tree, other, r_tree, r_other in ((a, b, ra, rb), (b, a, rb, ra)):
            if tree.tree and (r_other == r_tree or r_tree in r_other.parents):
                return "inside"
        if ra == rb:
            return "same"
        ia, ib = identity(a.path), identity(b.path)
        return "same" if ia is not None and ia == ib else None

    def check(self):
        """Raise :class:`UsageError` for the first clash (see the class docstring)."""
        for i, a in enumerate(self.roles):
            for b in self.roles[i + 1:]:
                if not (a.output or b.output):
                    continue  # two inputs may be one file
                clash = self._clash(a, b)
                if clash is None:
                    continue
                out, other = (a, b) if a.output and (a.owner is None or not b.output) else (b, a)
                if clash == "inside":
                    inner, tree = (a, b) if b.tree else (b, a)
                    raise UsageError(f"{inner.label()}: is inside {tree.label()}")
                if other.output:
                    raise UsageError(f"{out.label()} and {other.label()} are the same file: two outputs "
                                     "would overwrite each other")
                raise UsageError(f"{out.label()}: is the input {other.label()} (the same file): "
                                 "writing it would destroy the input")


# ----------------------------------------------------------------------------- writing

def _finite_json(obj):
    """``obj`` with every non-finite float as None: JSON has no NaN or Infinity (``json.dumps``
    would write bare ``NaN`` tokens that strict readers refuse)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_json(v) for v in obj]
    return obj


def _json_text(payload) -> str:
    return json.dumps(_finite_json(payload), indent=2, allow_nan=False) + "\n"


def write_json(path, payload, option="--json"):
    """Write ``payload`` as JSON atomically (:func:`~metampc_drake.files.write_text_atomic`);
    returns the path (None: nothing asked).  A failed write is an
    :class:`~metampc_drake.files.OutputError` (exit 5), the target untouched."""
    if path is None:
        return None
    return write_text_atomic(path, _json_text(payload), what=f"{option} {path}")


@contextlib.contextmanager
def naming(option, path):
    """An :class:`~metampc_drake.files.OutputError` of writing ``path`` names ``option`` too
    (the library writers know the path only)."""
    try:
        yield
    except OutputError as e:
        text = str(e)
        if text.startswith(f"cannot write {path}"):
            text = f"cannot write {option} {text[len('cannot write '):]}"
        raise OutputError(text, e.errno) from None


def print_wrote(*paths):
    """``wrote PATH`` on stdout for each file written (None: not asked for), after all of them."""
    for path in paths:
        if path is not None:
            print(f"wrote {path}")


# ----------------------------------------------------------------------------- inputs

def load_model(path, *, system, method=None, input_dim=1, output_dim=None, option="--checkpoint", label=None):
    """The run-time feature model of the checkpoint ``path`` and what a result records of it (its
    resolved path, method, system and the SHA-256 of the bytes loaded): refused (exit 1) unless it
    is a valid checkpoint of ``system`` (None: any) and, given, of ``method`` (the controller it is
    raced with), with ``input_dim`` inputs and ``output_dim`` outputs (None: any); ``label`` names
    the system in that message (default ``system``)."""
    from ..learning.checkpoint import CheckpointError, feature_model_from_checkpoint, read_checkpoint
    try:
        ckpt, sha = read_checkpoint(path)
    except CheckpointError as e:
        raise UserError(str(e)) from None
    if system is not None and ckpt["system"] != system:
        raise UserError(f"{option} {path}: a checkpoint for the {ckpt['system']!r} system, not the {system!r} one "
                        "this command runs")
    if method is not None and ckpt["method"] != method:
        raise UserError(f"{option} {path}: a checkpoint of method {ckpt['method']!r}, not {method!r} (the controller "
                        "given): pass the checkpoint of that method")
    model = feature_model_from_checkpoint(ckpt)
    if ((input_dim is not None and model.features.input_dim != input_dim)
            or (output_dim is not None and model.output_dim != output_dim)):
        raise UserError(f"{option} {path}: not a {label or system} checkpoint (input_dim {model.features.input_dim}, output_dim "
                        f"{model.output_dim}; expected {input_dim} and {output_dim})")
    return model, {"path": str(Path(path).resolve()), "method": ckpt["method"], "system": ckpt["system"],
                   "sha256": sha}


def load_track(path):
    """The track of ``--track`` (None: the paper's), a bad file refused (exit 1) by name."""
    from ..models.track import Track, TrackError
    if path is None:
        return Track.paper()
    try:
        return Track.from_orca_json(path)
    except TrackError as e:
        raise UserError(str(e)) from None
    except (ValueError, FloatingPointError, OverflowError, ZeroDivisionError) as e:  # geometry failures, named
        raise UserError(f"track {path}: degenerate geometry: {type(e).__name__}: {e}") from None
