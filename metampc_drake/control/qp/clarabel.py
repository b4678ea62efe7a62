"""Clarabel through Drake behind the QP-solver interface, the reference: a :class:`~.stage_qp.StageQp`
as one ``MathematicalProgram`` per structure (a quadratic cost and a linear constraint of each
stage's rows per stage, one linear equality per transition, bounding boxes), built on the first QP
and updated in place by every later one."""

from __future__ import annotations

import numpy as np
from pydrake.solvers import ClarabelSolver, MathematicalProgram, SolutionResult, SolverOptions

from .stage_qp import FAILED, INFEASIBLE, ITERATION_LIMIT, SOLVED, QpResult, StageQp

__all__ = ["ClarabelQpSolver"]


class _Program:
    """The MathematicalProgram of one structure and the bindings each QP updates."""

    def __init__(self, st):
        N, nx, nz, ne = st.N, st.nx, st.nz, st.ne
        prog = MathematicalProgram()
        self.z = [prog.NewContinuousVariables(nz if k < N else nx, f"z{k}") for k in range(N + 1)]
        self.e = prog.NewContinuousVariables(ne, "e")
        self.costs = [prog.AddQuadraticCost(np.eye(len(v)), np.zeros(len(v)), v, is_convex=True).evaluator()
                      for v in self.z]
        self.slack_cost = (prog.AddQuadraticCost(np.eye(ne), np.zeros(ne), self.e, is_convex=True).evaluator()
                           if ne else None)
        self.dynamics = []
        for k in range(N):
            v = np.concatenate([self.z[k], self.z[k + 1][:nx]])
            A0 = np.zeros((nx, nz + nx))
            A0[:, nz:] = np.eye(nx)
            self.dynamics.append(prog.AddLinearEqualityConstraint(A0, np.zeros(nx), v).evaluator())
        # each stage's rows over [z_k, its slacks]
        self.row_groups = []
        for k in range(N + 1):
            rows = np.flatnonzero(st.row_stage == k)
            if not rows.size:
                continue
            idx = st.row_idx[rows]
            nnz = st.row_nnz[rows]
            mask = np.arange(idx.shape[1])[None, :] < nnz[:, None]
            slacks = np.unique(idx[mask & (idx >= nz)] - nz)
            cols = np.where(idx < nz, idx, len(self.z[k]) + np.searchsorted(slacks, idx - nz))
            v = np.concatenate([self.z[k], self.e[slacks]])
            binding = prog.AddLinearConstraint(np.zeros((rows.size, len(v))), -np.inf * np.ones(rows.size),
                                               np.inf * np.ones(rows.size), v)
            self.row_groups.append((rows, mask, cols, len(v), binding.evaluator()))
        allz = np.concatenate(self.z)
        self.zbox = prog.AddBoundingBoxConstraint(-np.inf * np.ones(allz.size), np.inf * np.ones(allz.size),
                                                  allz).evaluator()
        self.ebox = (prog.AddBoundingBoxConstraint(np.zeros(ne), np.inf * np.ones(ne), self.e).evaluator()
                     if ne else None)
        self.prog = prog
        self.zvars = allz
        self.n_z = allz.size

    def write(self, qp: StageQp):
        st = qp.structure
        N, nx = st.N, st.nx
        for k, ev in enumerate(self.costs):
            n = len(self.z[k])
            ev.UpdateCoefficients(qp.H[k, :n, :n], qp.g[k, :n], 0.0, is_convex=True)
        if self.slack_cost is not None:
            self.slack_cost.UpdateCoefficients(np.diag(qp.h), qp.q, 0.0, is_convex=True)
        for k, ev in enumerate(self.dynamics):
            M = np.concatenate([-qp.A[k], -qp.B[k], np.eye(nx)], axis=1)
            ev.UpdateCoefficients(M, qp.c[k])
        for rows, mask, cols, width, ev in self.row_groups:
            M = np.zeros((rows.size, width))
            r, a = np.nonzero(mask)
            M[r, cols[r, a]] = qp.row_val[rows][r, a]
            ev.UpdateCoefficients(M, qp.row_lo[rows], qp.row_hi[rows])
        zlo = np.concatenate([qp.zlo[:N].ravel(), qp.zlo[N, :nx]])
        zhi = np.concatenate([qp.zhi[:N].ravel(), qp.zhi[N, :nx]])
        zlo[:nx] = zhi[:nx] = qp.s0  # s_0 is given
        self.zbox.set_bounds(zlo, zhi)
        if self.ebox is not None:
            self.ebox.set_bounds(qp.slack_lo, np.full(st.ne, np.inf))


class ClarabelQpSolver:
    """Solves a :class:`StageQp` by Clarabel through Drake (``options``: Clarabel settings by name)."""

    name = "clarabel"

    def __init__(self, options=None):
        self.solver = ClarabelSolver()
        if not self.solver.available() or not self.solver.enabled():
            raise RuntimeError("Clarabel is not available in this Drake build")
        self.options = SolverOptions()
        for k, v in dict(options or {}).items():
            self.options.SetOption(self.solver.solver_id(), k, v)
        self._programs = {}

    def reset(self):
        """Nothing to forget: every QP is solved from scratch."""

    def solve(self, qp: StageQp, warm: bool = False) -> QpResult:
        st = qp.structure
        N, nx, nz = st.N, st.nx, st.nz
        got = self._programs.get(id(st))
        if got is None or got[0] is not st:
            if len(self._programs) > 8:
                self._programs.clear()
            got = (st, _Program(st))
            self._programs[id(st)] = got
        p = got[1]
        z, e = np.zeros((N + 1, nz)), np.zeros(st.ne)
        if not qp.is_finite():
            return QpResult(FAILED, z, e, 0, qp)
        p.write(qp)
        result = self.solver.Solve(p.prog, None, self.options)
        x = result.GetSolution(p.zvars)
        z.reshape(-1)[:N * nz + nx] = x
        if st.ne:
            e[:] = result.GetSolution(p.e)
        code = result.get_solution_result()
        status = {SolutionResult.kSolutionFound: SOLVED, SolutionResult.kIterationLimit: ITERATION_LIMIT,
                  SolutionResult.kInfeasibleConstraints: INFEASIBLE}.get(code, FAILED)
        return QpResult(status, z, e, 0, qp)
