"""The compiled twins of :class:`metampc_drake.models.track.Track`'s float paths on one point or a
horizon (numba): the contouring and lag errors of one point (:func:`errors`), the projection of one
point with a guess (:func:`project_point`) and the track's frame at a horizon's progress values
(:func:`frames`); the same operations in the same order as the numpy twins, the same floats
(tested).  The arguments are the track's packed arrays.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _wrap(s, length):
    """``Track.wrap`` of a float: numpy's float modulo, then ``[0, length)``."""
    r = s % length
    return 0.0 if r >= length else r


@nb.njit(cache=True)
def _round_half_even(v):
    """Python's ``round(v)`` of a finite float, as an int."""
    r = math.floor(v)
    d = v - r
    if d > 0.5 or (d == 0.5 and r % 2.0 != 0.0):
        r += 1.0
    return int(r)


@nb.njit(cache=True)
def _piece(s, breaks, pieces, out):
    """``Track._piece``: ``out`` = c(s), c'(s), c''(s) as (x, y) pairs (periodic ``s``)."""
    b0 = breaks[0]
    s = b0 + (s - b0) % (breaks[breaks.shape[0] - 1] - b0)
    i = np.searchsorted(breaks, s, side="right") - 1
    i = min(max(i, 0), pieces.shape[0] - 1)
    t = s - breaks[i]
    t2 = t * t
    t3 = t2 * t
    c = pieces[i]  # ax, bx, cx, dx, ay, by, cy, dy, ex, fx, gx, ey, fy, gy, hx, kx, hy, ky
    out[0] = c[3] + c[2] * t + c[1] * t2 + c[0] * t3
    out[1] = c[7] + c[6] * t + c[5] * t2 + c[4] * t3
    out[2] = c[10] + c[9] * t + c[8] * t2
    out[3] = c[13] + c[12] * t + c[11] * t2
    out[4] = c[15] + c[14] * t
    out[5] = c[17] + c[16] * t


@nb.njit(cache=True)
def _g(s, X, Y, breaks, pieces, w):
    _piece(s, breaks, pieces, w)
    rx, ry = w[0] - X, w[1] - Y
    return w[2] * rx + w[3] * ry, (w[2] * w[2] + w[3] * w[3]) + (w[4] * rx + w[5] * ry)


@nb.njit(cache=True)
def errors(X, Y, s, length, breaks, pieces):
    """``Track.errors`` of one finite point and progress: (e_c, e_l)."""
    w = np.empty(6)
    _piece(_wrap(s, length), breaks, pieces, w)
    norm = np.hypot(w[2], w[3])
    tx, ty = w[2] / norm, w[3] / norm
    dx, dy = X - w[0], Y - w[1]
    return -ty * dx + tx * dy, -(tx * dx + ty * dy)


@nb.njit(cache=True)
def project_point(X, Y, s_guess, window, length, dense_s, dense_xy, dense_h, breaks, pieces):
    """``Track._project_point`` with a guess, for finite ``X``, ``Y``, ``s_guess``: (s, e_c, e_l)."""
    nd = dense_xy.shape[0]
    half = min(int(math.ceil(window / dense_h)), nd // 2)
    base = _round_half_even(_wrap(s_guess, length) / dense_h)
    idx, best = -1, 0.0
    for k in range(base - half, base + half + 1):
        j = k % nd
        dx, dy = dense_xy[j, 0] - X, dense_xy[j, 1] - Y
        d = dx * dx + dy * dy
        if idx < 0 or d < best:  # np.argmin: the first minimum
            idx, best = j, d
    s0 = dense_s[idx]
    w = np.empty(6)
    h = dense_h
    lo, hi = s0 - h, s0 + h
    bracketed = _g(lo, X, Y, breaks, pieces, w)[0] <= 0.0 <= _g(hi, X, Y, breaks, pieces, w)[0]
    s = s0
    tol = 1e-14 * max(length, 1.0)
    for _ in range(60):
        gs, dg = _g(s, X, Y, breaks, pieces, w)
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
    _piece(s, breaks, pieces, w)
    cx, cy = w[0], w[1]
    _piece(s0, breaks, pieces, w)
    c0x, c0y = w[0], w[1]
    if (cx - X) * (cx - X) + (cy - Y) * (cy - Y) > (c0x - X) * (c0x - X) + (c0y - Y) * (c0y - Y):
        s = s0
    s = _wrap(s, length)
    e_c, e_l = errors(X, Y, s, length, breaks, pieces)
    return s, e_c, e_l


@nb.njit(cache=True)
def _interp(x, xp, fp):
    """``np.interp`` of one finite ``x`` within ``[xp[0], xp[-1]]``, its formula and branches."""
    j = np.searchsorted(xp, x, side="right") - 1
    if j >= xp.shape[0] - 1 or xp[j] == x:
        return fp[min(j, xp.shape[0] - 1)]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return slope * (x - xp[j]) + fp[j]


@nb.njit(cache=True)
def frames(s, length, breaks, pieces, s_ext, w_left, w_right):
    """``Track.frames`` of finite ``s`` (n,): centre (n, 2), unit tangent (n, 2), left and right
    half widths (n,)."""
    n = s.shape[0]
    c, t = np.empty((n, 2)), np.empty((n, 2))
    wl, wr = np.empty(n), np.empty(n)
    w = np.empty(6)
    for i in range(n):
        si = _wrap(s[i], length)
        _piece(si, breaks, pieces, w)
        norm = np.hypot(w[2], w[3])
        c[i, 0], c[i, 1] = w[0], w[1]
        t[i, 0], t[i, 1] = w[2] / norm, w[3] / norm
        wl[i] = _interp(si, s_ext, w_left)
        wr[i] = _interp(si, s_ext, w_right)
    return c, t, wl, wr
