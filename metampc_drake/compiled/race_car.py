"""The compiled twins of :mod:`metampc_drake.models.race_car` and of the tire estimator's
measurement, on one state (numba): the plant's RK4 step with Pacejka tires (:func:`rk4_step`), the
slip angles and forces (:func:`slips_and_forces`), the slip angles' gradients over a horizon
(:func:`slip_angle_jacobians`) and the measurement of the tire estimator (:func:`tire_observation`,
twin of :func:`metampc_drake.systems.tire_estimator.tire_observation`).  Each does the same
operations in the same order, with the same libm calls, as its numpy twin, so the floats are the
same bit for bit where numpy's float64 functions are the C library's (tested).  The arguments:
``tire`` the packed Pacejka pair ``[B_f, C_f, D_f, B_r, C_r, D_r]``, ``car`` the packed car
parameters (:func:`metampc_drake.models.race_car.car_array`).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np


@nb.njit(cache=True)
def slips_and_forces(x, delta, tire, car, lo):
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
    _, _, F_f, F_r = slips_and_forces(z, delta, tire, car, lo)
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
def slip_angle_jacobians(X, U, lf, lr, vx_min):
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
