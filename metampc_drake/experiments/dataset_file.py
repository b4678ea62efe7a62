"""Dataset files (``.npz`` archives of ``metampc collect`` and ``collect-tires``) read as hostile
input: a regular file only (a FIFO or device refused at once, not waited on), a zip archive,
no pickles, and every array checked for its count, shape, type and finite values before a task is
built from it.  Each refusal is a :class:`DatasetError` (a ``ValueError``) naming the file, the
array and the problem.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ..files import NotARegularFile, open_regular

__all__ = ["DatasetError", "MAX_TASKS", "NpzReader"]

#: most tasks a dataset may hold (the shipped ones: 7)
MAX_TASKS = 1000


class DatasetError(ValueError):
    """A dataset file that cannot be used; the message names the file and the problem."""


class NpzReader:
    """``with NpzReader(path, fmt) as z:``, then checked reads of its arrays."""

    def __init__(self, path, fmt: str, what: str):
        self.path, self.fmt, self.what = Path(path), fmt, what
        self._file = self._z = None

    def __enter__(self):
        try:
            self._file = open_regular(self.path)
        except NotARegularFile as e:
            raise DatasetError(f"{self.path}: it is {e.strerror}") from None
        except OSError as e:
            raise DatasetError(f"{self.path}: {e.strerror or e}") from None
        try:
            if not zipfile.is_zipfile(self._file):
                raise DatasetError(f"{self.path}: not an .npz archive (the format `metampc collect` writes)")
            self._file.seek(0)
            self._z = np.load(self._file, allow_pickle=False)
        except DatasetError:
            self._file.close()
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            self._file.close()
            raise DatasetError(f"{self.path}: not a readable .npz archive ({e})") from None
        if "format" not in self._z.files or self._z["format"].shape != () or str(self._z["format"]) != self.fmt:
            self.close()
            raise DatasetError(f"{self.path}: not a {self.what} (format {self.fmt!r} expected)")
        return self

    @staticmethod
    def format_of(path) -> str | None:
        """The ``format`` string of the ``.npz`` archive ``path`` (None: it has none); a file that is not
        a regular file or not an archive is a :class:`DatasetError`."""
        path = Path(path)
        try:
            with open_regular(path) as f:
                if not zipfile.is_zipfile(f):
                    raise DatasetError(f"{path}: not an .npz archive (the format `metampc collect` writes)")
                f.seek(0)
                with np.load(f, allow_pickle=False) as z:
                    return str(z["format"]) if "format" in z.files and z["format"].shape == () else None
        except NotARegularFile as e:
            raise DatasetError(f"{path}: it is {e.strerror}") from None
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            if isinstance(e, DatasetError):
                raise
            raise DatasetError(f"{path}: not a readable .npz archive ({e})") from None

    def __exit__(self, *exc):
        self.close()
        return False

    def close(self):
        if self._z is not None:
            self._z.close()
        if self._file is not None:
            self._file.close()

    def _get(self, key) -> np.ndarray:
        if key not in self._z.files:
            raise DatasetError(f"{self.path}: missing array {key!r}")
        try:
            return self._z[key]
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
            raise DatasetError(f"{self.path}: array {key!r} is unreadable ({e})") from None

    def integer(self, key, lo=None, hi=None) -> int:
        """A scalar integer array, within [lo, hi]."""
        a = self._get(key)
        if a.shape != () or a.dtype.kind not in "iu":
            raise DatasetError(f"{self.path}: {key!r} must be one integer, got shape {a.shape} of dtype {a.dtype}")
        value = int(a)
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise DatasetError(f"{self.path}: {key!r} = {value} is outside {lo}..{hi}")
        return value

    def text(self, key) -> str:
        a = self._get(key)
        if a.shape != () or a.dtype.kind != "U":
            raise DatasetError(f"{self.path}: {key!r} must be one string, got shape {a.shape} of dtype {a.dtype}")
        return str(a)

    def numbers(self, key, shape, *, integer=False) -> np.ndarray:
        """A finite numeric array of ``shape`` (None: any length there; an int: that length); integer
        values only with ``integer``.  Returned as float (int with ``integer``)."""
        a = self._get(key)
        if a.dtype.kind not in ("iu" if integer else "iuf"):
            raise DatasetError(f"{self.path}: {key!r} must hold {'integers' if integer else 'numbers'}, "
                               f"got dtype {a.dtype}")
        if a.ndim != len(shape) or any(n is not None and n != m for n, m in zip(shape, a.shape)):
            want = "(" + ", ".join("K" if n is None else str(n) for n in shape) + ("," if len(shape) == 1 else "") + ")"
            raise DatasetError(f"{self.path}: {key!r} has shape {a.shape}, expected {want}")
        if not integer:
            a = a.astype(float)
            if not np.isfinite(a).all():
                raise DatasetError(f"{self.path}: {key!r} contains NaN/inf (first at flat index "
                                   f"{int(np.argmax(~np.isfinite(a.ravel())))})")
        return a

    def same_length(self, task: int, arrays: dict, minimum: int = 1) -> int:
        """The common first dimension of ``arrays`` (name -> array) of task ``task``, at least ``minimum``."""
        lengths = {k: len(v) for k, v in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise DatasetError(f"{self.path}: task {task}'s arrays have unequal lengths {lengths}")
        n = next(iter(lengths.values()))
        if n < minimum:
            raise DatasetError(f"{self.path}: task {task} is empty ({n} samples)")
        return n
