"""Race-track geometry: arc-length splines of the centre line, widths, projection.

Plain numpy/scipy; no Drake.

File format (ORCA, Liniger's ``track.json``)
--------------------------------------------
A JSON object with six equally long number arrays ``X, Y`` (centre line), ``X_i, Y_i``
(inner boundary) and ``X_o, Y_o`` (outer boundary); entry ``k`` of the boundaries belongs to
centre point ``k``.  The loop is closed implicitly: the first point is NOT repeated at the
end (that is how ORCA's own file is written: its first and last centre points are 0.042 m
apart, 1.15 times its mean spacing of 0.036 m).  On reading, a last point that coincides
with the first (within 1e-9 of the track's size) is accepted and dropped; a gap larger than
:data:`CLOSURE_FACTOR` (3) times the mean point spacing is refused as "not closed".
:meth:`Track.to_orca_json` writes the ORCA convention (no repeated point).

Limits
------
A file is read only up to :data:`MAX_FILE_BYTES` (64 MB); a track has at most
:data:`MAX_POINTS` (200 000) centre points, a centre line at most :data:`MAX_LENGTH_M`
(20 km) long and a size (bounding-box diagonal) within [:data:`MIN_EXTENT_M`,
:data:`MAX_EXTENT_M`].  The checks (self-intersections, crossings, the half widths along the
normals) take O(n log n) in the number of points.  Each refusal is a :class:`TrackError`
(a ``ValueError``) whose message names the problem.

Conventions
-----------
* Arc length ``s`` of the centre line, from the first point, in the direction of the point
  order (the driving direction); every query wraps ``s`` modulo the lap length.  The
  periodic cubic spline is re-parametrized three times so that its knots sit at their
  true arc length (Gauss-Legendre); inside a segment the speed ``|dc/ds|`` is 1 only to
  within the cubic's variation.
* Left / right are seen in the driving direction.  For a counter-clockwise track the inner
  boundary is on the left.
* Contouring error ``e_c = n(s)·(p − c(s))`` with ``n`` the LEFT unit normal: positive =
  the point is left of the centre line.  (Liniger's MPCC uses the opposite sign.)
* Lag error ``e_l = −t(s)·(p − c(s))`` with ``t`` the unit tangent: positive = the point is
  behind the reference point ``c(s)`` (Liniger's sign).  At the orthogonal projection
  returned by :meth:`Track.project` it is zero up to round-off.
* Curvature positive for a left turn; heading ``atan2`` of the tangent in ``(−π, π]``.
* Half widths: distance from the centre line to each boundary along the normal, left and
  right, linearly interpolated in ``s`` between the centre points.
"""

from __future__ import annotations

import json
import math
from bisect import bisect_right
from importlib import resources
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

__all__ = [
    "Track",
    "TrackError",
    "ORCA_KEYS",
    "CLOSURE_FACTOR",
    "MIN_POINTS",
    "MAX_POINTS",
    "MAX_FILE_BYTES",
    "MAX_LENGTH_M",
    "build_paper_track",
    "write_paper_track_json",
]

ORCA_KEYS = ("X", "Y", "X_i", "Y_i", "X_o", "Y_o")
#: A track is "closed" if its first and last centre points are at most this many mean
#: point spacings apart.
CLOSURE_FACTOR = 3.0
#: Minimum number of centre points.
MIN_POINTS = 10
#: Spacing of the dense sampling used for the coarse projection search (m, upper bound).
_DENSE_SPACING = 0.005

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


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


