"""The Riccati interior point (:mod:`metampc_drake.compiled.riccati_ip`, numba) behind the QP-solver
interface: a :class:`~.stage_qp.StageQp` is turned into the kernel's one-sided rows
``d_jᵀ y ≥ f_j`` (a two-sided row or a finite bound gives one or two), the index arrays cached per
structure and set of finite bounds, so each QP only copies values."""

from __future__ import annotations

import numpy as np

from .stage_qp import FAILED, ITERATION_LIMIT, SOLVED, QpResult, StageQp

__all__ = ["RiccatiSolver"]

_NO_MULTIPLIERS = np.empty(0)  #: the interior point's cold start


class _OneSided:
    """The kernel's rows of one structure and one pattern of finite bounds: general rows (lower
    ones, then upper ones), the stage variables' bounds, the slacks' bounds; index arrays and the
    source of each row's values and bound."""

    def __init__(self, st, lo_rows, hi_rows, zlo_flat, zhi_flat, slack_rows):
        nz, width = st.nz, max(1, st.row_idx.shape[1])
        self.lo_rows, self.hi_rows = lo_rows, hi_rows
        self.zlo_flat, self.zhi_flat = zlo_flat, zhi_flat  # flat (k·nz + i) indices of finite bounds
        self.slack_rows = slack_rows
        gen = np.concatenate([lo_rows, hi_rows])
        n_gen, n_box = gen.size, zlo_flat.size + zhi_flat.size
        m = n_gen + n_box + slack_rows.size
        self.m = m
        cidx = np.zeros((m, width), dtype=np.int64)
        cnnz = np.ones(m, dtype=np.int64)
        cstage = np.zeros(m, dtype=np.int64)
        cidx[:n_gen, :st.row_idx.shape[1]] = st.row_idx[gen]
        cnnz[:n_gen] = st.row_nnz[gen]
        cstage[:n_gen] = st.row_stage[gen]
        boxes = np.concatenate([zlo_flat, zhi_flat])
        cidx[n_gen:n_gen + n_box, 0] = boxes % nz
        cstage[n_gen:n_gen + n_box] = boxes // nz
        cidx[n_gen + n_box:, 0] = nz + slack_rows
        cstage[n_gen + n_box:] = st.slack_stage[slack_rows]
        # each slack's stage variables (over every row that holds it) and each entry's place there
        ne = st.ne
        support = [[] for _ in range(ne)]
        cslack = np.zeros(m, dtype=np.int64)
        cvpos = np.full((m, width), -1, dtype=np.int64)
        for j in range(m):
            ids = cidx[j, :cnnz[j]]
            if ids[-1] >= nz:
                e = int(ids[-1] - nz)
                cslack[j] = e
                for a, v in enumerate(ids[:-1]):
                    if int(v) not in support[e]:
                        support[e].append(int(v))
                    cvpos[j, a] = support[e].index(int(v))
        self.sup = np.zeros((ne, max([1] + [len(s) for s in support])), dtype=np.int64)
        for e, s in enumerate(support):
            self.sup[e, :len(s)] = s
        self.nsup = np.array([len(s) for s in support], dtype=np.int64)
        self.cidx, self.cnnz, self.cstage, self.cvpos, self.cslack = cidx, cnnz, cstage, cvpos, cslack
        self.n_gen, self.n_box = n_gen, n_box
        self.box_sign = np.concatenate([np.ones(zlo_flat.size), -np.ones(zhi_flat.size)])
        self.width = width

    def values(self, qp: StageQp):
        """(cval, cf) of ``qp``'s rows in this pattern."""
        m, n_gen, n_box = self.m, self.n_gen, self.n_box
        cval = np.zeros((m, self.width))
        w = qp.row_val.shape[1]
        nl = self.lo_rows.size
        cval[:nl, :w] = qp.row_val[self.lo_rows]
        cval[nl:n_gen, :w] = -qp.row_val[self.hi_rows]
        cval[n_gen:, 0] = 1.0
        cval[n_gen + self.zlo_flat.size:n_gen + n_box, 0] = -1.0
        zlo, zhi = qp.zlo.reshape(-1), qp.zhi.reshape(-1)
        cf = np.concatenate([qp.row_lo[self.lo_rows], -qp.row_hi[self.hi_rows], zlo[self.zlo_flat],
                             -zhi[self.zhi_flat], qp.slack_lo[self.slack_rows]])
        return cval, cf


