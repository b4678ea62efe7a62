"""Closed-polyline geometry: segments, signed area, crossings, ray hits, turn angles.

The track's checks on hostile input (self-intersections, boundaries crossing the centre line,
half widths along the normals) in O(n log n): segment pairs from a KD-tree of short pieces,
ray hits by descending a tree of capsules.  Plain numpy/scipy, no Drake.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "PolylineError", "cross", "signed_area", "closed_segments", "split_segments", "piece_length",
    "crossing_pairs", "line_segment_hits", "point_segment_distance", "capsule_levels", "ray_hits",
    "turn_angles", "resample_closed_polyline", "drop_repeats", "first_loop",
]


class PolylineError(ValueError):
    """Polylines that cannot be checked in bounded time and memory (points bunched far more
    densely than their mean spacing); the message names them."""


def cross(a, b):
    """z component of the cross product of 2-vectors (broadcast over leading axes)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def signed_area(P: np.ndarray) -> float:
    """Shoelace area of the closed polygon P (N, 2); > 0 for counter-clockwise."""
    x, y = P[:, 0], P[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def closed_segments(P: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Start and end points of the segments of the closed polyline P, the last one back to P[0]."""
    return P, np.roll(P, -1, axis=0)


def split_segments(P0: np.ndarray, P1: np.ndarray, h: float) -> Tuple[np.ndarray, np.ndarray]:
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


def piece_length(*polylines: np.ndarray) -> Tuple[float, float]:
    """Piece length ``h`` (the mean segment length of the closed polylines) and a round-off
    pad for neighbour searches (far below any point spacing a track may have)."""
    n = sum(len(P) for P in polylines)
    total = sum(float(np.sum(np.hypot(*(np.roll(P, -1, axis=0) - P).T))) for P in polylines)
    size = max(float(np.max(np.abs(P))) for P in polylines)
    pad = 1e-9 * size + 1e-300
    return max(total / n, pad), pad


def crossing_pairs(A0, A1, B0, B1, same: bool, what: str = "polyline"):
    """First index pair (i, j) (smallest i, then smallest j) where segment A_i properly
    crosses segment B_j, or None.

    A proper crossing has the endpoints of each segment strictly on opposite sides of the
    other; segments that only touch (shared endpoints of neighbours) do not count.
    With ``same`` the pairs with j <= i are ignored (self-intersection of one polyline).
    Only segments that come within the piece length of each other are tested (pairs of
    pieces of :func:`split_segments` from a KD-tree): O(n log n) for polylines whose points
    are spread along them, and the pair that testing every pair finds, as crossing segments
    meet.
    """
    h, pad = piece_length(A0, B0)
    mid_a, seg_a = split_segments(A0, A1, h)
    mid_b, seg_b = (mid_a, seg_a) if same else split_segments(B0, B1, h)
    mid = mid_a if same else np.vstack([mid_a, mid_b])
    tree = cKDTree(mid)
    # points bunched far more densely than their mean spacing would make the pairs
    # quadratic in number: estimated from a sample, refused before they are formed
    sample = np.random.default_rng(0).choice(len(mid), min(len(mid), 2000), replace=False)
    est = float(np.mean(tree.query_ball_point(mid[sample], h + pad, return_length=True))) * len(mid) / 2
    if est > max(1e6, 50.0 * len(mid)):
        raise PolylineError(f"{what}: points too unevenly spaced to check (about {est:.2g} pairs of "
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
    o1 = cross(dA, B0[j] - a0)
    o2 = cross(dA, B1[j] - a0)
    o3 = cross(dB, a0 - B0[j])
    o4 = cross(dB, a1 - B0[j])
    hit = np.flatnonzero((o1 * o2 < 0) & (o3 * o4 < 0))
    return (int(i[hit[0]]), int(j[hit[0]])) if len(hit) else None


def line_segment_hits(o, d, a, b):
    """Parameter ``t`` where the line ``o + t d`` meets the line of segment ``a → b``, and
    whether it meets the segment itself.

    The test uses the sides of the segment's end points (signs of ``d × (a − o)`` and
    ``d × (b − o)``): a vertex shared by two segments has the same side in both, so a line
    through a vertex meets at least one of them (a test on the interpolated parameter along
    the segment can miss both by round-off).
    """
    e = b - a
    den = cross(d, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross(a - o, e) / den
    side_a = cross(d, a - o)
    side_b = cross(d, b - o)
    ok = (np.abs(den) > 1e-15) & (((side_a <= 0.0) & (side_b >= 0.0))
                                  | ((side_a >= 0.0) & (side_b <= 0.0)))
    return t, ok


def point_segment_distance(p, a, b):
    """Distance from points ``p`` to segments ``a → b`` (broadcast; a point segment allowed)."""
    e = b - a
    ee = np.sum(e * e, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(ee > 0.0, np.sum((p - a) * e, axis=-1) / ee, 0.0)
    q = a + np.clip(u, 0.0, 1.0)[..., None] * e
    return np.hypot(*np.moveaxis(p - q, -1, 0))


def capsule_levels(poly: np.ndarray):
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
        r = np.maximum.reduceat(point_segment_distance(closed[v], A[g], B[g]), np.cumsum(count) - count)
        levels.append((A, B, r))
    return levels


def ray_hits(origins: np.ndarray, dirs: np.ndarray, poly: np.ndarray,
              chunk: int = 20_000) -> np.ndarray:
    """Signed distance t (along ``dirs``) to the closed polyline ``poly``, smallest ``|t|``.

    ``nan`` where the line through the origin misses the polyline.  Every segment the line
    meets is found by descending :func:`capsule_levels` (a run of segments is skipped when
    the line passes farther from its chord than its radius), so the result is that of testing
    every segment (ties: the segment listed first), in O(log n) per line for a polyline that
    the line crosses a few times.
    """
    origins = np.asarray(origins, float)
    dirs = np.asarray(dirs, float)
    levels = capsule_levels(poly)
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
            sa, sb = cross(d, A[grp] - o), cross(d, B[grp] - o)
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
        t, ok = line_segment_hits(origins[row], dirs[row], a[grp], b[grp])
        at = np.where(ok, np.abs(t), np.inf)
        order = np.lexsort((grp, at, row))  # per row: smallest |t|, then the lowest segment
        row, t, at = row[order], t[order], at[order]
        first = np.ones(len(row), bool)
        first[1:] = row[1:] != row[:-1]
        pick = first & np.isfinite(at)
        out[row[pick]] = t[pick]
    return out


def turn_angles(P: np.ndarray) -> np.ndarray:
    """Turn angle (−π, π] at each vertex of the closed polyline P: entry k between segments
    k and k + 1 (at vertex k + 1); the sum is 2π times the number of turns round."""
    e = np.roll(P, -1, axis=0) - P
    e_next = np.roll(e, -1, axis=0)
    return np.arctan2(cross(e, e_next), np.sum(e * e_next, axis=1))


def resample_closed_polyline(P: np.ndarray, spacing: float) -> np.ndarray:
    """Uniform resampling (by arc length, linear interpolation) of a closed polyline."""
    Pc = np.vstack([P, P[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(Pc, axis=0).T))])
    n = max(int(round(s[-1] / spacing)), 3)
    q = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(q, s, Pc[:, 0]), np.interp(q, s, Pc[:, 1])])


def drop_repeats(P: np.ndarray, tol: float) -> np.ndarray:
    """P without points within ``tol`` of their predecessor, nor a last point on the first."""
    keep = np.concatenate([[True], np.hypot(*np.diff(P, axis=0).T) > tol])
    P = P[keep]
    if len(P) > 1 and np.hypot(*(P[0] - P[-1])) <= tol:
        P = P[:-1]
    return P


def first_loop(P: np.ndarray) -> np.ndarray:
    """One traversal of a closed polyline that may be drawn more than once.

    Figures sometimes trace a closed curve twice; the loop ends at the first segment that,
    after the path has left the start's neighbourhood, passes within 0.2% of the curve's
    size of the start point (the paper's polylines pass 0.3 mm from it).
    """
    P = np.asarray(P, dtype=float)
    scale = float(np.hypot(*np.ptp(P, axis=0)))
    P = drop_repeats(P, 1e-9 * scale)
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
            return drop_repeats(P[: k + 1], 1e-9 * scale)
    return P