# --------------------------------------------------------------------------- geometry helpers
def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _signed_area(P: np.ndarray) -> float:
    """Shoelace area of the closed polygon P (N, 2); > 0 for counter-clockwise."""
    x, y = P[:, 0], P[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _closed_segments(P: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    return P, np.roll(P, -1, axis=0)


def _split_segments(P0: np.ndarray, P1: np.ndarray, h: float) -> Tuple[np.ndarray, np.ndarray]:
    """Split segments ``P0[k] → P1[k]`` into pieces no longer than ``h``.

    Returns the pieces' midpoints (K, 2) and the index of the segment each belongs to (K,),
    in segment order.  A point of a segment is within ``h / 2`` of its piece's midpoint, so
    segments that meet have pieces whose midpoints are at most ``h`` apart.
    """
    e = P1 - P0
    k = np.maximum(1, np.ceil(np.hypot(e[:, 0], e[:, 1]) / h)).astype(np.intp)
    seg = np.repeat(np.arange(len(P0)), k)
    first = np.repeat(np.cumsum(k) - k, k)
    f = ((np.arange(len(seg)) - first) + 0.5) / k[seg]
    return P0[seg] + f[:, None] * e[seg], seg


def _piece_length(*polylines: np.ndarray) -> Tuple[float, float]:
    """Piece length ``h`` (the mean segment length of the closed polylines) and a round-off
    pad for neighbour searches (far below any point spacing a track may have)."""
    n = sum(len(P) for P in polylines)
    total = sum(float(np.sum(np.hypot(*(np.roll(P, -1, axis=0) - P).T))) for P in polylines)
    size = max(float(np.max(np.abs(P))) for P in polylines)
    pad = 1e-9 * size + 1e-300
    return max(total / n, pad), pad


def _crossing_pairs(A0, A1, B0, B1, same: bool, what: str = "track"):
    """First index pair (i, j) (smallest i, then smallest j) where segment A_i properly
    crosses segment B_j, or None.

    A proper crossing has the endpoints of each segment strictly on opposite sides of the
    other; segments that only touch (shared endpoints of neighbours) do not count.
    With ``same`` the pairs with j <= i are ignored (self-intersection of one polyline).
    Only segments that come within the piece length of each other are tested (pairs of
    pieces of :func:`_split_segments` from a KD-tree): O(n log n) for polylines whose points
    are spread along them, and the pair that testing every pair finds, as crossing segments
    meet.
    """
    h, pad = _piece_length(A0, B0)
    mid_a, seg_a = _split_segments(A0, A1, h)
    mid_b, seg_b = (mid_a, seg_a) if same else _split_segments(B0, B1, h)
    mid = mid_a if same else np.vstack([mid_a, mid_b])
    tree = cKDTree(mid)
    # points bunched far more densely than their mean spacing would make the pairs
    # quadratic in number: estimated from a sample, refused before they are formed
    sample = np.random.default_rng(0).choice(len(mid), min(len(mid), 2000), replace=False)
    est = float(np.mean(tree.query_ball_point(mid[sample], h + pad, return_length=True))) * len(mid) / 2
    if est > max(1e6, 50.0 * len(mid)):
        raise TrackError(f"{what}: points too unevenly spaced to check (about {est:.2g} pairs of "
                         f"pieces lie within the mean point spacing {h:.3g} m)")
    if same:
        pairs = tree.query_pairs(h + pad, output_type="ndarray")
        i, j = seg_a[pairs[:, 0]], seg_a[pairs[:, 1]]
        i, j = np.minimum(i, j), np.maximum(i, j)
        keep = j > i
    else:
        pairs = tree.query_pairs(h + pad, output_type="ndarray")
        p, q = pairs.min(axis=1), pairs.max(axis=1)  # an A piece comes first
        keep = (p < len(mid_a)) & (q >= len(mid_a))
        i, j = seg_a[p[keep]], seg_b[q[keep] - len(mid_a)]
        keep = slice(None)
    m = len(B0)
    key = np.unique(i[keep].astype(np.int64) * m + j[keep])  # sorted: smallest i, then j
    i, j = key // m, key % m
    a0, a1 = A0[i], A1[i]
    dA = a1 - a0
    dB = B1[j] - B0[j]
    o1 = _cross(dA, B0[j] - a0)
    o2 = _cross(dA, B1[j] - a0)
    o3 = _cross(dB, a0 - B0[j])
    o4 = _cross(dB, a1 - B0[j])
    hit = np.flatnonzero((o1 * o2 < 0) & (o3 * o4 < 0))
    return (int(i[hit[0]]), int(j[hit[0]])) if len(hit) else None


def _line_segment_hits(o, d, a, b):
    """Parameter ``t`` where the line ``o + t d`` meets the line of segment ``a → b``, and
    whether it meets the segment itself.

    The test uses the sides of the segment's end points (signs of ``d × (a − o)`` and
    ``d × (b − o)``): a vertex shared by two segments has the same side in both, so a line
    through a vertex meets at least one of them (a test on the interpolated parameter along
    the segment can miss both by round-off).
    """
    e = b - a
    den = _cross(d, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = _cross(a - o, e) / den
    side_a = _cross(d, a - o)
    side_b = _cross(d, b - o)
    ok = (np.abs(den) > 1e-15) & (((side_a <= 0.0) & (side_b >= 0.0))
                                  | ((side_a >= 0.0) & (side_b <= 0.0)))
    return t, ok


def _point_segment_distance(p, a, b):
    """Distance from points ``p`` to segments ``a → b`` (broadcast; a point segment allowed)."""
    e = b - a
    ee = np.sum(e * e, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(ee > 0.0, np.sum((p - a) * e, axis=-1) / ee, 0.0)
    q = a + np.clip(u, 0.0, 1.0)[..., None] * e
    return np.hypot(*np.moveaxis(p - q, -1, 0))


def _capsule_levels(poly: np.ndarray):
    """Capsules of runs of consecutive segments of the closed polyline ``poly``.

    Level ``l`` covers segments ``[g 2^l, (g + 1) 2^l)`` by the chord from the run's first
    to its last vertex and the largest distance of the run's vertices from that chord: every
    point of the run is within that radius of the chord (the distance to a segment is convex
    along a segment, so its maximum over the run is at a vertex).  Level 0 is the segments.
    Returns a list of ``(chord_start, chord_end, radius)`` arrays, level 0 first.
    """
    m = len(poly)
    closed = np.vstack([poly, poly[:1]])
    levels = [(closed[:-1], closed[1:], np.zeros(m))]
    size = 1
    while size < m:
        size *= 2
        first = np.arange(0, m, size)
        last = np.minimum(first + size, m)
        A, B = closed[first], closed[last]
        # vertices first..last of each run, against its chord
        count = last - first + 1
        g = np.repeat(np.arange(len(first)), count)
        v = np.repeat(first, count) + np.arange(len(g)) - np.repeat(np.cumsum(count) - count, count)
        r = np.maximum.reduceat(_point_segment_distance(closed[v], A[g], B[g]), np.cumsum(count) - count)
        levels.append((A, B, r))
    return levels


def _ray_hits(origins: np.ndarray, dirs: np.ndarray, poly: np.ndarray,
              chunk: int = 20_000) -> np.ndarray:
    """Signed distance t (along ``dirs``) to the closed polyline ``poly``, smallest |t|.

    ``nan`` where the line through the origin misses the polyline.  Every segment the line
    meets is found by descending :func:`_capsule_levels` (a run of segments is skipped when
    the line passes farther from its chord than its radius), so the result is that of testing
    every segment (ties: the segment listed first), in O(log n) per line for a polyline that
    the line crosses a few times.
    """
    origins = np.asarray(origins, float)
    dirs = np.asarray(dirs, float)
    levels = _capsule_levels(poly)
    a, b = levels[0][0], levels[0][1]
    pad = 1e-9 * float(np.max(np.abs(poly))) + 1e-300
    dn = np.hypot(dirs[:, 0], dirs[:, 1])
    out = np.full(len(origins), np.nan)

    def descend(rows):
        """(line, segment) pairs left at level 0, or None when more than ``budget`` pairs
        would be held at once (then the caller halves the lines)."""
        row, grp = rows, np.zeros(len(rows), np.intp)
        for lev in range(len(levels) - 1, 0, -1):
            A, B, r = levels[lev]
            o, d = origins[row], dirs[row]
            sa, sb = _cross(d, A[grp] - o), _cross(d, B[grp] - o)
            near = (sa * sb <= 0.0) | (np.minimum(np.abs(sa), np.abs(sb)) <= (r[grp] + pad) * dn[row])
            if 2 * int(near.sum()) > budget and len(rows) > 1:
                return None
            row, grp = np.repeat(row[near], 2), 2 * np.repeat(grp[near], 2) + np.tile([0, 1], int(near.sum()))
            keep = grp < len(levels[lev - 1][0])  # the last run of a level may have one child
            row, grp = row[keep], grp[keep]
        return row, grp

    budget = 8 * chunk * 16
    todo = [np.arange(i0, min(i0 + chunk, len(origins))) for i0 in range(0, len(origins), chunk)][::-1]
    while todo:
        rows = todo.pop()
        pairs = descend(rows)
        if pairs is None:  # lines that pass near many segments: fewer at a time
            todo += [rows[len(rows) // 2:], rows[:len(rows) // 2]]
            continue
        row, grp = pairs
        if not len(row):
            continue
        t, ok = _line_segment_hits(origins[row], dirs[row], a[grp], b[grp])
        at = np.where(ok, np.abs(t), np.inf)
        order = np.lexsort((grp, at, row))  # per row: smallest |t|, then the lowest segment
        row, t, at = row[order], t[order], at[order]
        first = np.ones(len(row), bool)
        first[1:] = row[1:] != row[:-1]
        pick = first & np.isfinite(at)
        out[row[pick]] = t[pick]
    return out


def _chord_spline(P: np.ndarray, n_reparam: int = 3) -> Tuple[CubicSpline, np.ndarray]:
    """Periodic cubic spline through the closed point list P (N, 2), parametrized by
    (iteratively refined) arc length.  Returns the spline and the knot parameters (N+1,)."""
    Pc = np.vstack([P, P[:1]])
    t = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(Pc, axis=0).T))])
    cs = CubicSpline(t, Pc, bc_type="periodic")
    for _ in range(n_reparam):
        seg = _interval_lengths(cs, t)
        t = np.concatenate([[0.0], np.cumsum(seg)])
        cs = CubicSpline(t, Pc, bc_type="periodic")
    return cs, t


def _interval_lengths(cs: CubicSpline, t: np.ndarray) -> np.ndarray:
    a, b = t[:-1], t[1:]
    half = 0.5 * (b - a)
    mid = 0.5 * (a + b)
    q = mid[:, None] + half[:, None] * _GL_X[None, :]
    d = cs(q, 1)
    speed = np.hypot(d[..., 0], d[..., 1])
    return half * (speed @ _GL_W)


def _resample_closed_polyline(P: np.ndarray, spacing: float) -> np.ndarray:
    """Uniform resampling (by arc length, linear interpolation) of a closed polyline."""
    Pc = np.vstack([P, P[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(Pc, axis=0).T))])
    n = max(int(round(s[-1] / spacing)), 3)
    q = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(q, s, Pc[:, 0]), np.interp(q, s, Pc[:, 1])])


