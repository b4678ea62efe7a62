"""The race car's per-step float paths, compiled with numba: the plant's RK4 step with Pacejka
tires (:func:`metampc_drake.models.race_car.rk4_step` on one state), the projection of one point
on the track (:meth:`metampc_drake.models.track.Track.project` with a guess), the contouring and lag
errors of one point (:meth:`~metampc_drake.models.track.Track.errors`), the track's frame at the
MPCC's stages (:meth:`~metampc_drake.models.track.Track.frames`) and the slip angles there with their
gradients and linearized rows (:meth:`~metampc_drake.control.mpcc.program.MpccProgram.slip_values`), the plant's tire
output and the tire estimator's measurement (:func:`~metampc_drake.systems.tire_estimator.tire_observation`).  Each does the same
operations in the same order, with the same libm calls, as its Python twin, so the floats are the
same bit for bit (tested), at a fraction of the cost.  Imported only where numba is installed
(the ``fast`` extra); without it the Python paths run, so a race's floats do not depend on
whether numba is there.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True)
def tire_forces(x, delta, tire, car, lo):
    """The slip angles and Pacejka forces at ``x`` (6,) and steering ``delta``: ``(s_f, s_r, F_f,
    F_r)``, :func:`~metampc_drake.models.race_car.slip_angles` (v_x clamped below at ``lo``; NaN:
    no clamp) and the tire curves, term for term; the plant's ``tire`` output and :func:`_f`'s
    forces (``tire``, ``car`` as in :func:`_f`)."""
    lf, lr = car[2], car[3]
    vx, vy, om = x[3], x[4], x[5]
    vxs = vx
    if lo > vx:  # max(vx, lo), as Python's max picks it
        vxs = lo
    s_f = delta - math.atan2(vy + om * lf, vxs)
    s_r = -math.atan2(vy - om * lr, vxs)
    return (s_f, s_r, tire[2] * math.sin(tire[1] * math.atan(tire[0] * s_f)),
            tire[5] * math.sin(tire[4] * math.atan(tire[3] * s_r)))


@nb.njit(cache=True)
def _f(z, T, delta, cd, sd, tire, car, lo):
    """The bicycle's ẋ at ``z`` (6,): :func:`~metampc_drake.models.race_car._rk4_step_floats`'s
    ``f``, term for term. ``tire`` = [B_f, C_f, D_f, B_r, C_r, D_r]; ``car`` = [m, I_z, l_f, l_r,
    C_m1, C_m2, C_r0, C_r2]; ``lo``: the slip's v_x clamp (NaN: none)."""
    m, Iz, lf, lr = car[0], car[1], car[2], car[3]
    psi, vx, vy, om = z[2], z[3], z[4], z[5]
    _, _, F_f, F_r = tire_forces(z, delta, tire, car, lo)
    F_x = (car[4] - car[5] * vx) * T - car[6] - car[7] * vx * vx
    cpsi, spsi = math.cos(psi), math.sin(psi)
    out = np.empty(6)
    out[0] = vx * cpsi - vy * spsi
    out[1] = vx * spsi + vy * cpsi
    out[2] = om
    out[3] = (F_x - F_f * sd + m * vy * om) / m
    out[4] = (F_r + F_f * cd - m * vx * om) / m
    out[5] = (F_f * lf * cd - F_r * lr) / Iz
    return out


@nb.njit(cache=True)
def tire_observation(x_prev, x, u, dt, vx_min, max_slip, car):
    """:func:`~metampc_drake.systems.tire_estimator.tire_observation`'s measurement from ``x_prev → x``
    (6,) under ``u`` (2,): ``(ok, s_f, s_r, F_f, F_r)``, the forces of
    :func:`~metampc_drake.models.race_car.lateral_forces_from_states` and the slips of
    :func:`~metampc_drake.models.race_car.slip_angles` at the step midpoint (no clamp), term for
    term; ``ok`` False where that function rejects the step (a non-finite value, ``v_x < vx_min``
    at either end, a slip beyond ``max_slip``). ``car`` as in :func:`_f`."""
    for i in range(6):
        if not (math.isfinite(x_prev[i]) and math.isfinite(x[i])):
            return False, 0.0, 0.0, 0.0, 0.0
    if not (math.isfinite(u[0]) and math.isfinite(u[1])):
        return False, 0.0, 0.0, 0.0, 0.0
    if x_prev[3] < vx_min or x[3] < vx_min:
        return False, 0.0, 0.0, 0.0, 0.0
    m, Iz, lf, lr = car[0], car[1], car[2], car[3]
    delta = u[1]
    vx, vy, om = 0.5 * (x_prev[3] + x[3]), 0.5 * (x_prev[4] + x[4]), 0.5 * (x_prev[5] + x[5])
    a = m * ((x[4] - x_prev[4]) / dt + vx * om)
    b = Iz * ((x[5] - x_prev[5]) / dt)
    F_f = (a * lr + b) / ((lf + lr) * math.cos(delta))
    F_r = (a * lf - b) / (lf + lr)
    s_f = delta - math.atan2(vy + om * lf, vx)
    s_r = -math.atan2(vy - om * lr, vx)
    if not (math.isfinite(s_f) and math.isfinite(s_r) and math.isfinite(F_f) and math.isfinite(F_r)):
        return False, 0.0, 0.0, 0.0, 0.0
    if max(abs(s_f), abs(s_r)) > max_slip:
        return False, 0.0, 0.0, 0.0, 0.0
    return True, s_f, s_r, F_f, F_r