class RiccatiSolver:
    """Solves a :class:`StageQp` of 10 states (7 of them in the dynamics) and 3 inputs, the shape
    the kernel is compiled for (the MPCC's), by the Riccati interior point; ``options``: ``tol``,
    ``gap_tol``, ``max_iter``.  A warm :meth:`solve` starts from the multipliers of the last QP
    when it had the same rows (the next QP of one RTI step)."""

    name = "riccati"

    def __init__(self, options=None):
        from ...compiled import riccati_ip
        self._ip = riccati_ip
        o = dict(options or {})
        self.tol, self.gap_tol = float(o.get("tol", 1e-6)), float(o.get("gap_tol", 1e-5))
        self.max_iter = int(o.get("max_iter", 50))
        self._patterns = {}  #: (structure, finite masks) -> _OneSided
        self._last = None  #: (pattern, λ) of the last solved QP

    def reset(self):
        """Forget the last QP's multipliers (the next warm solve starts cold)."""
        self._last = None

    def _pattern(self, qp: StageQp) -> _OneSided:
        st, ip = qp.structure, self._ip
        if (st.nx, st.nw, st.na) != (ip.NX, ip.NW, ip.NA):
            raise ValueError(f"the Riccati kernel is compiled for {ip.NX} states ({ip.NA} in the dynamics) and "
                             f"{ip.NW} inputs, not {st.nx} ({st.na}) and {st.nw}")
        lo_ok, hi_ok = np.isfinite(qp.row_lo), np.isfinite(qp.row_hi)
        zlo_ok, zhi_ok = np.isfinite(qp.zlo), np.isfinite(qp.zhi)
        zlo_ok[0, :st.nx] = zhi_ok[0, :st.nx] = False  # s_0 is given
        zlo_ok[-1, st.nx:] = zhi_ok[-1, st.nx:] = False  # stage N has no inputs
        sl_ok = np.isfinite(qp.slack_lo)
        key = (id(st), lo_ok.tobytes(), hi_ok.tobytes(), zlo_ok.tobytes(), zhi_ok.tobytes(), sl_ok.tobytes())
        got = self._patterns.get(key)
        if got is None or got[0] is not st:
            if len(self._patterns) > 32:
                self._patterns.clear()
            got = (st, _OneSided(st, np.flatnonzero(lo_ok), np.flatnonzero(hi_ok), np.flatnonzero(zlo_ok.ravel()),
                                 np.flatnonzero(zhi_ok.ravel()), np.flatnonzero(sl_ok)))
            self._patterns[key] = got
        return got[1]

    def solve(self, qp: StageQp, warm: bool = False) -> QpResult:
        st = qp.structure
        N, nz, ne = st.N, st.nz, st.ne
        z, e = np.zeros((N + 1, nz)), np.zeros(ne)
        if not qp.is_finite():
            self._last = None
            return QpResult(FAILED, z, e, 0, qp)
        pat = self._pattern(qp)
        cval, cf = pat.values(qp)
        lam0 = self._last[1] if warm and self._last is not None and self._last[0] is pat else _NO_MULTIPLIERS
        lam = np.empty(pat.m)
        H = np.ascontiguousarray(qp.H)
        it, status = self._ip.solve(H, np.ascontiguousarray(qp.g), np.ascontiguousarray(qp.h),
                                    np.ascontiguousarray(qp.q), st.slack_stage, pat.sup, pat.nsup,
                                    np.ascontiguousarray(qp.A), np.ascontiguousarray(qp.B), np.ascontiguousarray(qp.c),
                                    np.ascontiguousarray(qp.s0), pat.cidx, cval, pat.cnnz, pat.cstage, pat.cvpos,
                                    pat.cslack, cf, self.tol, self.gap_tol, self.max_iter, z, e, lam0, lam)
        self._last = (pat, lam) if status == 0 else None
        return QpResult({0: SOLVED, 1: ITERATION_LIMIT}.get(int(status), FAILED), z, e, int(it), qp)
