"""Track data on input: the ORCA file format, its caps, reading, and :class:`TrackError`.

A track file or dict comes from a user, so it is checked as hostile input: the caps (below,
each with its reason) before anything is parsed or converted, then keys, lengths and finite
values; each refusal is a :class:`TrackError` (a ``ValueError``) naming the problem.  The
geometric checks are the :class:`~metampc_drake.models.track.Track` constructor's.

The ORCA format (Liniger's ``track.json``): a JSON object with six equally long number arrays
``X, Y`` (centre line), ``X_i, Y_i`` (inner) and ``X_o, Y_o`` (outer boundary), entry ``k`` of
the boundaries belonging to centre point ``k``.  The loop is closed implicitly: the first
point is not repeated at the end, as in ORCA's own file; a last point on the first (within
1e-9 of the track's size) is accepted and dropped, a gap of more than :data:`CLOSURE_FACTOR`
mean point spacings refused as "not closed".
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict

import numpy as np

from ..files import NotARegularFile, read_regular

__all__ = [
    "TrackError", "ORCA_KEYS", "CLOSURE_FACTOR", "MIN_POINTS", "MAX_POINTS", "MAX_FILE_BYTES",
    "MAX_LENGTH_M", "MIN_EXTENT_M", "MAX_EXTENT_M", "validate_arrays", "read_track_json",
]

#: The ORCA format's keys: centre line, inner and outer boundary.
ORCA_KEYS = ("X", "Y", "X_i", "Y_i", "X_o", "Y_o")
#: A track is "closed" if its first and last centre points are at most this many mean
#: point spacings apart (ORCA's own file: 0.042 m, 1.15 times its mean spacing of 0.036 m).
CLOSURE_FACTOR = 3.0
#: Minimum number of centre points.
MIN_POINTS = 10
#: plausible size of a track's centre line (diagonal of its bounding box), in metres
MIN_EXTENT_M, MAX_EXTENT_M = 0.1, 1e4
#: Largest track file read (bytes): a 200 000-point track in full double precision takes
#: about 25 MB of JSON.  Only this many bytes (plus one) are ever read.
MAX_FILE_BYTES = 64 * 2 ** 20
#: Most centre points a track may have.
MAX_POINTS = 200_000
#: Longest centre line (m): the projection search samples it every 5 mm.
MAX_LENGTH_M = 2e4


class TrackError(ValueError):
    """A track file or track data is unusable; the message names the problem."""


#: JSON values that are not numbers, named as a track file shows them
_JSON_NAMES = {str: "a string", bool: "true/false", type(None): "null", dict: "an object", list: "an array"}


def _fits_float(v: int) -> bool:
    try:
        float(v)
    except OverflowError:
        return False
    return True


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _not_a_number(name: str, index: int, value) -> TrackError:
    what = "true/false" if isinstance(value, np.bool_) else _JSON_NAMES.get(type(value), f"a {type(value).__name__}")
    shown = f" ({value!r})" if isinstance(value, str) else ""
    return TrackError(f"track array {name!r} holds {what}{shown} at index {index}: coordinates are numbers")


def _as_coordinate_array(name: str, value) -> np.ndarray:
    """``value`` as a 1-D float array: a list of numbers (ints and floats, not true/false, null or
    strings, which numpy would turn into 1.0, NaN or a parsed number), or a real numeric array
    (not complex, bool, string or object)."""
    if isinstance(value, (list, tuple)):
        index = None
        if not set(map(type, value)) <= {int, float}:  # (the common case checked at once)
            index = next((i for i, v in enumerate(value) if not _is_number(v)), None)
        if index is not None:
            if isinstance(value[index], (list, tuple)):
                raise TrackError(f"track array {name!r} must be one-dimensional (a list of numbers), "
                                 f"got a nested list at index {index}")
            raise _not_a_number(name, index, value[index])
        try:
            return np.array(value, dtype=float)
        except OverflowError:  # an integer beyond float's range (JSON allows 10**400)
            index = next(i for i, v in enumerate(value) if isinstance(v, int) and not _fits_float(v))
            raise TrackError(f"track array {name!r} holds an integer too large for a float at index {index} "
                             f"({len(str(abs(value[index])))} digits)") from None
    if isinstance(value, np.ndarray) or hasattr(value, "__array__"):
        a = np.asarray(value)
        if a.dtype.kind not in "iuf":
            what = {"c": "complex", "b": "boolean", "U": "string", "S": "bytes", "O": "object"}.get(a.dtype.kind,
                                                                                               str(a.dtype))
            raise TrackError(f"track array {name!r} is {what} (dtype {a.dtype}): coordinates are real numbers")
        if a.ndim != 1:
            raise TrackError(f"track array {name!r} must be one-dimensional, got shape {a.shape}")
        return a.astype(float)
    raise TrackError(f"track array {name!r} is not a list of numbers (got {type(value).__name__})")


def validate_arrays(data: Dict[str, object]) -> Dict[str, np.ndarray]:
    """The six ORCA arrays of ``data`` as float arrays, checked for presence, the point cap
    (before any conversion), shape, equal lengths and finite values."""
    missing = [k for k in ORCA_KEYS if k not in data]
    if missing:
        raise TrackError(f"track is missing key(s) {missing}; the ORCA format needs "
                         f"{list(ORCA_KEYS)}")
    for k in ORCA_KEYS:
        if isinstance(data[k], (str, bytes, dict)):
            raise TrackError(f"track array {k!r} is not a list of numbers (got {type(data[k]).__name__})")
        if hasattr(data[k], "__len__") and len(data[k]) > MAX_POINTS:
            raise TrackError(f"track has too many points: {len(data[k])} in {k!r} > {MAX_POINTS}")
    arr = {k: _as_coordinate_array(k, data[k]) for k in ORCA_KEYS}
    lengths = {k: len(v) for k, v in arr.items()}
    if len(set(lengths.values())) != 1:
        raise TrackError(f"track arrays have different lengths: {lengths}")
    for k, v in arr.items():
        bad = ~np.isfinite(v)
        if bad.any():
            raise TrackError(f"track array {k!r} contains NaN/inf (first at index "
                             f"{int(np.argmax(bad))})")
    n = lengths["X"]
    if n < MIN_POINTS:
        raise TrackError(f"track has too few points: {n} < {MIN_POINTS}")
    if n > MAX_POINTS:
        raise TrackError(f"track has too many points: {n} > {MAX_POINTS}")
    return arr


def _read_track_text(path: Path) -> str:
    """The file's text, refused unread beyond :data:`MAX_FILE_BYTES` (at most the cap plus one
    byte is read) and refused at once if not a regular file (a FIFO is not waited on, a device
    such as ``/dev/zero`` not read)."""
    try:
        raw = read_regular(path, MAX_FILE_BYTES)
    except NotARegularFile as exc:
        raise TrackError(f"cannot read track file {path}: it is {exc.strerror}") from None
    except OSError as exc:
        raise TrackError(f"cannot read track file {path}: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise TrackError(f"track file {path} is larger than {MAX_FILE_BYTES // 2 ** 20} MB")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise TrackError(f"cannot read track file {path}: not UTF-8 text ({exc})") from None


def read_track_json(path: Path):
    """The parsed JSON of a track file (not yet validated as a track): a file too large, not
    text, not a JSON object or not parseable is refused by name."""
    text = _read_track_text(path)
    start = text.lstrip()[:1]
    if start != "{":
        what = "it is empty" if not start else f"it starts with {text.lstrip()[:20]!r}"
        raise TrackError(f"track file {path} is not a JSON object with keys {list(ORCA_KEYS)} ({what})")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise TrackError(f"track file {path} is not valid JSON: {exc}") from None
    except ValueError as exc:  # e.g. an integer literal of more than 4300 digits
        raise TrackError(f"track file {path} holds an unreadable number: {str(exc).split(';')[0]}") from None
    except RecursionError:
        raise TrackError(f"track file {path} is not valid track JSON: nested too deeply") from None
