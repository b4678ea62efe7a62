"""The compiled twins of the MPCC's prediction model (:class:`metampc_drake.control.mpcc.model.FeatureBicycle`,
numba): the bicycle with lateral forces ``F = Φ(s)ᵀα`` of subset-of-regressors, tanh-network or
Pacejka features (:func:`continuous`), its RK4 stage with the sensitivities ∂x⁺/∂[x, u]
(:func:`discrete`) or the states alone (:func:`discrete_values`), the continuous ∂f/∂x of the substep
choice (:func:`state_jacobians`, :func:`substep_ratio`, :func:`spectral_radii`), written as loops over
the stages; equal to the numpy twins to round-off (~1e-13; tested).  A tire is passed as one tuple
``(kind, floats, ints, α)`` (:data:`SOR`, :data:`NEURAL`, :data:`PACEJKA`; packed by
:func:`metampc_drake.control.mpcc.model.pack_features`), the car as its packed parameters ``P``.
"""

from __future__ import annotations


import numba as nb
import numpy as np


SOR, NEURAL, PACEJKA = 0, 1, 2  #: the feature kinds of a packed tire


@nb.njit(cache=True)
def force(kind, fv, iv, a, s):
    """F = Φ(s)ᵀa and dF/ds."""
    if kind == SOR:
        c, scale = fv[0], fv[1]
        F = 0.0
        dF = 0.0
        for i in range(a.shape[0]):
            d = s - fv[2 + i]
            e = scale * np.exp(c * d * d)
            F += e * a[i]
            dF += e * (2.0 * c) * d * a[i]
        return F, dF
    if kind == PACEJKA:
        B, C = fv[0], fv[1]
        t = np.arctan(B * s)
        return np.sin(C * t) * a[0], np.cos(C * t) * C * B / (1.0 + B * B * s * s) * a[0]
    # tanh network, forward mode in s
    layers = iv[0]
    h = np.empty(1)
    dh = np.empty(1)
    h[0], dh[0] = s, 1.0
    off = 0
    for L in range(layers):
        n_out, n_in = iv[1 + 2 * L], iv[2 + 2 * L]
        z = np.empty(n_out)
        dz = np.empty(n_out)
        for i in range(n_out):
            acc, dacc = 0.0, 0.0
            for j in range(n_in):
                w = fv[off + i * n_in + j]
                acc += w * h[j]
                dacc += w * dh[j]
            z[i] = acc + fv[off + n_out * n_in + i]
            dz[i] = dacc
        off += n_out * n_in + n_out
        if L < layers - 1:
            for i in range(n_out):
                z[i] = np.tanh(z[i])
                dz[i] = dz[i] * (1.0 - z[i] * z[i])
        h, dh = z, dz
    F, dF = 0.0, 0.0
    for i in range(a.shape[0]):
        F += h[i] * a[i]
        dF += dh[i] * a[i]
    return F, dF

