"""The numba half of :mod:`~metampc_drake.control.mpcc.stage_qp`: the stage problem's arrays written from the sparse QP's
values through the maps built once per pattern (the same operations, in the same order, as the
numpy scatter they replace: ``np.bincount`` for the Hessian, assignments elsewhere)."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def _finite(x):
    for v in x:
        if not np.isfinite(v):
            return False
    return True


@nb.njit(cache=True)
def write_stage_problem(Pd, Ad, Gd, q, b, hl, hu, xl, xu, hz_src, hz_dst, hz_sign, he_src, he_dst, core, core_dst,
                        a_src, a_dst, c_rows, c_dst, s0_rows, s0_loc, g_src, g_dst, boxes, slacks, one_src, zero_src,
                        zero_slots, low, upp, row, sign, AB0, rval0, Hz, He, gz, ge, AB, c, s0, cval, cf):
    """Fill Hz, He, gz, ge, AB, c, s0 (flat, zeroed by the caller but AB), cval and cf; 0, or 1 if
    the data are not finite, 2 if the rows are not those of the maps."""
    if not (_finite(Pd) and _finite(q) and _finite(Ad) and _finite(b) and _finite(Gd)):
        return 1
    for s in one_src:
        if Ad[s] != 1.0:
            return 2
    for s in zero_src:
        if Ad[s] != 0.0:
            return 2
    for s in zero_slots:
        if Gd[s] != 0.0:
            return 2
    for i in range(hz_src.shape[0]):
        w = Pd[hz_src[i]]
        if hz_sign[i] != 0:
            w = hz_sign[i] * abs(w)
        Hz[hz_dst[i]] += w
    for i in range(he_src.shape[0]):
        He[he_dst[i]] = Pd[he_src[i]]
    for i in range(core.shape[0]):
        gz[core_dst[i]] = q[core[i]]
    for i in range(slacks.shape[0]):
        ge[i] = q[slacks[i]]
    AB[:] = AB0
    for i in range(a_src.shape[0]):
        AB[a_dst[i]] = -Ad[a_src[i]]
    for i in range(c_rows.shape[0]):
        c[c_dst[i]] = b[c_rows[i]]
    for i in range(s0_rows.shape[0]):
        s0[s0_loc[i]] = b[s0_rows[i]]
    rval = rval0.copy()
    flat = rval.reshape(-1)
    for i in range(g_src.shape[0]):
        flat[g_dst[i]] = Gd[g_src[i]]
    for j in range(row.shape[0]):
        r = row[j]
        for a in range(rval.shape[1]):
            cval[j, a] = sign[j] * rval[r, a]
    nG = hl.shape[0]
    for i in range(low.shape[0]):
        r = low[i]
        cf[i] = hl[r] if r < nG else xl[boxes[r - nG]]
    n = low.shape[0]
    for i in range(upp.shape[0]):
        r = upp[i]
        cf[n + i] = -(hu[r] if r < nG else xu[boxes[r - nG]])
    return 0


@nb.njit(cache=True)
def _same_finite(v, mask, start):
    for i in range(v.shape[0]):
        if np.isfinite(v[i]) != mask[start + i]:
            return False
    return True


@nb.njit(cache=True)
def stage_arrays(Pd, Ad, Gd, q, b, hl, hu, xl, xu, lo_mask, hi_mask, hz_src, hz_dst, hz_sign, he_src, he_dst, core,
                 core_dst, a_src, a_dst, c_rows, c_dst, s0_rows, s0_loc, g_src, g_dst, boxes, slacks, one_src, zero_src,
                 zero_slots, low, upp, row, sign, AB0, rval0, Hz, He, gz, ge, AB, c, s0, cval, cf, A_out, B_out):
    """:func:`write_stage_problem` for a QP whose finite bounds are those of the rows it was given
    (``lo_mask``, ``hi_mask``: which of [h_l, x_l[boxes]] and [h_u, x_u[boxes]] are finite),
    zeroing its outputs first and splitting the transitions into A_out (N, NX, NX) and B_out
    (N, NX, NW); 3 if the finite bounds differ (other one-sided rows: the caller sets them up)."""
    nG = hl.shape[0]
    if not (_same_finite(hl, lo_mask, 0) and _same_finite(hu, hi_mask, 0)):
        return 3
    for i in range(boxes.shape[0]):
        if np.isfinite(xl[boxes[i]]) != lo_mask[nG + i] or np.isfinite(xu[boxes[i]]) != hi_mask[nG + i]:
            return 3
    Hz[:] = 0.0
    He[:] = 0.0
    gz[:] = 0.0
    c[:] = 0.0
    s0[:] = 0.0
    status = write_stage_problem(Pd, Ad, Gd, q, b, hl, hu, xl, xu, hz_src, hz_dst, hz_sign, he_src, he_dst, core,
                                 core_dst, a_src, a_dst, c_rows, c_dst, s0_rows, s0_loc, g_src, g_dst, boxes, slacks,
                                 one_src, zero_src, zero_slots, low, upp, row, sign, AB0, rval0, Hz, He, gz, ge, AB,
                                 c, s0, cval, cf)
    if status != 0:
        return status
    N, NX, NW = A_out.shape[0], A_out.shape[1], B_out.shape[2]
    NZ = NX + NW
    for k in range(N):
        for i in range(NX):
            for j in range(NX):
                A_out[k, i, j] = AB[(k * NX + i) * NZ + j]
            for j in range(NW):
                B_out[k, i, j] = AB[(k * NX + i) * NZ + NX + j]
    return 0
