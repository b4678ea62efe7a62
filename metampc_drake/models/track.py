"""Race-track geometry: arc-length splines of the centre line, widths, projection.

:class:`Track` is the centre-line spline ``c(s)`` with its two boundaries and half widths,
checked on construction (closure, crossings, one turn round, widths: a :class:`TrackError`
names the first problem); :func:`build_paper_track` derives the paper's track from its figure.
The file format, the input caps and ``TrackError`` are in :mod:`metampc_drake.models.track_file`
(re-exported here), the polyline geometry in :mod:`metampc_drake.models.polyline`.  Plain
numpy/scipy; no Drake.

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

from .. import compiled
from ..files import write_text_atomic
from .polyline import (PolylineError, closed_segments, cross, crossing_pairs, drop_repeats,
                       first_loop, ray_hits, resample_closed_polyline, signed_area, turn_angles)
from .track_file import (CLOSURE_FACTOR, MAX_EXTENT_M, MAX_FILE_BYTES, MAX_LENGTH_M, MAX_POINTS,
                         MIN_EXTENT_M, MIN_POINTS, ORCA_KEYS, TrackError, read_track_json,
                         validate_arrays)

__all__ = [
    "Track",
    "TrackError",
    "ORCA_KEYS",
    "CLOSURE_FACTOR",
    "MIN_POINTS",
    "MAX_POINTS",
    "MAX_FILE_BYTES",
    "MAX_LENGTH_M",
    "MIN_EXTENT_M",
    "MAX_EXTENT_M",
    "MAX_PROJECTION_DISTANCE_M",
    "build_paper_track",
    "write_paper_track_json",
]

#: Spacing of the dense sampling used for the coarse projection search (m, upper bound).
_DENSE_SPACING = 0.005
#: m: the farthest a point may be from the track's bounding box for the global projection search
#: (:meth:`Track.check_near`).  Tracks span at most MAX_EXTENT_M (10 km); a point 1000 km away is
#: a diverged simulation, not a car, and beyond about 1e154 m the search's squared distances overflow.
MAX_PROJECTION_DISTANCE_M = 1e6

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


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


def _check_turns_once(C: np.ndarray) -> None:
    """Refuse a centre line whose direction does not turn exactly once round (±2π).

    Run after the self-intersection test: a closed polyline without proper crossings that is
    still not simple (drawn twice over itself, or touching itself at a vertex) turns a
    different number of times; so does one that doubles back on itself.
    """
    turn = turn_angles(C)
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


def _crossing(A: np.ndarray, B: np.ndarray, same: bool, what: str):
    """:func:`~metampc_drake.models.polyline.crossing_pairs` of the closed polylines A and B;
    its refusal of points too unevenly spaced to check is a :class:`TrackError`."""
    try:
        return crossing_pairs(*closed_segments(A), *closed_segments(B), same=same, what=what)
    except PolylineError as exc:
        raise TrackError(str(exc)) from None


def _real_coordinates(X, Y, what: str):
    """``X, Y`` as float arrays; TypeError naming ``what`` unless both are real numbers."""
    out = []
    for name, v in (("X", X), ("Y", Y)):
        a = np.asarray(v)
        if a.dtype.kind not in "iuf":
            raise TypeError(f"{what}: {name} must be real numbers, got {a.dtype} ({type(v).__name__})")
        out.append(a.astype(float, copy=False))
    return out


# --------------------------------------------------------------------------- Track
class Track:
    """A closed race track: centre-line spline ``c(s)`` in arc length and two boundaries.

    Construct from the ORCA arrays (format: :mod:`metampc_drake.models.track_file`); the data are validated and a
    :class:`TrackError` names the first problem found.
    """

    def __init__(self, X, Y, X_i, Y_i, X_o, Y_o, name: str = "track"):
        self.name = str(name)
        arr = validate_arrays(dict(X=X, Y=Y, X_i=X_i, Y_i=Y_i, X_o=X_o, Y_o=Y_o))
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
            hit = _crossing(P, P, True, label)
            if hit is not None:
                raise TrackError(f"{label} self-intersects (segments {hit[0]} and {hit[1]})")
        _check_turns_once(C)
        for label, P in (("inner boundary", inner), ("outer boundary", outer)):
            hit = _crossing(P, C, False, f"{label} and centre line")
            if hit is not None:
                raise TrackError(f"{label} crosses the centre line (boundary segment "
                                 f"{hit[0]}, centre segment {hit[1]})")
        hit = _crossing(inner, outer, False, "inner and outer boundaries")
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
        t_in = ray_hits(C, n_left, inner)
        t_out = ray_hits(C, n_left, outer)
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
        # the half widths over _s_ext (periodic: the first repeated at s = L), for np.interp
        self._w_left_ext = np.append(t_left, t_left[0])
        self._w_right_ext = np.append(t_right, t_right[0])

        # dense sampling for the coarse projection search
        n_dense = max(2000, int(math.ceil(self.length / _DENSE_SPACING)))
        self._dense_s = np.linspace(0.0, self.length, n_dense, endpoint=False)
        self._dense_h = self.length / n_dense
        self._dense_xy = self._cs(self._dense_s)
        self._tree = cKDTree(self._dense_xy)
        self._box = (self._dense_xy.min(axis=0), self._dense_xy.max(axis=0))
        self._box_floats = tuple(tuple(float(v) for v in corner) for corner in self._box)
        # the pieces of c, c', c'' as Python floats, for the scalar projection (_project_point)
        self._breaks = [float(v) for v in self._cs.x]
        coef = [p.c for p in (self._cs, self._d1, self._d2)]  # (order, pieces, 2) each
        self._pieces = list(map(tuple, np.concatenate(
            [c.transpose(1, 2, 0).reshape(c.shape[1], -1) for c in coef], axis=1).tolist()))
        # the same, as arrays, for the compiled twins of _project_point and frames (compiled.track)
        breaks, pieces = np.array(self._breaks), np.array(self._pieces)
        self._kernel_data = (self._dense_s, np.ascontiguousarray(self._dense_xy), self._dense_h, breaks, pieces)
        self._frame_data = (breaks, pieces, self._s_ext, self._w_left_ext, self._w_right_ext)

    # ---------------------------------------------------------------- construction / I/O
    @classmethod
    def from_dict(cls, data, name: str = "track") -> "Track":
        if not isinstance(data, dict):
            raise TrackError(f"track data must be a JSON object with keys {list(ORCA_KEYS)}, "
                             f"got {type(data).__name__}")
        arr = validate_arrays(data)
        return cls(**arr, name=name)

    @classmethod
    def from_orca_json(cls, path, name: Optional[str] = None) -> "Track":
        """Load a track in the ORCA JSON format {X, Y, X_i, Y_i, X_o, Y_o}."""
        path = Path(path)
        data = read_track_json(path)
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
        """Write the ORCA format (first point not repeated), atomically."""
        return write_text_atomic(path, json.dumps(self.to_dict()))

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
        return signed_area(self._C) > 0.0

    @property
    def widths(self) -> np.ndarray:
        """Full width at the centre points (N,)."""
        return self._w_left + self._w_right

    @property
    def min_radius(self) -> float:
        """Smallest radius of curvature of the centre line (dense sampling)."""
        return float(1.0 / np.max(np.abs(self.curvature(self._dense_s))))

    def narrowest_half_width(self) -> float:
        """Smallest half width, left or right, of the track (dense sampling)."""
        left, right = self.half_widths(self._dense_s)
        return float(min(left.min(), right.min()))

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
        return cross(d1, d2) / sp ** 3

    def half_width_left(self, s):
        return np.interp(self.wrap(s), self._s_ext, self._w_left_ext)

    def half_width_right(self, s):
        return np.interp(self.wrap(s), self._s_ext, self._w_right_ext)

    def half_widths(self, s) -> Tuple[np.ndarray, np.ndarray]:
        """``(left, right)`` half widths at ``s``."""
        return self.half_width_left(s), self.half_width_right(s)

    def frames(self, s) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(position, tangent, half_width_left, half_width_right)`` at the points ``s`` (n,), as
        the four methods give them: what the MPCC's track linearization reads at its stages (one
        compiled pass where numba is installed, the same floats)."""
        s = np.asarray(s, dtype=float)
        kernels = compiled.twin("track")
        if kernels is not None and s.ndim == 1 and np.isfinite(s).all():
            return kernels.frames(s, self.length, *self._frame_data)
        wl, wr = self.half_widths(s)
        return self.position(s), self.tangent(s), wl, wr

    def errors(self, X, Y, s) -> Tuple[np.ndarray, np.ndarray]:
        """``(e_contour, e_lag)`` of point(s) ``(X, Y)`` w.r.t. the reference ``c(s)`` (one point
        given as scalars: compiled where numba is installed, the same floats)."""
        if np.ndim(X) == 0 and np.ndim(Y) == 0 and np.ndim(s) == 0:
            kernels = compiled.twin("track")
            if kernels is not None and math.isfinite(X) and math.isfinite(Y) and math.isfinite(s):
                e_c, e_l = kernels.errors(float(X), float(Y), float(s), self.length, *self._frame_data[:2])
                return np.float64(e_c), np.float64(e_l)
        X, Y, s = np.broadcast_arrays(np.asarray(X, float), np.asarray(Y, float),
                                      np.asarray(s, float))
        c = self.position(s)
        t = self.tangent(s)
        dx, dy = X - c[..., 0], Y - c[..., 1]
        e_c = -t[..., 1] * dx + t[..., 0] * dy
        e_l = -(t[..., 0] * dx + t[..., 1] * dy)
        return e_c, e_l

    # ---------------------------------------------------------------- projection
    def check_near(self, X, Y, what: str = "point") -> None:
        """Refuse (ValueError naming ``what``) points (X, Y) that are not finite or lie farther than
        :data:`MAX_PROJECTION_DISTANCE_M` from the track's bounding box; TypeError for values that
        are not real numbers."""
        if isinstance(X, (int, float)) and isinstance(Y, (int, float)):  # one point (each control step): floats
            x, y = float(X), float(Y)
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError(f"{what}: not finite: ({x}, {y})")
            (lx, ly), (hx, hy) = self._box_floats
            if max(lx - x, x - hx, ly - y, y - hy) > MAX_PROJECTION_DISTANCE_M:
                raise ValueError(f"{what} ({x:.4g}, {y:.4g}) is farther than {MAX_PROJECTION_DISTANCE_M:g} m "
                                 "from the track: no meaningful projection")
            return
        X, Y = _real_coordinates(X, Y, what)
        if not (np.isfinite(X).all() and np.isfinite(Y).all()):
            bad = ~(np.isfinite(X) & np.isfinite(Y))
            k = np.flatnonzero(bad.ravel())[0]
            raise ValueError(f"{what}: not finite: ({X.ravel()[k]}, {Y.ravel()[k]})")
        lo, hi = self._box
        dx = np.maximum(np.maximum(lo[0] - X, X - hi[0]), 0.0)
        dy = np.maximum(np.maximum(lo[1] - Y, Y - hi[1]), 0.0)
        far = (dx > MAX_PROJECTION_DISTANCE_M) | (dy > MAX_PROJECTION_DISTANCE_M)
        if far.any():
            k = np.flatnonzero(far.ravel())[0]
            raise ValueError(f"{what} ({X.ravel()[k]:.4g}, {Y.ravel()[k]:.4g}) is farther than "
                             f"{MAX_PROJECTION_DISTANCE_M:g} m from the track: no meaningful projection")

    def project(self, X, Y, s_guess=None, window: float = 1.0):
        """Closest centre-line point of ``(X, Y)``: returns ``(s, e_contour, e_lag)``.

        Coarse search over a dense sampling (spacing <= 5 mm) — global with a KD-tree, or,
        with ``s_guess``, only within ``±window`` m of the guess (wrapping) — then a
        bracketed Newton refinement of ``t(s)·(p − c(s)) = 0``.  ``s`` is in
        ``[0, length)``; robust across the start/finish line.  Vectorized over points
        (``s_guess`` broadcast to them); one point given as scalars takes a float path with
        the same result (:meth:`_project_point`; with a guess and numba installed, its compiled
        twin in :mod:`metampc_drake.compiled.track`, the same floats again).  The global search
        refuses points that are not finite or far away (:meth:`check_near`); with ``s_guess`` a
        non-finite point gives NaN (a diverged rollout).  Values that are not real numbers are a
        TypeError.
        """
        if s_guess is None:
            self.check_near(X, Y, "Track.project: the point")
        elif not (isinstance(window, (int, float, np.integer, np.floating)) and window >= 0.0):
            raise ValueError(f"Track.project: window must be a number >= 0, got {window!r}")
        if np.ndim(X) == 0 and np.ndim(Y) == 0 and np.ndim(s_guess) == 0:
            kernels = compiled.twin("track")
            if (kernels is not None and s_guess is not None and math.isfinite(X) and math.isfinite(Y)
                    and math.isfinite(s_guess) and math.isfinite(window) and window >= 0.0):
                s, e_c, e_l = kernels.project_point(float(X), float(Y), float(s_guess), float(window), self.length,
                                                    *self._kernel_data)
                return np.float64(s), np.float64(e_c), np.float64(e_l)
            _real_coordinates(X, Y, "Track.project: the point")
            try:
                return self._project_point(float(X), float(Y), s_guess, window)
            except (OverflowError, ValueError, ZeroDivisionError):
                pass  # a far-off or non-finite point (a diverged rollout): numpy's inf/nan below
        X, Y = np.broadcast_arrays(*_real_coordinates(X, Y, "Track.project: the point"))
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
        the vectorized path for a single point."""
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
    outer = first_loop(np.asarray(race_track["outer"], float))
    inner = first_loop(np.asarray(race_track["inner"], float))
    if signed_area(outer) < 0:  # keep both loops in the same (driving) orientation
        outer = outer[::-1]
    if signed_area(inner) * signed_area(outer) < 0:
        inner = inner[::-1]
    O = resample_closed_polyline(outer, 0.005)
    I = resample_closed_polyline(inner, 0.005)
    _, nn = cKDTree(I).query(O)
    C = 0.5 * (O + I[nn])
    fine = 0.01
    for _ in range(n_refine):
        C = resample_closed_polyline(drop_repeats(C, 1e-9), fine)
        C = gaussian_filter1d(C, smooth_sigma / fine, axis=0, mode="wrap")
        cs, t = _chord_spline(C, n_reparam=1)
        d = cs(t[:-1], 1)
        n = np.column_stack([-d[:, 1], d[:, 0]]) / np.hypot(d[:, 0], d[:, 1])[:, None]
        ta, tb = ray_hits(C, n, inner), ray_hits(C, n, outer)
        C = C + n * (0.5 * (ta + tb))[:, None]
    # the chord midpoints inherit the facets of the digitized polylines: smooth once more
    # without re-centring (moves the centre by well under a millimetre)
    C = resample_closed_polyline(C, fine)
    C = gaussian_filter1d(C, final_sigma / fine, axis=0, mode="wrap")
    C = resample_closed_polyline(C, fine)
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
    ti, to = ray_hits(Cn, n, inner), ray_hits(Cn, n, outer)
    Bi, Bo = Cn + n * ti[:, None], Cn + n * to[:, None]
    r6 = lambda a: np.round(a, 6)  # noqa: E731  (micrometre precision in the shipped file)
    return Track(r6(Cn[:, 0]), r6(Cn[:, 1]), r6(Bi[:, 0]), r6(Bi[:, 1]), r6(Bo[:, 0]),
                 r6(Bo[:, 1]), name="paper")


def write_paper_track_json(path=None) -> Path:
    """Regenerate ``metampc_drake/data/paper_track.json`` (or write to ``path``)."""
    if path is None:
        path = Path(__file__).resolve().parent.parent / "data" / "paper_track.json"
    return build_paper_track().to_orca_json(path)

