"""A quadratic program with optimal-control structure, in stage form: the value one QP solver
interface takes (docs/mpcc.md, "The QP in stage form").  acados and HPIPM call it an OCP QP::

    min  Σ_k ½ z_kᵀ H_k z_k + g_kᵀ z_k  +  Σ_e ½ h_e ε_e² + q_e ε_e
    s.t. s_{k+1} = A_k s_k + B_k w_k + c_k      (k = 0..N−1),   s_0 given,
         lo_j ≤ d_jᵀ [z_{k(j)}, ε] ≤ hi_j       (rows j),
         zlo_k ≤ z_k ≤ zhi_k,   ε_e ≥ εlo_e

with ``z_k = [s_k, w_k]`` (``nx`` states, ``nw`` inputs; stage N has states only: its inputs are
absent and ignored) and slacks ε, each in the rows of one stage.  A row holds at most one slack;
``±inf`` bounds are absent.  :class:`StageStructure` is what no QP of one controller changes (the
sizes, which variables each row reads); :class:`StageQp` holds one QP's numbers.  The dynamics act
on the first ``na`` states only (``A_k[:, na:] = 0``), which a solver may exploit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["StageStructure", "StageQp", "QpResult", "SOLVED", "ITERATION_LIMIT", "INFEASIBLE", "FAILED"]

#: :attr:`QpResult.status` values
SOLVED, ITERATION_LIMIT, INFEASIBLE, FAILED = "solved", "iteration_limit", "infeasible", "failed"


@dataclass(frozen=True, eq=False)
class StageStructure:
    """The shape of a family of stage QPs.

    ``N`` stages of ``nx`` states and ``nw`` inputs (``nz = nx + nw``); ``na`` states that the
    dynamics act on; ``ne`` slacks, slack e in stage ``slack_stage[e]``; ``m`` rows, row j in stage
    ``row_stage[j]`` reading the ``row_nnz[j]`` entries ``row_idx[j, :row_nnz[j]]`` of
    ``y_k = [z_k, ε]`` (an index below nz: a stage variable; nz + e: slack e, then the row's last
    entry).  Compared by identity: a controller builds its structure once."""

    N: int
    nx: int
    nw: int
    na: int
    slack_stage: np.ndarray
    row_stage: np.ndarray
    row_idx: np.ndarray
    row_nnz: np.ndarray

    def __post_init__(self):
        N, nz = self.N, self.nx + self.nw
        for name in ("slack_stage", "row_stage", "row_idx", "row_nnz"):
            a = np.ascontiguousarray(getattr(self, name), dtype=np.int64)
            a.flags.writeable = False
            object.__setattr__(self, name, a)
        m = self.row_stage.size
        if self.row_idx.shape[0] != m or self.row_nnz.shape != (m,):
            raise ValueError("row_stage, row_idx and row_nnz must describe the same rows")
        if m and (self.row_stage.min() < 0 or self.row_stage.max() > N):
            raise ValueError("a row's stage is outside 0..N")
        if self.slack_stage.size and (self.slack_stage.min() < 0 or self.slack_stage.max() > N):
            raise ValueError("a slack's stage is outside 0..N")
        for j in range(m):
            idx = self.row_idx[j, :self.row_nnz[j]]
            slacks = idx[idx >= nz] - nz
            if slacks.size > 1 or (slacks.size and idx[-1] < nz):
                raise ValueError(f"row {j} must hold at most one slack, as its last entry")
            if slacks.size and (slacks[0] >= self.ne or self.slack_stage[slacks[0]] != self.row_stage[j]):
                raise ValueError(f"row {j}'s slack is not a slack of its stage")
            if self.row_stage[j] == N and np.any((idx >= self.nx) & (idx < nz)):
                raise ValueError(f"row {j} reads an input of stage N, which has none")

    @property
    def nz(self) -> int:
        return self.nx + self.nw

    @property
    def ne(self) -> int:
        return int(self.slack_stage.size)

    @property
    def m(self) -> int:
        return int(self.row_stage.size)


@dataclass(eq=False)
class StageQp:
    """One QP of a :class:`StageStructure` (module docstring): ``H`` (N+1, nz, nz) symmetric,
    ``g`` (N+1, nz), ``A`` (N, nx, nx), ``B`` (N, nx, nw), ``c`` (N, nx), ``s0`` (nx,), slack
    curvatures ``h`` and gradients ``q`` (ne,), row values ``row_val`` (m, width) and bounds
    ``row_lo``, ``row_hi`` (m,), variable bounds ``zlo``, ``zhi`` (N+1, nz) and ``slack_lo`` (ne,)."""

    structure: StageStructure
    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    s0: np.ndarray
    h: np.ndarray
    q: np.ndarray
    row_val: np.ndarray
    row_lo: np.ndarray
    row_hi: np.ndarray
    zlo: np.ndarray
    zhi: np.ndarray
    slack_lo: np.ndarray

    def is_finite(self) -> bool:
        """Whether the QP's data are finite (its bounds may be infinite): a solver refuses it otherwise."""
        return all(np.isfinite(a).all() for a in (self.H, self.g, self.A, self.B, self.c, self.s0, self.h, self.q,
                                                  self.row_val)) and not any(
            np.isnan(a).any() for a in (self.row_lo, self.row_hi, self.zlo, self.zhi, self.slack_lo))

    def objective(self, z, e) -> float:
        """The cost at the stage variables ``z`` (N+1, nz) and slacks ``e`` (ne,)."""
        z, e = np.asarray(z, dtype=float), np.asarray(e, dtype=float)
        nx = self.structure.nx
        zz = z.copy()
        zz[-1, nx:] = 0.0  # stage N has no inputs
        return float(0.5 * np.einsum("ki,kij,kj->", zz, self.H, zz) + np.sum(self.g * zz)
                     + 0.5 * np.dot(self.h * e, e) + np.dot(self.q, e))

    def row_values(self, z, e) -> np.ndarray:
        """``d_jᵀ [z_{k(j)}, ε]`` of every row (m,)."""
        st = self.structure
        nz = st.nz
        y = np.concatenate([np.asarray(z, dtype=float).reshape(-1), np.asarray(e, dtype=float)])
        flat = np.where(st.row_idx < nz, st.row_stage[:, None] * nz + st.row_idx, (st.N + 1) * nz + st.row_idx - nz)
        mask = np.arange(st.row_idx.shape[1])[None, :] < st.row_nnz[:, None]
        return np.sum(np.where(mask, self.row_val * y[np.where(mask, flat, 0)], 0.0), axis=1)

    def violation(self, z, e) -> float:
        """The largest violation of the dynamics, the rows and the bounds at (z, e) (∞-norm)."""
        st = self.structure
        z, e = np.asarray(z, dtype=float), np.asarray(e, dtype=float)
        nx = st.nx
        s, w = z[:, :nx], z[:-1, nx:]
        dyn = s[1:] - (np.einsum("kij,kj->ki", self.A, s[:-1]) + np.einsum("kij,kj->ki", self.B, w) + self.c)
        r = self.row_values(z, e)
        zz = z.copy()
        zlo, zhi = self.zlo.copy(), self.zhi.copy()
        zlo[-1, nx:], zhi[-1, nx:] = -np.inf, np.inf
        parts = [np.abs(dyn).ravel(), np.abs(s[0] - self.s0), self.row_lo - r, r - self.row_hi,
                 zlo.ravel() - zz.ravel(), zz.ravel() - zhi.ravel(), self.slack_lo - e]
        return float(max([0.0] + [float(np.max(p)) for p in parts if p.size]))


@dataclass
class QpResult:
    """A QP solver's answer: ``status`` (:data:`SOLVED`, :data:`ITERATION_LIMIT`, :data:`INFEASIBLE`
    or :data:`FAILED`), the stage variables ``z`` (N+1, nz; stage N's inputs 0) and slacks ``e``,
    the solver's ``iterations`` and the ``qp`` it solved (for its objective)."""

    status: str
    z: np.ndarray
    e: np.ndarray
    iterations: int
    qp: StageQp

    @property
    def solved(self) -> bool:
        return self.status == SOLVED

    def objective(self) -> float:
        return self.qp.objective(self.z, self.e)