@nb.njit(cache=True)
def continuous(x, u, front, rear, P, vx_min, f, A, B):
    """f, ∂f/∂x, ∂f/∂u at one point (bicycle_dynamics' equations and Jacobian)."""
    kf, ff, jf, af = front
    kr, fr, jr, ar = rear
    m, Iz, lf, lr, Cm1, Cm2, Cr0, Cr2 = P[0], P[1], P[2], P[3], P[4], P[5], P[6], P[7]
    psi, vx, vy, om = x[2], x[3], x[4], x[5]
    T, delta = u[0], u[1]
    vxs, dvxs = (vx, 1.0) if vx > vx_min else (vx_min, 0.0)
    yf, yr = vy + om * lf, vy - om * lr
    F_f, dF_f = force(kf, ff, jf, af, delta - np.arctan2(yf, vxs))
    F_r, dF_r = force(kr, fr, jr, ar, -np.arctan2(yr, vxs))
    F_x = (Cm1 - Cm2 * vx) * T - Cr0 - Cr2 * vx * vx
    cp, sp, cd, sd = np.cos(psi), np.sin(psi), np.cos(delta), np.sin(delta)
    f[0] = vx * cp - vy * sp
    f[1] = vx * sp + vy * cp
    f[2] = om
    f[3] = (F_x - F_f * sd) / m + vy * om
    f[4] = (F_r + F_f * cd) / m - vx * om
    f[5] = (F_f * lf * cd - F_r * lr) / Iz
    rf, rr = 1.0 / (yf * yf + vxs * vxs), 1.0 / (yr * yr + vxs * vxs)
    sf_vx, sf_vy = yf * rf * dvxs, -vxs * rf
    sf_om = lf * sf_vy
    sr_vx, sr_vy = yr * rr * dvxs, -vxs * rr
    sr_om = -lr * sr_vy
    A[:, :] = 0.0
    B[:, :] = 0.0
    A[0, 2], A[0, 3], A[0, 4] = -vx * sp - vy * cp, cp, -sp
    A[1, 2], A[1, 3], A[1, 4] = vx * cp - vy * sp, sp, cp
    A[2, 5] = 1.0
    g = dF_f * sd / m
    A[3, 3] = (-Cm2 * T - 2.0 * Cr2 * vx) / m - g * sf_vx
    A[3, 4] = -g * sf_vy + om
    A[3, 5] = -g * sf_om + vy
    h = dF_f * cd
    A[4, 3] = (dF_r * sr_vx + h * sf_vx) / m - om
    A[4, 4] = (dF_r * sr_vy + h * sf_vy) / m
    A[4, 5] = (dF_r * sr_om + h * sf_om) / m - vx
    A[5, 3] = (lf * h * sf_vx - lr * dF_r * sr_vx) / Iz
    A[5, 4] = (lf * h * sf_vy - lr * dF_r * sr_vy) / Iz
    A[5, 5] = (lf * h * sf_om - lr * dF_r * sr_om) / Iz
    B[3, 0] = (Cm1 - Cm2 * vx) / m
    B[3, 1] = -(dF_f * sd + F_f * cd) / m
    dd = dF_f * cd - F_f * sd
    B[4, 1] = dd / m
    B[5, 1] = lf * dd / Iz

@nb.njit(cache=True)
def discrete(X, U, front, rear, P, vx_min, Ts, M):
    """x⁺ (6, n) and ∂x⁺/∂[x, u] (n, 6, 8) of M RK4 steps over Ts per stage."""
    n = X.shape[1]
    Xn = np.empty((6, n))
    S_out = np.empty((n, 6, 8))
    h = Ts / M
    f = np.empty(6)
    A = np.empty((6, 6))
    B = np.empty((6, 2))
    k = np.empty((4, 6))
    dk = np.empty((4, 6, 8))
    xs = np.empty(6)
    Ss = np.empty((6, 8))
    x = np.empty(6)
    u = np.empty(2)
    S = np.empty((6, 8))
    for b in range(n):
        for i in range(6):
            x[i] = X[i, b]
        u[0], u[1] = U[0, b], U[1, b]
        S[:, :] = 0.0
        for i in range(6):
            S[i, i] = 1.0
        for _ in range(M):
            for st in range(4):
                c = 0.0 if st == 0 else (0.5 * h if st < 3 else h)
                for i in range(6):
                    xs[i] = x[i] + c * k[st - 1, i] if st > 0 else x[i]
                    for j in range(8):
                        Ss[i, j] = S[i, j] + c * dk[st - 1, i, j] if st > 0 else S[i, j]
                continuous(xs, u, front, rear, P, vx_min, f, A, B)
                for i in range(6):
                    k[st, i] = f[i]
                    for j in range(8):
                        acc = 0.0
                        for q in range(6):
                            acc += A[i, q] * Ss[q, j]
                        dk[st, i, j] = acc
                    dk[st, i, 6] += B[i, 0]
                    dk[st, i, 7] += B[i, 1]
            for i in range(6):
                x[i] = x[i] + (h / 6.0) * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
                for j in range(8):
                    S[i, j] = S[i, j] + (h / 6.0) * (dk[0, i, j] + 2.0 * dk[1, i, j] + 2.0 * dk[2, i, j]
                                                     + dk[3, i, j])
        for i in range(6):
            Xn[i, b] = x[i]
            for j in range(8):
                S_out[b, i, j] = S[i, j]
    return Xn, S_out

