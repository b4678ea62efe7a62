"""PIQP behind the QP-solver interface: a :class:`~.stage_qp.StageQp` as one sparse QP over
``x = [z_0, …, z_{N−1}, s_N, ε]``::

    min ½ xᵀPx + qᵀx   s.t.   A x = b (dynamics, s_0),   h_l ≤ G x ≤ h_u (rows),   x_l ≤ x ≤ x_u

Each matrix's sparsity pattern is fixed by the structure (dense stage blocks, explicit zeros kept),
so a QP after the first only replaces values and PIQP keeps its symbolic factorization and its
scaling (``preconditioner_reuse_on_update``).
"""

from __future__ import annotations

import numpy as np

from .stage_qp import FAILED, INFEASIBLE, ITERATION_LIMIT, SOLVED, QpResult, StageQp

__all__ = ["PiqpSolver", "piqp_available"]


def piqp_available() -> bool:
    from importlib.util import find_spec
    return find_spec("piqp") is not None


class _Csc:
    """A fixed pattern of COO entries (no duplicates) and its CSC matrix, whose values are set from
    the entries' values in COO order."""

    def __init__(self, rows, cols, shape):
        import scipy.sparse as sp
        rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
        key = cols * shape[0] + rows
        order = np.argsort(key, kind="stable")
        if np.any(np.diff(key[order]) == 0):
            raise ValueError("duplicate entries in a QP matrix pattern")
        self.order = order
        self.matrix = sp.csc_matrix((np.zeros(rows.size), rows[order].astype(np.int32),
                                     np.searchsorted(cols[order], np.arange(shape[1] + 1)).astype(np.int32)),
                                    shape=shape)

    def with_values(self, values):
        self.matrix.data = np.asarray(values, dtype=float)[self.order]
        return self.matrix


class _Layout:
    """The sparse patterns of one structure and the maps from the stage arrays to their entries."""

    def __init__(self, st):
        N, nx, nz, ne, m = st.N, st.nx, st.nz, st.ne, st.m
        self.n = n = N * nz + nx + ne
        self.e0 = N * nz + nx
        stage_off = np.arange(N + 1) * nz
        # P: the upper triangle of each stage block, then the slacks' diagonal
        iu, ju = np.triu_indices(nz)
        last = (iu < nx) & (ju < nx)
        rows = [stage_off[k] + iu for k in range(N)] + [stage_off[N] + iu[last], self.e0 + np.arange(ne)]
        cols = [stage_off[k] + ju for k in range(N)] + [stage_off[N] + ju[last], self.e0 + np.arange(ne)]
        self.P = _Csc(np.concatenate(rows), np.concatenate(cols), (n, n))
        self.P_iu, self.P_ju, self.P_last = iu, ju, last
        # A: per stage s_{k+1} − A_k s_k − B_k w_k = c_k, then s_0 = s0
        r, c = [], []
        for k in range(N):
            rr = k * nx + np.arange(nx)
            r += [np.repeat(rr, nz), rr]
            c += [np.tile(stage_off[k] + np.arange(nz), nx), stage_off[k + 1] + np.arange(nx)]
        r.append(N * nx + np.arange(nx))
        c.append(np.arange(nx))
        self.A = _Csc(np.concatenate(r), np.concatenate(c), (N * nx + nx, n))
        # G: the rows' entries
        width = st.row_idx.shape[1]
        mask = np.arange(width)[None, :] < st.row_nnz[:, None]
        flat = np.where(st.row_idx < nz, st.row_stage[:, None] * nz + st.row_idx, self.e0 + st.row_idx - nz)
        self.G_mask = mask
        self.G = _Csc(np.repeat(np.arange(m), width)[mask.ravel()], flat[mask], (m, n))
        # which variables are real (stage N's inputs are not)
        self.var_of_stage = np.concatenate([np.arange(N * nz), N * nz + np.arange(nx)])


class PiqpSolver:
    """Solves a :class:`StageQp` by PIQP (``options``: PIQP settings by name)."""

    name = "piqp"

    def __init__(self, options=None):
        import piqp  # noqa: F401  (fails here, not mid-race)
        self.options = dict(options or {})
        self._layouts = {}
        self._solver = None
        self._solver_layout = None

    def reset(self):
        """Drop the PIQP instance: the next QP is set up afresh (its scaling from that QP)."""
        self._solver = None

    def _layout(self, st) -> _Layout:
        got = self._layouts.get(id(st))
        if got is None or got[0] is not st:
            if len(self._layouts) > 8:
                self._layouts.clear()
            got = (st, _Layout(st))
            self._layouts[id(st)] = got
        return got[1]

    def solve(self, qp: StageQp, warm: bool = False) -> QpResult:
        import piqp
        st = qp.structure
        N, nx, nz, ne = st.N, st.nx, st.nz, st.ne
        if not qp.is_finite():
            return QpResult(FAILED, np.zeros((N + 1, nz)), np.zeros(ne), 0, qp)
        L = self._layout(st)
        Hu = qp.H[:N][:, L.P_iu, L.P_ju]
        HN = qp.H[N][L.P_iu[L.P_last], L.P_ju[L.P_last]]
        P = L.P.with_values(np.concatenate([Hu.ravel(), HN, qp.h]))
        q = np.concatenate([qp.g[:N].ravel(), qp.g[N, :nx], qp.q])
        AB = np.concatenate([-qp.A, -qp.B], axis=2)  # (N, nx, nz)
        A = L.A.with_values(np.concatenate([np.concatenate([AB[k].ravel(), np.ones(nx)]) for k in range(N)]
                                           + [np.ones(nx)]))
        b = np.concatenate([qp.c.ravel(), qp.s0])
        G = L.G.with_values(qp.row_val[L.G_mask])
        x_l = np.concatenate([qp.zlo.reshape(-1)[L.var_of_stage], qp.slack_lo])
        x_u = np.concatenate([qp.zhi.reshape(-1)[L.var_of_stage], np.full(ne, np.inf)])
        args = dict(P=P, c=q, A=A, b=b, G=G, h_l=qp.row_lo.copy(), h_u=qp.row_hi.copy(), x_l=x_l, x_u=x_u)
        z, e = np.zeros((N + 1, nz)), np.zeros(ne)
        try:
            if self._solver is None or self._solver_layout is not L:
                self._solver = piqp.SparseSolver()
                self._solver.settings.verbose = False
                for name, value in self.options.items():
                    setattr(self._solver.settings, name, value)
                self._solver.setup(**args)
                self._solver_layout = L
            else:
                self._solver.update(**args)
            status = self._solver.solve()
        except (ValueError, RuntimeError, TypeError):  # refused data: a failed solve, not a crash
            self._solver = None
            return QpResult(FAILED, z, e, 0, qp)
        res = self._solver.result
        x = np.array(res.x)
        z.reshape(-1)[:N * nz + nx] = x[:N * nz + nx]
        e[:] = x[L.e0:]
        name = status.name if hasattr(status, "name") else str(status)
        code = {"PIQP_SOLVED": SOLVED, "PIQP_MAX_ITER_REACHED": ITERATION_LIMIT,
                "PIQP_PRIMAL_INFEASIBLE": INFEASIBLE}.get(name, FAILED)
        return QpResult(code, z, e, int(res.info.iter), qp)