@nb.njit(cache=True)
def rk4_step(x, T, delta, tire, car, dt, n_substeps, lo):
    """``n_substeps`` classical RK4 steps over ``dt`` of the state ``x`` (6,), ``[T, δ]`` held."""
    cd, sd = math.cos(delta), math.sin(delta)
    h = dt / n_substeps
    z = x.copy()
    y = np.empty(6)
    for _ in range(n_substeps):
        k1 = _f(z, T, delta, cd, sd, tire, car, lo)
        for i in range(6):
            y[i] = z[i] + 0.5 * h * k1[i]
        k2 = _f(y, T, delta, cd, sd, tire, car, lo)
        for i in range(6):
            y[i] = z[i] + 0.5 * h * k2[i]
        k3 = _f(y, T, delta, cd, sd, tire, car, lo)
        for i in range(6):
            y[i] = z[i] + h * k3[i]
        k4 = _f(y, T, delta, cd, sd, tire, car, lo)
        for i in range(6):
            z[i] = z[i] + (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    return z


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
def errors_point(X, Y, s, length, breaks, pieces):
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
    e_c, e_l = errors_point(X, Y, s, length, breaks, pieces)
    return s, e_c, e_l


@nb.njit(cache=True)
def slip_jacobians(X, U, lf, lr, vx_min):
    """``race_car.slip_angle_jacobians`` of stages X (n, ≥ 6), U (n, 2) with the clamp ``vx_min``,
    stacked per stage: slips (n, 2) [front, rear] and their gradients (n, 2, 8)."""
    n = U.shape[0]
    s = np.empty((n, 2))
    J = np.zeros((n, 2, 8))
    for k in range(n):
        vx, vy, omega = X[k, 3], X[k, 4], X[k, 5]
        vxs = vx if (vx >= vx_min or vx != vx) else vx_min  # np.maximum(vx, vx_min)
        dvxs = 1.0 if vx > vx_min else 0.0
        yf, yr = vy + omega * lf, vy - omega * lr
        rf, rr = 1.0 / (yf * yf + vxs * vxs), 1.0 / (yr * yr + vxs * vxs)
        J[k, 0, 3], J[k, 0, 4], J[k, 0, 5], J[k, 0, 7] = yf * rf * dvxs, -vxs * rf, -lf * vxs * rf, 1.0
        J[k, 1, 3], J[k, 1, 4], J[k, 1, 5] = yr * rr * dvxs, -vxs * rr, lr * vxs * rr
        s[k, 0] = U[k, 1] - np.arctan2(yf, vxs)
        s[k, 1] = -np.arctan2(yr, vxs)
    return s, J


@nb.njit(cache=True)
def slip_rows(J, c, bound, A_slacks, A, lb, ub):
    """The RTI's linearized slip rows [s_f − ε_f, s_f + ε_f, s_r − ε_r, s_r + ε_r] per stage from
    the gradients J (n, 2, 8) and c = J v̄ − s̄ (n, 2): A (n, 4, 10), lb, ub (n, 4)."""
    for k in range(J.shape[0]):
        for r in range(4):
            t = r // 2
            for i in range(8):
                A[k, r, i] = J[k, t, i]
            for i in range(8, 10):
                A[k, r, i] = A_slacks[k, r, i]
            if r % 2 == 0:
                lb[k, r], ub[k, r] = -np.inf, bound[t] + c[k, t]
            else:
                lb[k, r], ub[k, r] = -bound[t] + c[k, t], np.inf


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