@nb.njit(cache=True)
def discrete_values(X, U, front, rear, P, vx_min, Ts, M):
    """x⁺ (6, n) of M RK4 steps over Ts per stage (rk4's states, without the sensitivities)."""
    n = X.shape[1]
    Xn = np.empty((6, n))
    h = Ts / M
    f = np.empty(6)
    A = np.empty((6, 6))
    B = np.empty((6, 2))
    k = np.empty((4, 6))
    xs = np.empty(6)
    x = np.empty(6)
    u = np.empty(2)
    for b in range(n):
        for i in range(6):
            x[i] = X[i, b]
        u[0], u[1] = U[0, b], U[1, b]
        for _ in range(M):
            for st in range(4):
                c = 0.0 if st == 0 else (0.5 * h if st < 3 else h)
                for i in range(6):
                    xs[i] = x[i] + c * k[st - 1, i] if st > 0 else x[i]
                continuous(xs, u, front, rear, P, vx_min, f, A, B)
                for i in range(6):
                    k[st, i] = f[i]
            for i in range(6):
                x[i] = x[i] + (h / 6.0) * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])
        for i in range(6):
            Xn[i, b] = x[i]
    return Xn

@nb.njit(cache=True)
def state_jacobians(X, U, front, rear, P, vx_min):
    """∂f/∂x (n, 6, 6) of the continuous dynamics at the points X (6, n), U (2, n)."""
    n = X.shape[1]
    out = np.empty((n, 6, 6))
    f = np.empty(6)
    A = np.empty((6, 6))
    B = np.empty((6, 2))
    x = np.empty(6)
    u = np.empty(2)
    for b in range(n):
        for i in range(6):
            x[i] = X[i, b]
        u[0], u[1] = U[0, b], U[1, b]
        continuous(x, u, front, rear, P, vx_min, f, A, B)
        out[b] = A
    return out

@nb.njit(cache=True)
def spectral_radii(A):
    """max |λ| of each 3×3 matrix of A (n, 3, 3), from the roots of its characteristic polynomial
    λ³ − tr λ² + m λ − det (Cardano; the trigonometric form for three real roots): the substep
    choice's stiffness, to ~1e-8 relative (LAPACK's eigenvalues differ in the last digits)."""
    n = A.shape[0]
    out = np.empty(n)
    for k in range(n):
        a, b, c = A[k, 0, 0], A[k, 0, 1], A[k, 0, 2]
        d, e, f = A[k, 1, 0], A[k, 1, 1], A[k, 1, 2]
        g, h, i = A[k, 2, 0], A[k, 2, 1], A[k, 2, 2]
        tr = a + e + i
        m = (a * e - b * d) + (a * i - c * g) + (e * i - f * h)
        det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        s = tr / 3.0  # λ = t + s: t³ + p t + q = 0
        p = m - tr * tr / 3.0
        q = -2.0 * tr * tr * tr / 27.0 + tr * m / 3.0 - det
        disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
        if disc > 0.0:  # one real root and a complex pair
            r = np.sqrt(disc)
            u = np.cbrt(-q / 2.0 + r)
            v = np.cbrt(-q / 2.0 - r)
            re = -(u + v) / 2.0 + s
            im = np.sqrt(3.0) / 2.0 * (u - v)
            out[k] = max(abs(u + v + s), np.sqrt(re * re + im * im))
        elif p < 0.0:  # three real roots
            rr = 2.0 * np.sqrt(-p / 3.0)
            arg = min(1.0, max(-1.0, 3.0 * q / (p * rr)))
            th = np.arccos(arg) / 3.0
            best = 0.0
            for j in range(3):
                best = max(best, abs(rr * np.cos(th - 2.0 * np.pi * j / 3.0) + s))
            out[k] = best
        else:  # a triple root
            out[k] = abs(s)
    return out

@nb.njit(cache=True)
def substep_ratio(X, U, front, rear, P, vx_min, Ts):
    """``max ρ(∂f/∂(v_x, v_y, ω)) · Ts / 2.5`` over the stages X (6, n), U (2, n) whose Jacobian
    block is finite (:func:`spectral_radii`), and how many were finite: the stiffness that
    :meth:`~.model.FeatureBicycle.stable_substeps` reads, in its order of operations."""
    J = state_jacobians(X, U, front, rear, P, vx_min)
    n = J.shape[0]
    blocks = np.empty((n, 3, 3))
    m = 0
    for b in range(n):
        ok = True
        for i in range(3):
            for j in range(3):
                if not np.isfinite(J[b, 3 + i, 3 + j]):
                    ok = False
        if ok:
            for i in range(3):
                for j in range(3):
                    blocks[m, i, j] = J[b, 3 + i, 3 + j]
            m += 1
    if m == 0:
        return np.nan, 0
    return spectral_radii(blocks[:m]).max() * Ts / 2.5, m
