"""The numba half of :mod:`~metampc_drake.control.mpcc.sparse_qp` (wherever numba is installed): the box intersection and the
sparse matrices' values of :meth:`~.sparse_qp.DeviationQp.assemble`, with the operations of the
numpy code they replace in its order (``np.maximum`` / ``np.minimum`` layer by layer,
``np.bincount``'s sequential sums), so the QP is the same to the bit (tested)."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def box_bounds(zbar, idx, order, lb, ub, x_l, x_u):
    """x_l, x_u (n,) = the intersection of the boxes ``lb[p] ≤ z[idx[p]] ≤ ub[p]`` shifted to
    Δ = z − z̄, the entries taken in ``order`` (numpy's NaN-propagating maximum and minimum)."""
    for j in range(x_l.shape[0]):
        x_l[j] = -np.inf
        x_u[j] = np.inf
    for q in range(order.shape[0]):
        p = order[q]
        j = idx[p]
        v = zbar[j]
        lo, hi = lb[p] - v, ub[p] - v
        a = x_l[j]
        x_l[j] = a if (a >= lo or a != a) else lo
        a = x_u[j]
        x_u[j] = a if (a <= hi or a != a) else hi


@nb.njit(cache=True)
def scatter_add(slot, take, values, out):
    """``out = np.bincount(slot, weights=values[take], minlength=out.size)``."""
    for j in range(out.shape[0]):
        out[j] = 0.0
    for i in range(slot.shape[0]):
        out[slot[i]] += values[take[i]]


@nb.njit(cache=True)
def _scatter_tail(slot, take, values, tail, start, out):
    """``values[start:] = tail``, then :func:`scatter_add` of ``values`` into ``out``."""
    for i in range(tail.shape[0]):
        values[start + i] = tail[i]
    scatter_add(slot, take, values, out)


@nb.njit(cache=True)
def deviation_values(zbar, mats, mat_off, mat_m, mat_n, mat_idx, idx_off, to_b, dst_off, lbs, ubs,
                     quad, quad_off, quad_n, quad_idx, quad_ioff, quad_b, quad_c,
                     box_idx, box_order, box_lb, box_ub, fixed,
                     Q, b2, sum_c2, As, slip_idx, slip_lb, slip_ub, At, lb2, ub2, Ad, bd2,
                     P_slot, P_take, P_vals, P_start, A_slot, A_take, A_vals, A_start, G_slot, G_take, G_vals, G_start,
                     q_idx, q_vals, n_eq_rows,
                     x_l, x_u, b, h_l, h_u, qv, P_data, A_data, G_data):
    """The values of :meth:`~.sparse_qp.DeviationQp.assemble` about ``zbar`` for a QP of the
    pattern whose pinned variables are ``fixed``, with the numpy assembly's operations in its order
    (BLAS products through ``np.dot``, as ``@``; ``np.bincount``'s sequential sums): fills x_l, x_u,
    b, h_l, h_u, qv and the three matrices' data; returns (0, the constant c) or (1, nan) if the
    pinned variables are not ``fixed`` (a new pattern: the numpy assembly sets it up).

    ``mats``: the constant row groups' A (Fortran order, flat), group g's at ``mat_off[g]``, of shape
    (mat_m[g], mat_n[g]) over the variables ``mat_idx[idx_off[g]:]``; its shifted bounds go to b
    (``to_b[g]``) or h_l/h_u at ``dst_off[g]``.  ``quad``: the quadratic terms' Q likewise, their
    linear parts first in ``q_vals``."""
    box_bounds(zbar, box_idx, box_order, box_lb, box_ub, x_l, x_u)
    nf = 0
    for j in range(x_l.shape[0]):
        if x_l[j] == x_u[j]:
            if nf >= fixed.shape[0] or fixed[nf] != j:
                return 1, np.nan
            nf += 1
    if nf != fixed.shape[0]:
        return 1, np.nan
    lo = 0
    for g in range(mat_m.shape[0]):
        m, n = mat_m[g], mat_n[g]
        A = mats[mat_off[g]:mat_off[g] + m * n].reshape((n, m)).T
        v = np.empty(n)
        for i in range(n):
            v[i] = zbar[mat_idx[idx_off[g] + i]]
        shift = np.dot(A, v)
        d = dst_off[g]
        for i in range(m):
            if to_b[g]:
                b[d + i] = lbs[lo + i] - shift[i]
            else:
                h_l[d + i] = lbs[lo + i] - shift[i]
                h_u[d + i] = ubs[lo + i] - shift[i]
        lo += m
    # the dynamics rows, then the pinned variables as equality rows
    for i in range(bd2.shape[0]):
        b[n_eq_rows + i] = bd2[i]
    for i in range(fixed.shape[0]):
        j = fixed[i]
        b[n_eq_rows + bd2.shape[0] + i] = x_l[j]
        x_l[j] = -np.inf
        x_u[j] = np.inf
    # the slip rows and the band rows after the constant groups' rows of G
    r = dst_off[mat_m.shape[0]]
    for k in range(As.shape[0]):
        v = np.empty(As.shape[2])
        for i in range(As.shape[2]):
            v[i] = zbar[slip_idx[k, i]]
        shift = np.dot(As[k], v)
        for i in range(As.shape[1]):
            h_l[r] = slip_lb[k, i] - shift[i]
            h_u[r] = slip_ub[k, i] - shift[i]
            r += 1
    for i in range(lb2.shape[0]):
        h_l[r + i] = lb2[i]
        h_u[r + i] = ub2[i]
    # the objective: each quadratic term's linear part about z̄, then the stage costs'
    const = 0.0
    pos = 0
    for t in range(quad_n.shape[0]):
        n = quad_n[t]
        Qt = quad[quad_off[t]:quad_off[t] + n * n].reshape((n, n)).T
        v = np.empty(n)
        for i in range(n):
            v[i] = zbar[quad_idx[quad_ioff[t] + i]]
        Qv = np.dot(Qt, v)
        bt = quad_b[quad_ioff[t]:quad_ioff[t] + n]
        half = np.empty(n)
        for i in range(n):
            q_vals[pos + i] = bt[i] + Qv[i]
            half[i] = bt[i] + 0.5 * Qv[i]
        const += quad_c[t] + np.dot(v, half)
        pos += n
    for i in range(b2.shape[0]):
        q_vals[pos + i] = b2[i]
    scatter_add(q_idx, np.arange(q_idx.shape[0]), q_vals, qv)
    _scatter_tail(P_slot, P_take, P_vals, Q, P_start, P_data)
    for i in range(Ad.shape[0]):
        A_vals[A_start + i] = Ad[i]
    for i in range(fixed.shape[0]):
        A_vals[A_start + Ad.shape[0] + i] = 1.0
    scatter_add(A_slot, A_take, A_vals, A_data)
    flat = As.reshape(-1)
    for i in range(flat.shape[0]):
        G_vals[G_start + i] = flat[i]
    _scatter_tail(G_slot, G_take, G_vals, At, G_start + flat.shape[0], G_data)
    return 0, const + sum_c2
