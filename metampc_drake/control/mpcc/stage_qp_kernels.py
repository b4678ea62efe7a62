"""The numba half of :mod:`.stage_qp`: the stage problem's arrays written from the sparse QP's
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
