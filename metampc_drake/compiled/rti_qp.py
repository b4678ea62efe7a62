"""The compiled twin of :meth:`metampc_drake.control.mpcc.rti_qp.RtiQp.build` (numba): the RTI's QP in
stage form about an iterate, written into fresh arrays in one pass; the same operations as the numpy
build but the Hessian-gradient product, summed here stage variable by stage variable (equal to
round-off: tested).  Its arguments come bundled: ``point`` (the stage vectors z̄ and slacks ē),
``track`` (the linearization's Q, b, A, lb, ub, θ̄), ``model`` (F, S), ``slip`` (s̄, J, the bound
per tire, on/off), ``steer`` (the steering limits), ``consts`` (the constant templates and index
maps of the structure), ``scalars`` (Ts, ρ_1, ρ_2, T_min, T_max, v_min, v_max, trust region).
"""

from __future__ import annotations

import numba as nb
import numpy as np

_X, _Y, _VX, _TH, _TP, _DP, _VSP, _T, _D, _VS = 0, 1, 3, 6, 7, 8, 9, 10, 11, 12
NX, NW = 10, 3
NZ = NX + NW


@nb.njit(cache=True)
def build(point, track, model, slip, steer, consts, scalars):
    """(H, g, A, B, c, q, row values, row lo, row hi, zlo, zhi, slack lo) of the QP (module docstring)."""
    zs, eb = point
    Q, bq, linA, lb, ub, theta_bar = track
    F, S = model
    s_bar, J, bound, has_slip = slip
    H0, g0, A0, B0, val0, lo0, hi0, zlo0, zhi0, contour, r_band, e_band, r_slip, e_slip, support_f, support_r, \
        r_rate, rate, h = consts
    Ts, rho1, rho2, T_min, T_max, v_min, v_max, tr = scalars
    N = F.shape[1]
    H = H0.copy()
    g = g0.copy()
    for k in range(1, N + 1):
        for a in range(3):
            ia = contour[a]
            g[k, ia] += bq[k - 1, a]
            for b in range(3):
                H[k, ia, contour[b]] += Q[k - 1, a, b]
    for k in range(N + 1):
        for i in range(NZ):
            s = 0.0
            for j in range(NZ):
                s += H[k, i, j] * zs[k, j]
            g[k, i] += s
    A = A0.copy()
    B = B0.copy()
    c = np.zeros((N, NX))
    for k in range(N):
        for i in range(6):
            for j in range(6):
                A[k, i, j] = S[k, i, j]
            B[k, i, 0] = S[k, i, 6]
            B[k, i, 1] = S[k, i, 7]
            c[k, i] = F[i, k] - zs[k + 1, i]
        c[k, _TH] = zs[k, _TH] + Ts * zs[k, _VS] - zs[k + 1, _TH]
    ne = eb.shape[0]
    q = np.empty(ne)
    for e in range(ne):
        q[e] = rho1 + 2.0 * rho2 * eb[e]
    val = val0.copy()
    lo = lo0.copy()
    hi = hi0.copy()
    for k in range(N):  # band rows about z̄: n·p̄ ∓ σ̄ moved to the bounds
        r0, r1 = r_band[k, 0], r_band[k, 1]
        for r in range(2):
            for i in range(2):
                val[r_band[k, r], i] = linA[k, r, i]
        npbar = linA[k, 0, 0] * zs[k + 1, 0] + linA[k, 0, 1] * zs[k + 1, 1]
        sig = eb[e_band[k]]
        hi[r0] = ub[k, 0] - (npbar - sig)
        lo[r1] = lb[k, 1] - (npbar + sig)
    if has_slip:
        for k in range(N):
            for t in range(2):
                sup = support_f if t == 0 else support_r
                for r in range(2):
                    row = r_slip[k, t, r]
                    for a in range(sup.shape[0]):
                        val[row, a] = J[k, t, sup[a]]
                e = eb[e_slip[k, t]]
                hi[r_slip[k, t, 0]] = bound[t] - s_bar[k, t] + e
                lo[r_slip[k, t, 1]] = -bound[t] - s_bar[k, t] - e
    for k in range(N):
        for j in range(2):
            du = zs[k, _T + j] - zs[k, _TP + j]  # ū_k − ū_{k−1}
            lo[r_rate[k, j]] = -rate[j] - du
            hi[r_rate[k, j]] = rate[j] - du
    zlo = zlo0.copy()
    zhi = zhi0.copy()
    for k in range(N):
        zlo[k, _T], zhi[k, _T] = T_min - zs[k, _T], T_max - zs[k, _T]
        zlo[k, _D], zhi[k, _D] = -steer[k] - zs[k, _D], steer[k] - zs[k, _D]
        zlo[k, _VS], zhi[k, _VS] = -zs[k, _VS], v_max - zs[k, _VS]
    for k in range(1, N + 1):
        zlo[k, _VX], zhi[k, _VX] = v_min - zs[k, _VX], v_max - zs[k, _VX]
        zlo[k, _TH], zhi[k, _TH] = theta_bar[k] - tr - zs[k, _TH], theta_bar[k] + tr - zs[k, _TH]
    slack_lo = np.empty(ne)
    for e in range(ne):
        slack_lo[e] = -eb[e]
    return H, g, A, B, c, q, val, lo, hi, zlo, zhi, slack_lo
