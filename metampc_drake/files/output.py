"""Atomic output files: every file the package writes (JSON, plots, Meshcat HTML, checkpoints,
datasets, evaluation files, SVGs) is written to a unique temporary file in its target's directory
and renamed into place once complete.  An existing file is untouched until the new one is whole;
on any failure (a full disk, a file-size limit, an interrupt) the temporary file is removed and
the target is as it was.  A symbolic link is written through (its target replaced, the link
kept).  Standard library only.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

__all__ = ["OutputError", "atomic_file", "write_atomic", "write_text_atomic", "write_target", "remove_in_flight",
           "TEMP_SUFFIX"]

#: the temporary files' names: ``.NAME.<random>.tmp`` beside the target (hidden, never a user's name)
TEMP_SUFFIX = ".tmp"


class OutputError(OSError):
    """An output file could not be written (its target is as it was, no temporary file is left):
    the message names the file and the reason (e.g. no space left on the device); ``errno`` is the
    failure's."""

    def __init__(self, message: str, errno: int | None = None):
        super().__init__(message)
        self.errno = errno

    def __str__(self):
        return self.args[0]


#: the temporary files being written now: what a process that must end at once (a signal handler)
#: removes first (:func:`remove_in_flight`)
_IN_FLIGHT: set = set()


def remove_in_flight() -> None:
    """Remove every temporary file being written (for a process about to end at once, e.g. on
    Ctrl-C: no temporary is left and no target changes)."""
    for tmp in list(_IN_FLIGHT):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    _IN_FLIGHT.clear()


def write_target(path) -> Path:
    """The file that writing ``path`` replaces: ``path`` itself, or the file its symbolic link(s)
    point to."""
    path = Path(path)
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def _temporary(target: Path) -> tuple[int, Path]:
    """A new file ``.NAME.<random>.tmp`` in the target's directory, opened for writing (mode 0666
    less the umask, as a new file's)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}{TEMP_SUFFIX}")
        _IN_FLIGHT.add(tmp)  # (before it exists: a signal between the two finds nothing to remove)
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            _IN_FLIGHT.discard(tmp)
            continue
        except BaseException:
            _IN_FLIGHT.discard(tmp)
            raise
    raise FileExistsError(f"no free temporary name beside {target}")


@contextlib.contextmanager
def atomic_file(path, what: str | None = None) -> Iterator[BinaryIO]:
    """``with atomic_file(path) as f: f.write(...)``: ``f`` is a binary file in ``path``'s directory
    (missing directories are created) that replaces ``path`` when the block ends without an
    exception; otherwise it is removed.  An :class:`OSError` becomes an :class:`OutputError`
    naming ``what`` (default: the path)."""
    path = Path(path)
    target = write_target(path)
    name = what or str(path)
    tmp = None
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _temporary(target)
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        try:  # an existing file keeps its permissions
            os.chmod(tmp, stat.S_IMODE(os.stat(target).st_mode))
        except FileNotFoundError:
            pass
        os.replace(tmp, target)
        _IN_FLIGHT.discard(tmp)
        tmp = None
    except OSError as e:
        if isinstance(e, OutputError):
            raise
        raise OutputError(f"cannot write {name}: {e.strerror or e}", e.errno) from None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            _IN_FLIGHT.discard(tmp)


def write_atomic(path, write: Callable[[BinaryIO], object], what: str | None = None) -> Path:
    """Write ``path`` atomically by ``write(f)`` on a binary file (see :func:`atomic_file`)."""
    with atomic_file(path, what) as f:
        write(f)
    return Path(path)


def write_text_atomic(path, text: str, what: str | None = None, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_file`)."""
    data = text.encode(encoding)
    return write_atomic(path, lambda f: f.write(data), what)