def _drop_repeats(P: np.ndarray, tol: float) -> np.ndarray:
    keep = np.concatenate([[True], np.hypot(*np.diff(P, axis=0).T) > tol])
    P = P[keep]
    if len(P) > 1 and np.hypot(*(P[0] - P[-1])) <= tol:
        P = P[:-1]
    return P


def _first_loop(P: np.ndarray) -> np.ndarray:
    """One traversal of a closed polyline that may be drawn more than once.

    Figures sometimes trace a closed curve twice; the loop ends at the first segment that,
    after the path has left the start's neighbourhood, passes within 0.2% of the curve's
    size of the start point (the paper's polylines pass 0.3 mm from it).
    """
    P = np.asarray(P, dtype=float)
    scale = float(np.hypot(*np.ptp(P, axis=0)))
    P = _drop_repeats(P, 1e-9 * scale)
    tol = 2e-3 * scale
    far = np.hypot(*(P - P[0]).T) > 0.1 * scale
    if not far.any():
        return P
    k_far = int(np.argmax(far))
    for k in range(k_far, len(P) - 1):
        a, b = P[k], P[k + 1]
        e = b - a
        u = np.clip(np.dot(P[0] - a, e) / np.dot(e, e), 0.0, 1.0)
        if np.hypot(*(a + u * e - P[0])) <= tol:
            return _drop_repeats(P[: k + 1], 1e-9 * scale)
    return P


