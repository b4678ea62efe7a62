"""The numba half of :mod:`.sparse_qp` (wherever numba is installed): the box intersection and the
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
