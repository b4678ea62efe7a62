"""The MPCC's nonlinear program as one Drake MathematicalProgram, built once and updated in place
(paper §4.2; Liniger et al. 2015; docs/mpcc.md, "Variables" and "Constraints"), solved by SNOPT or
IPOPT (the RTI's QP is written in stage form instead: :mod:`~metampc_drake.control.mpcc.rti_qp`).

The variables are the plan's (:class:`~.layout.PlanLayout`: its decision vector is the plan); the
measured state, θ_0, the previous input and the tire weights α are variables pinned by bounding
boxes that each solve moves.  The dynamics are one vectorized evaluator with an analytic Jacobian,
the slip bound another.
"""

from __future__ import annotations

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import MathematicalProgram

from .contouring import TrackLinearization
from .layout import PlanLayout
from .model import FeatureBicycle
from .settings import MpccSettings

__all__ = ["MpccProgram"]


def _autodiff_values(z, r, J):
    """AutoDiff values ``r`` with Jacobian ``J`` (∂r/∂z) chained to ``z``'s derivatives (skipped
    when they are the identity, as solvers pass them)."""
    n = len(z)
    d0, d1 = z[0].derivatives(), z[-1].derivatives()
    identity = (d0.size == n and d0[0] == 1.0 and np.count_nonzero(d0) == 1
                and d1[-1] == 1.0 and np.count_nonzero(d1) == 1)
    if not identity:
        grad = ExtractGradient(z)
        J = J @ grad if grad.size else np.zeros((len(r), 0))
    return InitializeAutoDiff(r, J)[:, 0]


def _set_bounds(evaluator, lb, ub):
    evaluator.UpdateLowerBound(np.atleast_1d(np.asarray(lb, dtype=float)))
    evaluator.UpdateUpperBound(np.atleast_1d(np.asarray(ub, dtype=float)))