def _check_turns_once(C: np.ndarray) -> None:
    """Refuse a centre line whose direction does not turn exactly once round (±2π).

    Run after the self-intersection test: a closed polyline without proper crossings that is
    still not simple (drawn twice over itself, or touching itself at a vertex) turns a
    different number of times; so does one that doubles back on itself.
    """
    e = np.roll(C, -1, axis=0) - C
    e_next = np.roll(e, -1, axis=0)
    turn = np.arctan2(_cross(e, e_next), np.sum(e * e_next, axis=1))
    back = np.abs(turn) > math.pi * (1.0 - 1e-9)
    if back.any():
        raise TrackError(f"centre line doubles back on itself at point {(int(np.argmax(back)) + 1) % len(C)}")
    turns = float(np.sum(turn)) / (2.0 * math.pi)
    if round(abs(turns)) >= 2:
        lap = int(np.argmax(np.abs(np.cumsum(turn)) > 2.0 * math.pi + 0.5 * math.pi)) + 1
        raise TrackError(f"centre line goes round more than once (its direction turns {abs(turns):.0f} "
                         f"times; it begins a second round near point {lap})")
    if round(abs(turns)) != 1:
        raise TrackError(f"centre line is not a simple loop: its direction turns {abs(turns):.2g} times "
                         "(it touches or crosses itself, as a figure eight does)")


# --------------------------------------------------------------------------- validation
def _as_coordinate_array(name: str, value) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TrackError(f"track array {name!r} is not a list of numbers ({exc})") from None
    if a.ndim != 1:
        raise TrackError(f"track array {name!r} must be one-dimensional, got shape {a.shape}")
    return a


def _validate_arrays(data: Dict[str, object]) -> Dict[str, np.ndarray]:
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


