"""Input files opened without blocking: a FIFO, a character device (``/dev/zero``, a terminal), a
socket or a directory given where a file is read is refused at once, not waited on (``open`` of a
FIFO blocks until a writer comes).  The check is on the opened descriptor (``fstat``), so the
file read is the file checked.  Also the identity of files (device and inode), by which an output
that is also an input is recognized.  Standard library only.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import BinaryIO

__all__ = ["NotARegularFile", "open_regular", "read_regular", "file_kind", "identity"]


class NotARegularFile(OSError):
    """A path that is not a regular file (a FIFO, a device, a socket, a directory)."""


def file_kind(mode: int) -> str:
    """What a file of ``st_mode`` is, in words."""
    for test, name in ((stat.S_ISREG, "a regular file"), (stat.S_ISDIR, "a directory"),
                       (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def open_regular(path) -> BinaryIO:
    """``path`` opened for binary reading, refused with :class:`NotARegularFile` unless it is a
    regular file (opened with ``O_NONBLOCK``, so a FIFO without a writer does not block, then
    checked by ``fstat``)."""
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0)
    fd = os.open(path, flags)
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise NotARegularFile(errno.EISDIR if stat.S_ISDIR(mode) else errno.EINVAL,
                                  f"{file_kind(mode)}, not a regular file", str(path))
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path, limit: int | None = None) -> bytes:
    """The bytes of the regular file ``path`` (:func:`open_regular`); with ``limit``, at most
    ``limit + 1`` bytes are read (so that a caller can tell a file beyond its limit)."""
    with open_regular(path) as f:
        return f.read() if limit is None else f.read(limit + 1)


def identity(path) -> tuple[int, int] | None:
    """``(device, inode)`` of the file ``path`` names (links followed), or None if there is none."""
    try:
        st = os.stat(Path(path))
    except (OSError, ValueError):
        return None
    return st.st_dev, st.st_ino