class MpccProgram:
    """The nonlinear program of ``settings`` over ``model``.

    Public data: ``prog``; the variables ``x`` (N+1, 6), ``th``, ``u`` (N, 2), ``vs``, ``sl``,
    ``u_prev``, ``alpha``, ``slip_slack`` (N, 2; only with ``bounds.slip_max``); ``layout`` (their
    indices in the decision vector) and ``num_vars``; ``stage_costs`` and ``band_rows`` (per-stage
    evaluators); ``dynamics_binding``, ``slip_binding``; ``linearization`` (the current track data)
    and ``substeps`` (the RK4 substeps of the current preparation)."""

    def __init__(self, settings: MpccSettings, model: FeatureBicycle):
        self.settings = s = settings
        self.model = model
        self.N = N = s.horizon
        self.Ts = s.Ts
        E = model.num_features
        self.gradient_evaluations = 0  #: of the dynamics constraint since the last reset
        #: last dynamics_values(v, jacobian=True): SNOPT evaluates some points twice
        self._dyn_memo_key, self._dyn_memo_value = None, None
        self.substeps = s.substeps

        prog = MathematicalProgram()
        self.x = prog.NewContinuousVariables(N + 1, 6, "x")
        self.th = prog.NewContinuousVariables(N + 1, "theta")
        self.u = prog.NewContinuousVariables(N, 2, "u")
        self.vs = prog.NewContinuousVariables(N, "vs")
        self.sl = prog.NewContinuousVariables(N, "slack")
        self.u_prev = prog.NewContinuousVariables(2, "u_prev")
        self.alpha = prog.NewContinuousVariables(E, "alpha")
        #: slip-angle bound (rad) and its slacks ε_f,k, ε_r,k ≥ 0
        self.slip_max = s.bounds.slip_max
        #: the bound per tire (front, rear) now in effect: ``slip_max`` unless the cautious mode tightens it
        self.slip_bound = None if self.slip_max is None else np.full(2, self.slip_max)
        self.slip_slack = (prog.NewContinuousVariables(N, 2, "slip_slack") if self.slip_max is not None
                           else np.zeros((0, 2), dtype=object))
        box = lambda v: prog.AddBoundingBoxConstraint(np.zeros(len(v)), np.zeros(len(v)), v).evaluator()  # noqa: E731

        # pinned parameters (bounding boxes moved by each solve)
        self.x0_box = box(self.x[0])
        self.th0_box = box(self.th[:1])
        self.uprev_box = box(self.u_prev)
        self.alpha_box = box(self.alpha)

        self._build_dynamics_pattern()
        dyn_vars = np.concatenate([self.x.ravel(), self.u.ravel(), self.alpha])
        dyn = prog.AddConstraint(self._dynamics_constraint, np.zeros(6 * N), np.zeros(6 * N), dyn_vars, "rk4_dynamics")
        dyn.evaluator().SetGradientSparsityPattern(self._pattern)
        self.dynamics_binding = dyn
        self._add_constant_rows_and_costs(prog)
        self._add_stage_rows(prog)
        self._add_slip_bound(prog)

        self.prog = prog
        self.layout = layout = PlanLayout(N, E, self.slip_max is not None)
        self.num_vars = prog.num_vars()
        idx = lambda v: np.asarray(prog.FindDecisionVariableIndices(np.ravel(v)))  # noqa: E731
        for name, var in (("ix", self.x), ("ith", self.th), ("iu", self.u), ("ivs", self.vs), ("isl", self.sl),
                          ("iup", self.u_prev), ("ia", self.alpha)):
            if not np.array_equal(getattr(layout, name), idx(var)):
                raise AssertionError(f"the program's {name} is not the plan layout's")
        if layout.num_vars != self.num_vars:
            raise AssertionError("the program's variables are not the plan's")
        self.ix, self.ith, self.iu, self.ivs = layout.ix, layout.ith, layout.iu, layout.ivs
        self.isl, self.iup, self.ia, self.islip = layout.isl, layout.iup, layout.ia, layout.islip
        self.linearization = None  #: the TrackLinearization the program holds

    # ------------------------------------------------------------------ building blocks
    def _add_constant_rows_and_costs(self, prog):
        """The progress integrator, input/speed/slack bounds, trust region, rate bounds and the
        constant costs; also the steering and trust boxes."""
        N, w, b = self.N, self.settings.weights, self.settings.bounds
        # progress integrator θ_{k+1} = θ_k + Ts v_θ,k
        A = np.zeros((N, 2 * N + 1))
        for k in range(N):
            A[k, k], A[k, k + 1], A[k, N + 1 + k] = -1.0, 1.0, -self.Ts
        prog.AddLinearEqualityConstraint(A, np.zeros(N), np.concatenate([self.th, self.vs]))
        # bounds
        prog.AddBoundingBoxConstraint(b.T_min, b.T_max, self.u[:, 0])
        self.delta_box = prog.AddBoundingBoxConstraint(-b.delta_max * np.ones(N), b.delta_max * np.ones(N),
                                                       self.u[:, 1]).evaluator()
        prog.AddBoundingBoxConstraint(0.0, b.v_max, self.vs)
        prog.AddBoundingBoxConstraint(b.v_min, b.v_max, self.x[1:, 3])
        prog.AddBoundingBoxConstraint(0.0, np.inf, self.sl)
        # trust region of the track linearization: |θ_k − θ̄_k| ≤ trust_region (k = 1..N)
        self.th_box = prog.AddBoundingBoxConstraint(-np.inf * np.ones(N), np.inf * np.ones(N), self.th[1:]).evaluator()
        # rate bounds on [u_prev, u_0, ..., u_{N-1}]
        D = np.zeros((2 * N, 2 * (N + 1)))
        for k in range(N):
            for j in range(2):
                D[2 * k + j, 2 * (k + 1) + j] = 1.0
                D[2 * k + j, 2 * k + j] = -1.0
        rate_max = np.tile([b.dT_max * self.Ts, b.ddelta_max * self.Ts], N)
        useq = np.concatenate([self.u_prev, self.u.ravel()])
        prog.AddLinearConstraint(D, -rate_max, rate_max, useq)
        # constant costs: inputs, rates, progress, slack
        R = np.tile([w.r_T, w.r_delta], N)
        Rd = np.tile([w.r_dT, w.r_ddelta], N)
        Qu = 2.0 * (np.diag(np.r_[0.0, 0.0, R]) + D.T @ np.diag(Rd) @ D)
        prog.AddQuadraticCost(Qu, np.zeros(len(useq)), useq, is_convex=True)
        Dv = np.diff(np.eye(N), axis=0)
        Qv = 2.0 * (w.r_vs * np.eye(N) + w.r_dvs * Dv.T @ Dv)
        prog.AddQuadraticCost(Qv, -w.q_v * self.Ts * np.ones(N), self.vs, is_convex=True)
        prog.AddQuadraticCost(2.0 * w.slack_l2 * np.eye(N), w.slack_l1 * np.ones(N), self.sl, is_convex=True)

    def _add_stage_rows(self, prog):
        """The per-stage contouring/lag costs and band rows, their data replaced each solve."""
        N = self.N
        self.stage_costs, self.band_rows = [], []
        for k in range(1, N + 1):
            v = np.array([self.x[k, 0], self.x[k, 1], self.th[k]])
            self.stage_costs.append(prog.AddQuadraticCost(np.eye(3), np.zeros(3), v,
                                                          is_convex=True).evaluator())
            vc = np.array([self.x[k, 0], self.x[k, 1], self.sl[k - 1]])
            self.band_rows.append(prog.AddLinearConstraint(
                np.array([[1.0, 0.0, -1.0], [1.0, 0.0, 1.0]]), [-np.inf, -1.0], [1.0, np.inf],
                vc).evaluator())

    def _add_slip_bound(self, prog):
        """The soft slip-angle bound ``|s_k| ≤ s_max + ε_k`` (front and rear, k = 0..N−1) with
        ``ε ≥ 0`` at ρ_1 ε + ρ_2 ε²: the slacks' box and cost, and one nonlinear evaluator with
        analytic Jacobian."""
        self.slip_binding = None
        if self.slip_max is None:
            return
        N, w = self.N, self.settings.weights
        eps = self.slip_slack.ravel()
        prog.AddBoundingBoxConstraint(0.0, np.inf, eps)
        prog.AddQuadraticCost(2.0 * w.slack_l2 * np.eye(2 * N), w.slack_l1 * np.ones(2 * N), eps, is_convex=True)
        lb, ub = self._slip_row_bounds(self.slip_bound)
        v = np.concatenate([self.x[:N].ravel(), self.u.ravel(), eps])
        self.slip_binding = prog.AddConstraint(self._slip_constraint, lb, ub, v, "slip_bound")
        pattern, rows_idx, cols_idx = [], [], []
        for k in range(N):
            for t in range(2):
                cols = list(range(6 * k, 6 * k + 6)) + [6 * N + 2 * k, 6 * N + 2 * k + 1]
                for j in range(2):
                    rows_idx += [4 * k + 2 * t + j] * 8
                    cols_idx += cols
                    pattern += [(4 * k + 2 * t + j, c) for c in cols + [8 * N + 2 * k + t]]
        self._slip_rows_idx, self._slip_cols_idx = np.array(rows_idx), np.array(cols_idx)
        self.slip_binding.evaluator().SetGradientSparsityPattern(pattern)

    def _slip_row_bounds(self, bound):
        """(lb, ub) of the 4N rows [s_f − ε_f, s_f + ε_f, s_r − ε_r, s_r + ε_r] per stage."""
        inf = np.inf
        return (np.tile([-inf, -bound[0], -inf, -bound[1]], self.N),
                np.tile([bound[0], inf, bound[1], inf], self.N))

    def set_slip_bound(self, bound):
        """The slip bound per tire (2,) (rad) from the next solve on."""
        bound = np.asarray(bound, dtype=float)
        if self.slip_bound is None or (bound.shape == self.slip_bound.shape and bool((bound == self.slip_bound).all())):
            return
        self.slip_bound = bound.copy()
        lb, ub = self._slip_row_bounds(bound)
        _set_bounds(self.slip_binding.evaluator(), lb, ub)

    def _slip_constraint(self, v):
        N = self.N
        autodiff = v.dtype == object
        vals = np.asarray(ExtractValue(v).ravel() if autodiff else v, dtype=float)
        X = vals[:6 * N].reshape(N, 6)
        U = vals[6 * N:8 * N].reshape(N, 2)
        eps = vals[8 * N:].reshape(N, 2)
        s, J = self.model.slip_angles(X, U, jacobian=True) if autodiff else (self.model.slip_angles(X, U), None)
        r = np.stack([s - eps, s + eps], axis=2).ravel()  # per k: f−, f+, r−, r+
        if not autodiff:
            return r
        G = np.zeros((4 * N, 10 * N))
        # rows 4k + 2t + j: ∂/∂[x_k, u_k] = J[k, t] (both j), ∂/∂ε_t,k = ∓1
        G[self._slip_rows_idx, self._slip_cols_idx] = np.repeat(J, 2, axis=1).ravel()
        G[np.arange(4 * N), 8 * N + np.repeat(np.arange(2 * N), 2)] = np.tile([-1.0, 1.0], 2 * N)
        return _autodiff_values(v, r, G)

    def _build_dynamics_pattern(self):
        N, E = self.N, self.model.num_features
        nxv = 6 * (N + 1)
        rows, cols = [], []
        for k in range(N):
            for i in range(6):
                r = 6 * k + i
                rows.append(r)  # +I on x_{k+1}
                cols.append(6 * (k + 1) + i)
                for j in range(6):  # x_k block
                    rows.append(r)
                    cols.append(6 * k + j)
                for j in range(2):  # u_k block
                    rows.append(r)
                    cols.append(nxv + 2 * k + j)
                for j in range(E):  # α block
                    rows.append(r)
                    cols.append(nxv + 2 * N + j)
        self._jrows = np.array(rows)
        self._jcols = np.array(cols)
        self._pattern = list(zip(rows, cols))
        self._nv_dyn = nxv + 2 * N + E

    # ------------------------------------------------------------------ in-place updates
    def pin(self, z, x0, theta0, u_prev, alpha):
        """Pin x_0, θ_0, u_prev and α, in the program and in the plan ``z`` (in place)."""
        z[self.ix[:6]] = x0
        z[self.ia] = alpha
        z[self.iup] = u_prev
        _set_bounds(self.x0_box, x0, x0)
        _set_bounds(self.th0_box, theta0, theta0)
        _set_bounds(self.uprev_box, u_prev, u_prev)
        _set_bounds(self.alpha_box, alpha, alpha)

    def set_steer_limit(self, lim):
        _set_bounds(self.delta_box, -lim, lim)

    def set_linearization(self, lin: TrackLinearization):
        """The contouring/lag costs and band rows of ``lin``, and the trust region about its θ̄."""
        self.linearization = lin
        for k in range(self.N):
            self.stage_costs[k].UpdateCoefficients(lin.Q[k], lin.b[k], lin.c[k], is_convex=True)
            self.band_rows[k].UpdateCoefficients(lin.A[k], lin.lb[k], lin.ub[k])
        tb = lin.theta_bar[1:]
        tr = self.settings.trust_region
        _set_bounds(self.th_box, tb - tr, tb + tr)

    def prepare(self, z, prep) -> None:
        """Prepare the program for a solve from the plan ``z`` with ``prep`` (a
        :class:`~metampc_drake.control.mpcc.guesses.Preparation`): the pinned parameters (also
        written into ``z``), the steering limits, the RK4 substeps, the track linearization."""
        self.pin(z, prep.x0, prep.theta0, prep.u_prev, prep.alpha)
        self.set_steer_limit(prep.steer_limit)
        self.substeps = prep.substeps
        if prep.slip_bound is not None:
            self.set_slip_bound(prep.slip_bound)
        self.set_linearization(prep.linearization)

    # ------------------------------------------------------------------ dynamics evaluator
    def dynamics_values(self, v, jacobian):
        """The dynamics residual at the evaluator's variables ``v`` = [x, u, α] and, with
        ``jacobian``, the dense Jacobian (a one-point memo)."""
        key = (v.tobytes(), self.substeps)
        if key == self._dyn_memo_key:
            r, J = self._dyn_memo_value
            return (r, J) if jacobian else r
        N, M = self.N, self.substeps
        X = v[:6 * (N + 1)].reshape(N + 1, 6)
        U = v[6 * (N + 1):6 * (N + 1) + 2 * N].reshape(N, 2)
        a = v[6 * (N + 1) + 2 * N:]
        if not jacobian:
            return (X[1:] - self.model.discrete(X[:-1].T, U.T, a, M).T).ravel()
        xn, S = self.model.discrete(X[:-1].T, U.T, a, M, jacobian=True)
        r = (X[1:] - xn.T).ravel()
        vals = np.concatenate([np.ones((N, 6, 1)), -S], axis=2).ravel()
        J = np.zeros((6 * N, self._nv_dyn))
        J[self._jrows, self._jcols] = vals
        r.flags.writeable = J.flags.writeable = False
        self._dyn_memo_key, self._dyn_memo_value = key, (r, J)
        return r, J

    def clear_memo(self):
        """Drop the memo of :meth:`dynamics_values`."""
        self._dyn_memo_key, self._dyn_memo_value = None, None

    def _dynamics_constraint(self, z):
        if z.dtype != object:
            return self.dynamics_values(np.asarray(z, dtype=float), False)
        self.gradient_evaluations += 1
        r, J = self.dynamics_values(ExtractValue(z).ravel(), True)
        return _autodiff_values(z, r, J)

    # ------------------------------------------------------------------ plans
    def states_of(self, z) -> np.ndarray:
        return self.layout.states_of(z)

    def inputs_of(self, z) -> np.ndarray:
        return self.layout.inputs_of(z)

    def theta_of(self, z) -> np.ndarray:
        return self.layout.theta_of(z)

    def dynamics_residual(self, z) -> np.ndarray:
        """``x_{k+1} − RK4(x_k, u_k, α)`` (N, 6) of a decision vector ``z``."""
        z = np.asarray(z, dtype=float)
        X = z[self.ix].reshape(self.N + 1, 6)
        U = z[self.iu].reshape(self.N, 2)
        return X[1:] - self.model.discrete(X[:-1].T, U.T, z[self.ia], self.substeps).T

    def is_feasible(self, z, tol=None) -> bool:
        """All constraints of the program hold at ``z`` within ``tol`` (default ``feasibility_tol``)."""
        tol = self.settings.feasibility_tol if tol is None else tol
        return bool(self.prog.CheckSatisfied(self.prog.GetAllConstraints(), np.asarray(z, dtype=float), tol))

    def cost(self, z) -> float:
        """Total cost of the decision vector ``z`` (the current linearization)."""
        return float(np.sum(self.prog.EvalBindings(self.prog.GetAllCosts(), np.asarray(z, dtype=float))))
