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


def _as_coordinate_array(name: str, value) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrackError(f"track array {name!r} is not a list of numbers ({exc})") from None
    if a.ndim != 1:
        raise TrackError(f"track array {name!r} must be one-dimensional, got shape {a.shape}")
    return a


def validate_arrays(data: Dict[str, object]) -> Dict[str, np.ndarray]:
    """The six ORCA arrays of ``data`` as float arrays, checked for presence, the point cap
    (before any conversion), shape, equal lengths and finite values."""
    missing = [k for k in ORCA_KEYS if k not in data]
    if missing:
        raise TrackError(f"track is missing key(s) {missing}; the ORCA format needs "
                         f"{list(ORCA_KEYS)}")
    for k in ORCA_KEYS:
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
    """The file's text, refused unread beyond :data:`MAX_FILE_BYTES` (a device such as
    ``/dev/zero`` included: at most the cap plus one byte is read)."""
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise TrackError(f"track file {path} is larger than {MAX_FILE_BYTES // 2 ** 20} MB "
                             f"({size} bytes)")
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise TrackError(f"cannot read track file {path}: {exc}") from None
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