# --------------------------------------------------------------------------- Track
class Track:
    """A closed race track: centre-line spline ``c(s)`` in arc length and two boundaries.

    Construct from the ORCA arrays (see the module docstring); the data are validated and a
    :class:`TrackError` names the first problem found.
    """

    def __init__(self, X, Y, X_i, Y_i, X_o, Y_o, name: str = "track"):
        self.name = str(name)
        arr = _validate_arrays(dict(X=X, Y=Y, X_i=X_i, Y_i=Y_i, X_o=X_o, Y_o=Y_o))
        C = np.column_stack([arr["X"], arr["Y"]])
        inner = np.column_stack([arr["X_i"], arr["Y_i"]])
        outer = np.column_stack([arr["X_o"], arr["Y_o"]])
        scale = float(np.hypot(*np.ptp(C, axis=0)))
        if not scale > 0.0:
            raise TrackError("track centre line has zero extent")
        if not MIN_EXTENT_M <= scale <= MAX_EXTENT_M:
            raise TrackError(f"track extent {scale:.3g} m is outside [{MIN_EXTENT_M:g}, {MAX_EXTENT_M:g}] m "
                             "(wrong units?)")
        # repeated closing point (accepted, dropped)
        if np.hypot(*(C[0] - C[-1])) <= 1e-9 * scale:
            C, inner, outer = C[:-1], inner[:-1], outer[:-1]
            if len(C) < MIN_POINTS:
                raise TrackError(f"track has too few points: {len(C)} < {MIN_POINTS}")
        seg = np.hypot(*np.diff(C, axis=0).T)
        if (seg <= 1e-12 * scale).any():
            raise TrackError("centre line has repeated consecutive points (index "
                             f"{int(np.argmax(seg <= 1e-12 * scale)) + 1})")
        gap = float(np.hypot(*(C[0] - C[-1])))
        mean_spacing = float(seg.mean())
        if gap > CLOSURE_FACTOR * mean_spacing:
            raise TrackError(
                f"centre line is not closed: first and last points are {gap:.4g} m apart, "
                f"more than {CLOSURE_FACTOR:g} x the mean spacing {mean_spacing:.4g} m")
        for label, P in (("centre line", C), ("inner boundary", inner),
                         ("outer boundary", outer)):
            hit = _crossing_pairs(*_closed_segments(P), *_closed_segments(P), same=True, what=label)
            if hit is not None:
                raise TrackError(f"{label} self-intersects (segments {hit[0]} and {hit[1]})")
        _check_turns_once(C)
        for label, P in (("inner boundary", inner), ("outer boundary", outer)):
            hit = _crossing_pairs(*_closed_segments(P), *_closed_segments(C), same=False,
                                  what=f"{label} and centre line")
            if hit is not None:
                raise TrackError(f"{label} crosses the centre line (boundary segment "
                                 f"{hit[0]}, centre segment {hit[1]})")
        hit = _crossing_pairs(*_closed_segments(inner), *_closed_segments(outer), same=False,
                              what="inner and outer boundaries")
        if hit is not None:
            raise TrackError(f"inner and outer boundaries cross (segments {hit[0]} and "
                             f"{hit[1]})")

        polyline_length = float(np.sum(seg)) + gap
        if polyline_length > MAX_LENGTH_M:
            raise TrackError(f"centre line is {polyline_length:.4g} m long, more than {MAX_LENGTH_M:g} m")

        self._C, self._inner, self._outer = C, inner, outer
        self._cs, knots = _chord_spline(C)
        self._knots = knots[:-1]
        self.length = float(knots[-1])
        self._d1 = self._cs.derivative(1)
        self._d2 = self._cs.derivative(2)

        # half widths along the normals at the centre points
        n_left = self.normal(self._knots)
        t_in = _ray_hits(C, n_left, inner)
        t_out = _ray_hits(C, n_left, outer)
        for label, t in (("inner", t_in), ("outer", t_out)):
            if np.isnan(t).any():
                raise TrackError(f"{label} boundary is not reached along the normal of centre "
                                 f"point {int(np.argmax(np.isnan(t)))}")
        for label, t in (("inner", t_in), ("outer", t_out)):
            if np.median(np.abs(t)) <= 1e-9 * scale:
                raise TrackError(f"{label} boundary lies on the centre line (non-positive "
                                 f"width)")
        s_in, s_out = np.sign(np.median(t_in)), np.sign(np.median(t_out))
        if s_in == s_out:
            raise TrackError("inner and outer boundaries lie on the same side of the centre "
                             "line (non-positive width)")
        t_left, t_right = (t_in, -t_out) if s_in > 0 else (t_out, -t_in)
        for label, w in (("left", t_left), ("right", t_right)):
            if (w <= 1e-9 * scale).any():
                raise TrackError(f"non-positive {label} half-width at centre point "
                                 f"{int(np.argmax(w <= 1e-9 * scale))} (a boundary is on the "
                                 f"wrong side of or on the centre line)")
        self.left_boundary = "inner" if s_in > 0 else "outer"
        self._w_left, self._w_right = t_left, t_right
        self._s_ext = np.append(self._knots, self.length)

        # dense sampling for the coarse projection search
        n_dense = max(2000, int(math.ceil(self.length / _DENSE_SPACING)))
        self._dense_s = np.linspace(0.0, self.length, n_dense, endpoint=False)
        self._dense_h = self.length / n_dense
        self._dense_xy = self._cs(self._dense_s)
        self._tree = cKDTree(self._dense_xy)
        # the pieces of c, c', c'' as Python floats, for the scalar projection (_project_point)
        self._breaks = [float(v) for v in self._cs.x]
        coef = [p.c for p in (self._cs, self._d1, self._d2)]  # (order, pieces, 2) each
        self._pieces = list(map(tuple, np.concatenate(
            [c.transpose(1, 2, 0).reshape(c.shape[1], -1) for c in coef], axis=1).tolist()))

    # ---------------------------------------------------------------- construction / I/O
    @classmethod
    def from_dict(cls, data, name: str = "track") -> "Track":
        if not isinstance(data, dict):
            raise TrackError(f"track data must be a JSON object with keys {list(ORCA_KEYS)}, "
                             f"got {type(data).__name__}")
        arr = _validate_arrays(data)
        return cls(**arr, name=name)

    @classmethod
    def from_orca_json(cls, path, name: Optional[str] = None) -> "Track":
        """Load a track in the ORCA JSON format {X, Y, X_i, Y_i, X_o, Y_o}."""
        path = Path(path)
        text = _read_track_text(path)
        start = text.lstrip()[:1]
        if start != "{":
            what = "it is empty" if not start else f"it starts with {text.lstrip()[:20]!r}"
            raise TrackError(f"track file {path} is not a JSON object with keys {list(ORCA_KEYS)} ({what})")
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise TrackError(f"track file {path} is not valid JSON: {exc}") from None
        except ValueError as exc:  # e.g. an integer literal of more than 4300 digits
            raise TrackError(f"track file {path} holds an unreadable number: {str(exc).split(';')[0]}") from None
        except RecursionError:
            raise TrackError(f"track file {path} is not valid track JSON: nested too deeply") from None
        try:
            return cls.from_dict(data, name=name or path.stem)
        except TrackError as exc:
            raise TrackError(f"{path}: {exc}") from None

    @classmethod
    def paper(cls) -> "Track":
        """The paper's track (shipped ``data/paper_track.json``, see :func:`build_paper_track`)."""
        text = resources.files("metampc_drake").joinpath("data/paper_track.json").read_text()
        return cls.from_dict(json.loads(text), name="paper")

    def to_dict(self) -> Dict[str, list]:
        return {"X": self._C[:, 0].tolist(), "Y": self._C[:, 1].tolist(),
                "X_i": self._inner[:, 0].tolist(), "Y_i": self._inner[:, 1].tolist(),
                "X_o": self._outer[:, 0].tolist(), "Y_o": self._outer[:, 1].tolist()}

    def to_orca_json(self, path) -> Path:
        """Write the ORCA format (first point not repeated)."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict()))
        return path

    # ---------------------------------------------------------------- properties
    @property
    def centre(self) -> np.ndarray:
        """Centre points (N, 2) as given (closing duplicate removed)."""
        return self._C.copy()

    @property
    def inner(self) -> np.ndarray:
        return self._inner.copy()

    @property
    def outer(self) -> np.ndarray:
        return self._outer.copy()

    @property
    def knots(self) -> np.ndarray:
        """Arc length of each centre point (N,), starting at 0."""
        return self._knots.copy()

    @property
    def n_points(self) -> int:
        return len(self._C)

    @property
    def is_ccw(self) -> bool:
        """True if the driving direction is counter-clockwise."""
        return _signed_area(self._C) > 0.0

    @property
    def widths(self) -> np.ndarray:
        """Full width at the centre points (N,)."""
        return self._w_left + self._w_right

    @property
    def min_radius(self) -> float:
        """Smallest radius of curvature of the centre line (dense sampling)."""
        return float(1.0 / np.max(np.abs(self.curvature(self._dense_s))))

    def summary(self) -> dict:
        w = self.widths
        return {"name": self.name, "length_m": self.length, "n_points": self.n_points,
                "ccw": self.is_ccw, "width_min_m": float(w.min()), "width_max_m": float(w.max()),
                "width_mean_m": float(w.mean()), "min_radius_m": self.min_radius}

    # ---------------------------------------------------------------- evaluation at s
    def wrap(self, s):
        """``s`` modulo the lap length, in ``[0, length)``."""
        r = np.mod(np.asarray(s, dtype=float), self.length)
        return np.where(r >= self.length, 0.0, r)

    def position(self, s) -> np.ndarray:
        """Centre point(s) ``c(s)``, shape ``s.shape + (2,)``."""
        return self._cs(self.wrap(s))

    def tangent(self, s) -> np.ndarray:
        """Unit tangent(s), shape ``s.shape + (2,)``."""
        d = self._d1(self.wrap(s))
        return d / np.hypot(d[..., 0], d[..., 1])[..., None]

    def normal(self, s) -> np.ndarray:
        """Unit LEFT normal(s) ``(−t_y, t_x)``."""
        t = self.tangent(s)
        return np.stack([-t[..., 1], t[..., 0]], axis=-1)

    def heading(self, s):
        """Tangent direction in ``(−π, π]``."""
        d = self._d1(self.wrap(s))
        return np.arctan2(d[..., 1], d[..., 0])

    def curvature(self, s):
        """Signed curvature (1/m), positive for a left turn."""
        ss = self.wrap(s)
        d1, d2 = self._d1(ss), self._d2(ss)
        sp = np.hypot(d1[..., 0], d1[..., 1])
        return _cross(d1, d2) / sp ** 3

    def half_width_left(self, s):
        return np.interp(self.wrap(s), self._s_ext, np.append(self._w_left, self._w_left[0]))

    def half_width_right(self, s):
        return np.interp(self.wrap(s), self._s_ext, np.append(self._w_right, self._w_right[0]))

    def half_widths(self, s) -> Tuple[np.ndarray, np.ndarray]:
        """``(left, right)`` half widths at ``s``."""
        return self.half_width_left(s), self.half_width_right(s)

    def errors(self, X, Y, s) -> Tuple[np.ndarray, np.ndarray]:
        """``(e_contour, e_lag)`` of point(s) ``(X, Y)`` w.r.t. the reference ``c(s)``."""
        X, Y, s = np.broadcast_arrays(np.asarray(X, float), np.asarray(Y, float),
                                      np.asarray(s, float))
        c = self.position(s)
        t = self.tangent(s)
        dx, dy = X - c[..., 0], Y - c[..., 1]
        e_c = -t[..., 1] * dx + t[..., 0] * dy
        e_l = -(t[..., 0] * dx + t[..., 1] * dy)
        return e_c, e_l

    # ---------------------------------------------------------------- projection
    def project(self, X, Y, s_guess=None, window: float = 1.0):
        """Closest centre-line point of ``(X, Y)``: returns ``(s, e_contour, e_lag)``.

        Coarse search over a dense sampling (spacing <= 5 mm) — global with a KD-tree, or,
        with ``s_guess``, only within ``±window`` m of the guess (wrapping) — then a
        bracketed Newton refinement of ``t(s)·(p − c(s)) = 0``.  ``s`` is in
        ``[0, length)``; robust across the start/finish line.  Vectorized over points
        (``s_guess`` broadcast to them); one point given as scalars takes a float path with
        the same result (:meth:`_project_point`).
        """
        if np.ndim(X) == 0 and np.ndim(Y) == 0 and np.ndim(s_guess) == 0:
            try:
                return self._project_point(float(X), float(Y), s_guess, window)
            except (OverflowError, ValueError, ZeroDivisionError):
                pass  # a far-off or non-finite point (a diverged rollout): numpy's inf/nan below
        X, Y = np.broadcast_arrays(np.asarray(X, float), np.asarray(Y, float))
        shape = X.shape
        P = np.column_stack([X.ravel(), Y.ravel()])
        if s_guess is None:
            _, idx = self._tree.query(P)
        else:
            sg = np.broadcast_to(np.asarray(s_guess, float), shape).ravel()
            nd = len(self._dense_s)
            half = min(int(math.ceil(window / self._dense_h)), nd // 2)
            base = np.round(self.wrap(sg) / self._dense_h).astype(int)
            offs = np.arange(-half, half + 1)
            cand = np.mod(base[:, None] + offs[None, :], nd)
            d2 = np.sum((self._dense_xy[cand] - P[:, None, :]) ** 2, axis=-1)
            idx = cand[np.arange(len(P)), np.argmin(d2, axis=1)]
        s0 = self._dense_s[idx]
        s = self._refine(P, s0)
        e_c, e_l = self.errors(P[:, 0], P[:, 1], s)
        return s.reshape(shape), e_c.reshape(shape), e_l.reshape(shape)

    def _piece(self, s: float):
        """``c(s)``, ``c'(s)``, ``c''(s)`` at a float ``s`` (periodic), as ``(x, y)`` floats: the
        scalar twin of ``_cs``, ``_d1``, ``_d2``, with scipy's own coefficients and order of
        operations (Σ_k c_k t^k, t^k by repeated products), so the values are bit-identical."""
        b = self._breaks
        s = b[0] + (s - b[0]) % (b[-1] - b[0])
        i = min(max(bisect_right(b, s) - 1, 0), len(self._pieces) - 1)
        t = s - b[i]
        t2 = t * t
        t3 = t2 * t
        (ax, bx, cx, dx, ay, by, cy, dy, ex, fx, gx, ey, fy, gy, hx, kx, hy, ky) = self._pieces[i]
        return (dx + cx * t + bx * t2 + ax * t3, dy + cy * t + by * t2 + ay * t3,
                gx + fx * t + ex * t2, gy + fy * t + ey * t2, kx + hx * t, ky + hy * t)

    def _project_point(self, X: float, Y: float, s_guess, window: float):
        """:meth:`project` of one point in Python floats (the plant and the controller project
        one point per step): the same coarse search and safeguarded Newton as
        :meth:`_refine`, in the same order of operations: the same floats (tested), faster than
        the vectorized path for a single point (docs/results.md)."""
        if s_guess is None:
            _, idx = self._tree.query((X, Y))
        else:
            nd = len(self._dense_s)
            half = min(int(math.ceil(window / self._dense_h)), nd // 2)
            base = int(round(float(self.wrap(s_guess)) / self._dense_h))
            cand = np.mod(np.arange(base - half, base + half + 1), nd)
            d = self._dense_xy[cand]
            idx = cand[int(np.argmin((d[:, 0] - X) ** 2 + (d[:, 1] - Y) ** 2))]
        s0 = float(self._dense_s[idx])

        def g(s):
            cx, cy, d1x, d1y, d2x, d2y = self._piece(s)
            rx, ry = cx - X, cy - Y
            return d1x * rx + d1y * ry, (d1x * d1x + d1y * d1y) + (d2x * rx + d2y * ry)

        h = self._dense_h
        lo, hi = s0 - h, s0 + h
        bracketed = g(lo)[0] <= 0.0 <= g(hi)[0]
        s = s0
        tol = 1e-14 * max(self.length, 1.0)
        for _ in range(60):
            gs, dg = g(s)
            if bracketed and gs < 0.0:
                lo = s
            elif bracketed and gs > 0.0:
                hi = s
            newton = s - gs / dg if dg != 0.0 else math.nan
            if math.isfinite(newton) and dg > 0.0 and lo <= newton <= hi:
                new = newton
            else:
                new = 0.5 * (lo + hi) if bracketed else s
            done = abs(new - s) <= tol
            s = new
            if done:
                break
        cx, cy, *_ = self._piece(s)
        c0x, c0y, *_ = self._piece(s0)
        if (cx - X) * (cx - X) + (cy - Y) * (cy - Y) > (c0x - X) * (c0x - X) + (c0y - Y) * (c0y - Y):
            s = s0
        s = float(self.wrap(s))
        cx, cy, tx, ty, _, _ = self._piece(s)
        norm = float(np.hypot(tx, ty))  # numpy's hypot, as the vectorized path (math.hypot may differ)
        tx, ty = tx / norm, ty / norm
        dx, dy = X - cx, Y - cy
        return np.float64(s), np.float64(-ty * dx + tx * dy), np.float64(-(tx * dx + ty * dy))

    def _g(self, P, s):
        """g = c'(s)·(c(s) − p) (derivative of ½|p − c|²) and its derivative."""
        c, d1, d2 = self._cs(s), self._d1(s), self._d2(s)
        r = c - P
        g = np.sum(d1 * r, axis=-1)
        dg = np.sum(d1 * d1, axis=-1) + np.sum(d2 * r, axis=-1)
        return g, dg

    def _refine(self, P, s0):
        """Safeguarded Newton on g(s) = 0 within [s0 − h, s0 + h] (h = dense spacing).

        Where g changes sign over the interval, a bracket is kept and a Newton step that
        leaves it is replaced by bisection; otherwise Newton steps are accepted only inside
        the interval.  The result is never farther from the point than the coarse sample.
        """
        h = self._dense_h
        lo, hi = s0 - h, s0 + h
        g_lo, _ = self._g(P, lo)
        g_hi, _ = self._g(P, hi)
        bracketed = (g_lo <= 0.0) & (g_hi >= 0.0)
        s = s0.copy()
        tol = 1e-14 * max(self.length, 1.0)
        for _ in range(60):
            g, dg = self._g(P, s)
            lo = np.where(bracketed & (g < 0.0), s, lo)
            hi = np.where(bracketed & (g > 0.0), s, hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                newton = s - g / dg
            # closed bracket: at the root, Newton's zero step lands on the end it just moved
            # (strict bounds would then bisect away from the converged point)
            ok = np.isfinite(newton) & (dg > 0.0) & (newton >= lo) & (newton <= hi)
            new = np.where(ok, newton, np.where(bracketed, 0.5 * (lo + hi), s))
            done = np.abs(new - s) <= tol
            s = new
            if done.all():
                break
        f = np.sum((self._cs(s) - P) ** 2, axis=-1)
        f0 = np.sum((self._cs(s0) - P) ** 2, axis=-1)
        return self.wrap(np.where(f <= f0, s, s0))

    def __repr__(self) -> str:
        return (f"Track({self.name!r}, length={self.length:.3f} m, points={self.n_points}, "
                f"{'ccw' if self.is_ccw else 'cw'})")


# --------------------------------------------------------------------------- paper track
def build_paper_track(race_track: Optional[dict] = None, spacing: float = 0.025,
                      n_refine: int = 6, smooth_sigma: float = 0.02,
                      final_sigma: float = 0.04) -> Track:
    """Build the paper's track from its boundary polylines (deterministic).

    ``race_track`` defaults to ``paper_figures.json["race_track"]`` of the package (outer
    and inner boundary polylines read from the paper's figure, each drawn twice around).

    1. keep one traversal of each boundary and resample it by arc length (5 mm);
    2. initial centre line: midpoint of each outer sample and its nearest inner sample;
    3. ``n_refine`` times: smooth (periodic Gaussian, ``smooth_sigma`` m), resample, and move
       each point to the midpoint of the chord cut from the two boundaries by its normal;
       then a last smoothing (``final_sigma`` m) that removes the polylines' facet noise;
    4. resample uniformly at ``spacing`` m starting at the start line (midpoint of the two
       boundary polylines' first points) and put the boundaries on the normals at the
       measured distances.
    """
    if race_track is None:
        text = resources.files("metampc_drake").joinpath("data/paper_figures.json").read_text()
        race_track = json.loads(text)["race_track"]
    outer = _first_loop(np.asarray(race_track["outer"], float))
    inner = _first_loop(np.asarray(race_track["inner"], float))
    if _signed_area(outer) < 0:  # keep both loops in the same (driving) orientation
        outer = outer[::-1]
    if _signed_area(inner) * _signed_area(outer) < 0:
        inner = inner[::-1]
    O = _resample_closed_polyline(outer, 0.005)
    I = _resample_closed_polyline(inner, 0.005)
    _, nn = cKDTree(I).query(O)
    C = 0.5 * (O + I[nn])
    fine = 0.01
    for _ in range(n_refine):
        C = _resample_closed_polyline(_drop_repeats(C, 1e-9), fine)
        C = gaussian_filter1d(C, smooth_sigma / fine, axis=0, mode="wrap")
        cs, t = _chord_spline(C, n_reparam=1)
        d = cs(t[:-1], 1)
        n = np.column_stack([-d[:, 1], d[:, 0]]) / np.hypot(d[:, 0], d[:, 1])[:, None]
        ta, tb = _ray_hits(C, n, inner), _ray_hits(C, n, outer)
        C = C + n * (0.5 * (ta + tb))[:, None]
    # the chord midpoints inherit the facets of the digitized polylines: smooth once more
    # without re-centring (moves the centre by well under a millimetre)
    C = _resample_closed_polyline(C, fine)
    C = gaussian_filter1d(C, final_sigma / fine, axis=0, mode="wrap")
    C = _resample_closed_polyline(C, fine)
    cs, t = _chord_spline(C)
    L = t[-1]
    start = 0.5 * (np.asarray(race_track["outer"][0], float)
                   + np.asarray(race_track["inner"][0], float))
    dense = np.linspace(0.0, L, 20000, endpoint=False)
    s0 = dense[np.argmin(np.sum((cs(dense) - start) ** 2, axis=1))]
    N = int(round(L / spacing))
    s = s0 + L * np.arange(N) / N
    Cn = cs(s)
    d = cs(s, 1)
    n = np.column_stack([-d[:, 1], d[:, 0]]) / np.hypot(d[:, 0], d[:, 1])[:, None]
    ti, to = _ray_hits(Cn, n, inner), _ray_hits(Cn, n, outer)
    Bi, Bo = Cn + n * ti[:, None], Cn + n * to[:, None]
    r6 = lambda a: np.round(a, 6)  # noqa: E731  (micrometre precision in the shipped file)
    return Track(r6(Cn[:, 0]), r6(Cn[:, 1]), r6(Bi[:, 0]), r6(Bi[:, 1]), r6(Bo[:, 0]),
                 r6(Bo[:, 1]), name="paper")


def write_paper_track_json(path=None) -> Path:
    """Regenerate ``metampc_drake/data/paper_track.json`` (or write to ``path``)."""
    if path is None:
        path = Path(__file__).resolve().parent.parent / "data" / "paper_track.json"
    return build_paper_track().to_orca_json(path)
