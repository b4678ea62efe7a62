"""The compiled twin of :func:`metampc_drake.control.mpcc.contouring.linearize_track` (numba): the
contouring/lag costs and band rows about θ̄ from the track's frames; the same floats (tested)."""

from __future__ import annotations


import numba as nb
import numpy as np


@nb.njit(cache=True)
def linearize_track(c, t, wl, wr, tb, q_c, q_l, terminal_factor, margin):
    """:func:`.contouring.linearize_track`'s arrays from the frames (c, t, wl, wr) at θ̄ (n,) and
    the per-stage band margin (n,): the same operations in the same order, so the same floats."""
    n = tb.shape[0]
    Q = np.empty((n, 3, 3))
    bvec = np.empty((n, 3))
    const = np.empty(n)
    A = np.empty((n, 2, 3))
    lb = np.empty((n, 2))
    ub = np.empty((n, 2))
    ac = np.empty(3)
    al = np.empty(3)
    for k in range(n):
        n0, n1 = -t[k, 1], t[k, 0]
        nc = n0 * c[k, 0] + n1 * c[k, 1]
        tc = t[k, 0] * c[k, 0] + t[k, 1] * c[k, 1]
        qc, ql = q_c, q_l
        if k == n - 1:
            qc *= terminal_factor
            ql *= terminal_factor
        ac[0], ac[1], ac[2] = n0, n1, 0.0
        al[0], al[1], al[2] = -t[k, 0], -t[k, 1], 1.0
        b_c, b_l = -nc, tc - tb[k]
        for i in range(3):
            for j in range(3):
                Q[k, i, j] = 2.0 * (qc * ac[i] * ac[j] + ql * al[i] * al[j])
            bvec[k, i] = 2.0 * ((qc * b_c) * ac[i] + (ql * b_l) * al[i])
        const[k] = qc * (b_c * b_c) + ql * (b_l * b_l)
        A[k, 0, 0], A[k, 0, 1], A[k, 0, 2] = n0, n1, -1.0
        A[k, 1, 0], A[k, 1, 1], A[k, 1, 2] = n0, n1, 1.0
        lb[k, 0], lb[k, 1] = -np.inf, nc - (wr[k] - margin[k])
        ub[k, 0], ub[k, 1] = nc + (wl[k] - margin[k]), np.inf
    return Q, bvec, const, A, lb, ub
