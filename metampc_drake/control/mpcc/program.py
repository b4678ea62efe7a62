"""The MPCC as one Drake MathematicalProgram, built once and updated in place (paper §4.2;
Liniger et al. 2015; docs/mpcc.md, "Variables" and "Constraints").

Per stage the state, progress, input, virtual speed and track slack are variables; the measured
state, θ_0, the previous input and the tire weights α are variables pinned by bounding boxes that
each solve moves.  The dynamics are one vectorized evaluator with an analytic Jacobian (the NLP) or
their linearization, one linear equality per stage (the RTI QP, ``linearized=True``), which may be
written in the deviation variables Δ = z − z̄ (:meth:`MpccProgram.write_deviation`).  The index maps
``ix, ith, iu, ivs, isl, iup, ia`` locate each variable group in a plan z.
"""

from __future__ import annotations

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import BoundingBoxConstraint, LinearEqualityConstraint, MathematicalProgram

from ...models import compiled_kernels
from ...models.race_car import SLIP_JACOBIAN_SUPPORT, slip_angle_jacobians
from .contouring import TrackLinearization
from .model import FeatureBicycle
from .settings import MpccSettings

__all__ = ["LinearRows", "QuadraticTerm", "MpccProgram"]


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


def _filled(v, shape) -> np.ndarray:
    """A new float array of ``shape`` from ``v`` (an array of that shape, or one to broadcast)."""
    a = np.asarray(v, dtype=float)
    if a.shape == shape:
        return a.copy()
    if a.ndim == 0:  # a scalar (np.broadcast_to costs ~10x more)
        out = np.empty(shape)
        out.fill(a)
        return out
    return np.broadcast_to(a, shape).copy()


class LinearRows:
    """A linear binding ``lb ≤ A v ≤ ub`` (bounding box, equality or inequality) with its bounds
    kept in the plan's variables; :meth:`write` puts them into the program as they are, or shifted
    to the deviation variables ``Δ = z − z̄`` (``lb − A z̄_v ≤ A Δ_v ≤ ub − A z̄_v``)."""

    def __init__(self, binding, prog):
        self.binding = binding
        self.ev = binding.evaluator()
        self.A = np.asarray(self.ev.GetDenseA())
        self.box = isinstance(self.ev, BoundingBoxConstraint)
        self.equality = isinstance(self.ev, LinearEqualityConstraint)
        self.lb, self.ub = np.array(self.ev.lower_bound()), np.array(self.ev.upper_bound())
        self.idx = np.asarray(prog.FindDecisionVariableIndices(binding.variables()))
        self.varying = False  #: A is replaced by set_rows (a linearization), not only the bounds

    def set_rows(self, A, lb, ub):
        """New coefficients and bounds (plan variables), e.g. of a linearization."""
        self.A = np.asarray(A, dtype=float)
        self.varying = True
        self.set(lb, ub)

    def set(self, lb, ub):
        self.lb = _filled(lb, self.lb.shape)
        self.ub = _filled(ub, self.ub.shape)

    def bounds_about(self, zbar=None):
        """(lb, ub) in the plan's variables, or shifted to Δ = z − z̄ about ``zbar``."""
        lb, ub = self.lb, self.ub
        if zbar is not None:
            v = zbar[self.idx]
            shift = v if self.box else self.A @ v
            lb, ub = lb - shift, ub - shift
        return lb, ub

    def write(self, zbar=None):
        lb, ub = self.bounds_about(zbar)
        if self.equality:
            self.ev.UpdateCoefficients(self.A, lb)
        elif self.varying:
            self.ev.UpdateCoefficients(self.A, lb, ub)
        else:
            self.ev.UpdateLowerBound(lb)
            self.ev.UpdateUpperBound(ub)


class QuadraticTerm:
    """A constant quadratic cost ``½ vᵀQv + bᵀv + c``; :meth:`write` shifts it to ``Δ = z − z̄``:
    ``½ ΔᵀQΔ + (b + Q z̄)ᵀΔ + (c + bᵀz̄ + ½ z̄ᵀQz̄)`` (the same value at ``z = z̄ + Δ``)."""

    def __init__(self, binding, prog):
        self.binding = binding
        self.ev = binding.evaluator()
        self.Q, self.b, self.c = np.array(self.ev.Q()), np.array(self.ev.b()), float(self.ev.c())
        self.idx = np.asarray(prog.FindDecisionVariableIndices(binding.variables()))

    def linear_about(self, zbar=None):
        """(b, c) in the plan's variables, or re-expanded about ``zbar`` (class docstring)."""
        b, c = self.b, self.c
        if zbar is not None:
            v = zbar[self.idx]
            Qv = self.Q @ v
            b, c = b + Qv, c + float(v @ (self.b + 0.5 * Qv))
        return b, c

    def write(self, zbar=None):
        b, c = self.linear_about(zbar)
        self.ev.UpdateCoefficients(self.Q, b, c, is_convex=True)


class MpccProgram:
    """The program of ``settings`` over ``model``: the NLP (``linearized=False``) or the RTI QP.

    Public data: ``prog``; the variables ``x`` (N+1, 6), ``th``, ``u`` (N, 2), ``vs``, ``sl``,
    ``u_prev``, ``alpha``, ``slip_slack`` (N, 2; only with ``bounds.slip_max``); their index maps
    (``islip`` for the slip slacks, empty without the bound); ``num_vars`` and ``num_core_vars``
    (the variables both forms share: a plan of either is a warm start of the other);
    ``stage_costs`` and ``band_rows`` (per-stage evaluators); ``slip_binding`` (NLP) and
    ``slip_rows`` (RTI, per stage) of the slip bound; ``dynamics_binding`` (NLP); ``linearization`` (the current track
    data), ``dynamics_rows`` ((A, b) of the linearized dynamics in the plan's variables, RTI)."""

    def __init__(self, settings: MpccSettings, model: FeatureBicycle, linearized: bool):
        self.settings = s = settings
        self.model = model
        self.linearized = bool(linearized)
        #: the QP written in the deviation variables Δ = z − z̄ (docs/mpcc.md, "RTI QP variables")
        self.deviation = self.linearized and s.rti.deviation
        self.N = N = s.horizon
        self.Ts = s.Ts
        E = model.num_features
        self.gradient_evaluations = 0  #: of the dynamics constraint since the last reset
        #: last dynamics_values(v, jacobian=True): SNOPT evaluates some points twice
        self._dyn_memo_key, self._dyn_memo_value = None, None
        self.step_u = np.asarray(s.rti.step_u, dtype=float)  #: ``|ΔT|, |Δδ|`` per RTI step
        self.step_x = np.asarray(s.rti.step_x, dtype=float)  #: ``|Δv_x|, |Δv_y|, |Δω|``
        self._step_u_stages, self._step_x_stages = np.tile(self.step_u, N), np.tile(self.step_x, N)

        prog = MathematicalProgram()
        self.x = prog.NewContinuousVariables(N + 1, 6, "x")
        self.th = prog.NewContinuousVariables(N + 1, "theta")
        self.u = prog.NewContinuousVariables(N, 2, "u")
        self.vs = prog.NewContinuousVariables(N, "vs")
        self.sl = prog.NewContinuousVariables(N, "slack")
        self.u_prev = prog.NewContinuousVariables(2, "u_prev")
        self.alpha = prog.NewContinuousVariables(E, "alpha")
        #: slip-angle bound (rad) and its slacks ε_f,k, ε_r,k ≥ 0 (shared by the NLP and the QP)
        self.slip_max = s.bounds.slip_max
        #: the bound per tire (front, rear) now in effect: ``slip_max`` unless the cautious mode tightens it
        self.slip_bound = None if self.slip_max is None else np.full(2, self.slip_max)
        self.slip_slack = (prog.NewContinuousVariables(N, 2, "slip_slack") if self.slip_max is not None
                           else np.zeros((0, 2), dtype=object))
        rows = lambda binding: LinearRows(binding, prog)  # noqa: E731

        # pinned parameters (bounding boxes moved by each solve)
        self.x0_box = rows(prog.AddBoundingBoxConstraint(np.zeros(6), np.zeros(6), self.x[0]))
        self.th0_box = rows(prog.AddBoundingBoxConstraint(0.0, 0.0, self.th[0]))
        self.uprev_box = rows(prog.AddBoundingBoxConstraint(np.zeros(2), np.zeros(2), self.u_prev))
        self.alpha_box = rows(prog.AddBoundingBoxConstraint(np.zeros(E), np.zeros(E), self.alpha))

        self._add_dynamics(prog)
        static = self._add_constant_rows_and_costs(prog)  #: bindings whose data never change
        self._add_stage_rows(prog)
        self.slip_rows = self._add_slip_bound(prog)

        self.prog = prog
        self.num_vars = prog.num_vars()
        idx = lambda v: np.asarray(prog.FindDecisionVariableIndices(np.ravel(v)))  # noqa: E731
        self.ix, self.ith, self.iu = idx(self.x), idx(self.th), idx(self.u)
        self.ivs, self.isl, self.iup, self.ia = idx(self.vs), idx(self.sl), idx(self.u_prev), idx(self.alpha)
        self.islip = idx(self.slip_slack) if self.slip_slack.size else np.zeros(0, dtype=int)
        #: RTI: (A (N, 4, 10), lb, ub (N, 4)) of the slip rows, as written into ``slip_rows``
        self.slip_data = None
        #: RTI: write the slip rows into their MathematicalProgram bindings too (False when the QP
        #: is solved from ``slip_data`` alone, the PIQP backend)
        self.mirror_slip_rows = True
        self._slip_idx = (np.stack([r.idx for r in self.slip_rows]) if self.slip_rows
                          else np.zeros((0, 10), dtype=int))

        # every binding's data in the plan's variables, for the deviation form of the RTI QP
        self._rows = [self.x0_box, self.th0_box, self.uprev_box, self.alpha_box, self.delta_box,
                      self.th_box] + [r for r in static if isinstance(r, LinearRows)]
        self._quadratics = [q for q in static if isinstance(q, QuadraticTerm)]
        if self.slip_max is not None:
            self._rows.append(self._slip_box)
            self._quadratics.append(self._slip_cost)
        if self.linearized:
            self._rows += [self.u_step_box, self.x_step_box] + self._step_slack_boxes + self.slip_rows
            self._quadratics += self._step_costs
        self._stage_idx = np.stack([idx([self.x[k, 0], self.x[k, 1], self.th[k]]) for k in range(1, N + 1)])
        self._track_idx = np.stack([idx([self.x[k, 0], self.x[k, 1], self.sl[k - 1]]) for k in range(1, N + 1)])
        self._dyn_idx = np.stack([idx(np.concatenate([self.x[k], self.u[k], self.x[k + 1]])) for k in range(N)])
        self.linearization = None  #: the TrackLinearization the program holds
        self.steer_limit = None  #: the ``|δ_k|`` bounds the program holds
        #: the band's distance from each edge: the settings' (a float) or per stage k = 1..N (cautious mode)
        self.band_margin = s.band_margin

    # ------------------------------------------------------------------ the QP's parts
    @property
    def linear_rows(self) -> list:
        """Every linear binding's :class:`LinearRows` but the per-stage band and dynamics rows (RTI)."""
        return self._rows

    @property
    def quadratic_terms(self) -> list:
        """Every constant-Hessian :class:`QuadraticTerm` (the per-stage contouring/lag costs apart)."""
        return self._quadratics

    @property
    def stage_index(self) -> np.ndarray:
        """(N, 3) indices of [X_k, Y_k, θ_k], k = 1..N: the contouring/lag costs' variables."""
        return self._stage_idx

    @property
    def track_index(self) -> np.ndarray:
        """(N, 3) indices of [X_k, Y_k, slack_{k−1}], k = 1..N: the band rows' variables."""
        return self._track_idx

    @property
    def slip_index(self) -> np.ndarray:
        """(N, 10) indices of [x_k, u_k, ε_f,k, ε_r,k], k = 0..N−1: the RTI slip rows' variables
        (no rows without the bound)."""
        return self._slip_idx

    @property
    def slip_row_support(self) -> np.ndarray:
        """(4, 10) which entries of a stage's slip rows over :attr:`slip_index` can be nonzero (the
        slip Jacobians' support and each row's own slack); the others are zero in every QP."""
        mask = np.zeros((4, 10), dtype=bool)
        for t, cols in enumerate(SLIP_JACOBIAN_SUPPORT):
            mask[2 * t:2 * t + 2, list(cols)] = True
            mask[2 * t:2 * t + 2, 8 + t] = True
        return mask

    @property
    def dynamics_index(self) -> np.ndarray:
        """(N, 14) indices of [x_k, u_k, x_{k+1}], k = 0..N−1: the linearized dynamics' variables."""
        return self._dyn_idx

    # ------------------------------------------------------------------ building blocks
    def _add_dynamics(self, prog):
        """The dynamics: one vectorized evaluator with analytic Jacobian (NLP), or its
        linearization, one 6-row linear equality per stage updated in place (RTI), with the
        RTI's soft step bounds."""
        N = self.N
        self.num_core_vars = prog.num_vars()  #: the variables the NLP and RTI programs share
        self._build_dynamics_pattern()
        self.dynamics_binding = None
        self.dynamics_rows = None  #: (A, b) of the linearized dynamics (plan variables), RTI
        self._dynamics_A0 = np.zeros((N, 6, 14))  #: their A with the x_{k+1} block (I) in place
        self._dynamics_A0[:, :, 8:] = np.eye(6)
        self._dyn_lin = []
        self._step_slack_boxes, self._step_costs = [], []
        if self.linearized:
            # step bounds of the RTI iterations, moved with the iterate, soft: |v − v̄| ≤ Δ + ε,
            # ε ≥ 0 at the track slack's exact-penalty weights
            self.u_step_box = self._add_soft_box(prog, self.u.ravel(), "u_step_slack")
            self.x_step_box = self._add_soft_box(prog, self.x[1:, 3:].ravel(), "x_step_slack")
            # rows over [x_k, u_k, x_{k+1}] only: α is pinned, so its column S_α(α − ᾱ) is 0
            A0 = np.zeros((6, 14))
            A0[:, 8:14] = np.eye(6)
            for k in range(N):
                v = np.concatenate([self.x[k], self.u[k], self.x[k + 1]])
                self._dyn_lin.append(prog.AddLinearEqualityConstraint(A0, np.zeros(6), v).evaluator())
        else:
            dyn_vars = np.concatenate([self.x.ravel(), self.u.ravel(), self.alpha])
            dyn = prog.AddConstraint(self._dynamics_constraint, np.zeros(6 * N), np.zeros(6 * N),
                                     dyn_vars, "rk4_dynamics")
            dyn.evaluator().SetGradientSparsityPattern(self._pattern)
            self.dynamics_binding = dyn

    def _add_constant_rows_and_costs(self, prog):
        """The progress integrator, input/speed/slack bounds, trust region, rate bounds and the
        constant costs (written shifted in deviation form); also the steering and trust boxes."""
        N, w, b = self.N, self.settings.weights, self.settings.bounds
        rows = lambda binding: LinearRows(binding, prog)  # noqa: E731
        quadratic = lambda binding: QuadraticTerm(binding, prog)  # noqa: E731
        # progress integrator θ_{k+1} = θ_k + Ts v_θ,k
        A = np.zeros((N, 2 * N + 1))
        for k in range(N):
            A[k, k], A[k, k + 1], A[k, N + 1 + k] = -1.0, 1.0, -self.Ts
        static = []
        static.append(rows(prog.AddLinearEqualityConstraint(A, np.zeros(N), np.concatenate([self.th, self.vs]))))

        # bounds
        static.append(rows(prog.AddBoundingBoxConstraint(b.T_min, b.T_max, self.u[:, 0])))
        self.delta_box = rows(prog.AddBoundingBoxConstraint(-b.delta_max * np.ones(N),
                                                            b.delta_max * np.ones(N), self.u[:, 1]))
        static.append(rows(prog.AddBoundingBoxConstraint(0.0, b.v_max, self.vs)))
        static.append(rows(prog.AddBoundingBoxConstraint(b.vx_min, b.v_max, self.x[1:, 3])))
        static.append(rows(prog.AddBoundingBoxConstraint(0.0, np.inf, self.sl)))
        # trust region of the track linearization: |θ_k − θ̄_k| ≤ trust_region (k = 1..N)
        self.th_box = rows(prog.AddBoundingBoxConstraint(-np.inf * np.ones(N), np.inf * np.ones(N),
                                                         self.th[1:]))
        # rate bounds on [u_prev, u_0, ..., u_{N-1}]
        D = np.zeros((2 * N, 2 * (N + 1)))
        for k in range(N):
            for j in range(2):
                D[2 * k + j, 2 * (k + 1) + j] = 1.0
                D[2 * k + j, 2 * k + j] = -1.0
        rate_max = np.tile([b.dT_max * self.Ts, b.ddelta_max * self.Ts], N)
        useq = np.concatenate([self.u_prev, self.u.ravel()])
        static.append(rows(prog.AddLinearConstraint(D, -rate_max, rate_max, useq)))

        # constant costs: inputs, rates, progress, slack
        R = np.tile([w.r_T, w.r_delta], N)
        Rd = np.tile([w.r_dT, w.r_ddelta], N)
        Qu = 2.0 * (np.diag(np.r_[0.0, 0.0, R]) + D.T @ np.diag(Rd) @ D)
        static.append(quadratic(prog.AddQuadraticCost(Qu, np.zeros(len(useq)), useq, is_convex=True)))
        Dv = np.diff(np.eye(N), axis=0)
        Qv = 2.0 * (w.r_vs * np.eye(N) + w.r_dvs * Dv.T @ Dv)
        static.append(quadratic(prog.AddQuadraticCost(Qv, -w.q_v * self.Ts * np.ones(N), self.vs,
                                                      is_convex=True)))
        static.append(quadratic(prog.AddQuadraticCost(2.0 * w.slack_l2 * np.eye(N), w.slack_l1 * np.ones(N),
                                                      self.sl, is_convex=True)))
        return static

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
        ``ε ≥ 0`` at ρ_1 ε + ρ_2 ε²: the slacks' box and cost, and the rows: one nonlinear
        evaluator with analytic Jacobian (NLP), or per stage the linearization
        ``s̄_k + J_k ([x_k, u_k] − [x̄_k, ū_k])`` written by :meth:`linearize_dynamics` (RTI).
        Returns the RTI's per-stage rows (empty for the NLP or without the bound)."""
        if self.slip_max is None:
            self.slip_binding = None
            return []
        N, w = self.N, self.settings.weights
        eps = self.slip_slack.ravel()
        self._slip_box = LinearRows(prog.AddBoundingBoxConstraint(0.0, np.inf, eps), prog)
        self._slip_cost = QuadraticTerm(prog.AddQuadraticCost(2.0 * w.slack_l2 * np.eye(2 * N),
                                                              w.slack_l1 * np.ones(2 * N), eps, is_convex=True), prog)
        lb, ub = self._slip_row_bounds(self.slip_bound)
        self.slip_binding = None
        if not self.linearized:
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
            return []
        self._slip_A_slacks = np.zeros((N, 4, 10))  # the rows' slack columns (the rest: the linearization)
        self._slip_A_slacks[:, [0, 1, 2, 3], [8, 8, 9, 9]] = [-1.0, 1.0, -1.0, 1.0]
        rows = []
        for k in range(N):  # rows [s_f − ε_f, s_f + ε_f, s_r − ε_r, s_r + ε_r] over [x_k, u_k, ε_k]
            v = np.concatenate([self.x[k], self.u[k], self.slip_slack[k]])
            rows.append(LinearRows(prog.AddLinearConstraint(np.zeros((4, 10)), lb[:4], ub[:4], v), prog))
        return rows

    def slip_values(self, X, U, jacobian=False):
        """The slip angles (N, 2) [front, rear] of stages k = 0..N−1 of states ``X`` (≥ N, 6) and
        inputs ``U`` (N, 2) under the model's clamp; with ``jacobian`` also ∂/∂[x_k, u_k] (N, 2, 8)."""
        N = self.N
        kernels = compiled_kernels()
        if kernels is not None and self.model.vx_min is not None:  # the same floats, one compiled pass
            X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
            s, J = kernels.slip_jacobians(X[:N], U, self.model.params.lf, self.model.params.lr,
                                          float(self.model.vx_min))
            return (s, J) if jacobian else s
        sf, sr, Jf, Jr = slip_angle_jacobians(np.asarray(X)[:N].T, np.asarray(U).T, self.model.params,
                                              self.model.vx_min)
        s = np.stack([sf, sr], axis=1)
        return (s, np.stack([Jf, Jr], axis=1)) if jacobian else s

    def _slip_rows_about(self, X, U):
        """The RTI's linearized slip rows about stages (X, U), in the plan's variables."""
        N = self.N
        s, J = self.slip_values(X, U, jacobian=True)
        Jz = np.einsum("kti,ki->kt", J, np.concatenate([np.asarray(X)[:N], U], axis=1))
        c = Jz - s  # J v − (J v̄ − s̄) is the linearized slip
        kernels = compiled_kernels()
        if kernels is not None:
            A, lb, ub = np.empty((N, 4, 10)), np.empty((N, 4)), np.empty((N, 4))
            kernels.slip_rows(J, c, self.slip_bound, self._slip_A_slacks, A, lb, ub)
        else:
            A = self._slip_A_slacks.copy()  # rows per stage: [s_f − ε_f, s_f + ε_f, s_r − ε_r, s_r + ε_r]
            A[:, :, :8] = J.repeat(2, axis=1)
            lb, ub = np.full((N, 4), -np.inf), np.full((N, 4), np.inf)
            ub[:, 0::2] = self.slip_bound + c
            lb[:, 1::2] = -self.slip_bound + c
        self.slip_data = (A, lb, ub)
        if not self.mirror_slip_rows:
            return
        for k, rows in enumerate(self.slip_rows):
            rows.set_rows(A[k], lb[k], ub[k])
            if not self.deviation:
                rows.write()

    def _slip_row_bounds(self, bound):
        """(lb, ub) of the 4N rows [s_f − ε_f, s_f + ε_f, s_r − ε_r, s_r + ε_r] per stage."""
        inf = np.inf
        return (np.tile([-inf, -bound[0], -inf, -bound[1]], self.N),
                np.tile([bound[0], inf, bound[1], inf], self.N))

    def set_slip_bound(self, bound):
        """The slip bound per tire (2,) (rad) from the next solve on (RTI: the next linearization)."""
        bound = np.asarray(bound, dtype=float)
        if self.slip_bound is None or (bound.shape == self.slip_bound.shape and bool((bound == self.slip_bound).all())):
            return
        self.slip_bound = bound.copy()
        if self.slip_binding is not None:
            lb, ub = self._slip_row_bounds(bound)
            ev = self.slip_binding.evaluator()
            ev.UpdateLowerBound(lb)
            ev.UpdateUpperBound(ub)

    def _slip_constraint(self, v):
        N = self.N
        autodiff = v.dtype == object
        vals = np.asarray(ExtractValue(v).ravel() if autodiff else v, dtype=float)
        X = vals[:6 * N].reshape(N, 6)
        U = vals[6 * N:8 * N].reshape(N, 2)
        eps = vals[8 * N:].reshape(N, 2)
        s, J = self.slip_values(X, U, jacobian=True) if autodiff else (self.slip_values(X, U), None)
        r = np.stack([s - eps, s + eps], axis=2).ravel()  # per k: f−, f+, r−, r+
        if not autodiff:
            return r
        G = np.zeros((4 * N, 10 * N))
        # rows 4k + 2t + j: ∂/∂[x_k, u_k] = J[k, t] (both j), ∂/∂ε_t,k = ∓1
        G[self._slip_rows_idx, self._slip_cols_idx] = np.repeat(J, 2, axis=1).ravel()
        G[np.arange(4 * N), 8 * N + np.repeat(np.arange(2 * N), 2)] = np.tile([-1.0, 1.0], 2 * N)
        return _autodiff_values(v, r, G)

    def _add_soft_box(self, prog, v, name):
        """Rows ``[v − ε ≤ ub; v + ε ≥ lb]`` with slack ``ε ≥ 0`` costing ρ_1 ε + ρ_2 ε²; bounds
        set by :meth:`set_soft_box`."""
        n = len(v)
        eps = prog.NewContinuousVariables(n, name)
        eye = np.eye(n)
        rows = LinearRows(prog.AddLinearConstraint(np.block([[eye, -eye], [eye, eye]]), -np.inf * np.ones(2 * n),
                                                   np.inf * np.ones(2 * n), np.concatenate([v, eps])), prog)
        # soft: ε ≥ 0; hard: ε ∈ [0, 0] until a QP comes back infeasible
        self._step_slack_boxes.append(LinearRows(prog.AddBoundingBoxConstraint(
            0.0, np.inf if self.settings.rti.soft_steps else 0.0, eps), prog))
        w = self.settings.weights
        self._step_costs.append(QuadraticTerm(prog.AddQuadraticCost(2.0 * w.slack_l2 * eye, w.slack_l1 * np.ones(n),
                                                                    eps, is_convex=True), prog))
        return rows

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
    def set(self, rows: LinearRows, lb, ub):
        """New bounds (plan variables) of ``rows``; in deviation form they reach the program at
        the next :meth:`write_deviation`."""
        rows.set(lb, ub)
        if not self.deviation:
            rows.write()

    def set_soft_box(self, rows: LinearRows, centre, half_width):
        n = len(centre)
        lb, ub = np.empty(2 * n), np.empty(2 * n)
        lb[:n], lb[n:] = -np.inf, centre - half_width
        ub[:n], ub[n:] = centre + half_width, np.inf
        rows.lb, rows.ub = lb, ub  # new arrays of the rows' shapes: no copy needed
        if not self.deviation:
            rows.write()

    def soften_step_boxes(self, soft: bool):
        """The RTI step bounds soft (slack ε ≥ 0) or hard (ε = 0)."""
        for box in self._step_slack_boxes:
            self.set(box, 0.0, np.inf if soft else 0.0)

    def pin(self, z, x0, theta0, u_prev, alpha):
        """Pin x_0, θ_0, u_prev and α, in the program and in the plan ``z`` (in place)."""
        z[self.ix[:6]] = x0
        z[self.ia] = alpha
        z[self.iup] = u_prev
        self.set(self.x0_box, x0, x0)
        self.set(self.th0_box, theta0, theta0)
        self.set(self.uprev_box, u_prev, u_prev)
        self.set(self.alpha_box, alpha, alpha)

    def set_steer_limit(self, lim):
        self.steer_limit = lim
        self.set(self.delta_box, -lim, lim)

    def set_linearization(self, lin: TrackLinearization):
        """The contouring/lag costs and band rows of ``lin``, and the trust region about its θ̄."""
        self.linearization = lin
        if not self.deviation:
            for k in range(self.N):
                self.stage_costs[k].UpdateCoefficients(lin.Q[k], lin.b[k], lin.c[k], is_convex=True)
                self.band_rows[k].UpdateCoefficients(lin.A[k], lin.lb[k], lin.ub[k])
        tb = lin.theta_bar[1:]
        tr = self.settings.trust_region
        self.set(self.th_box, tb - tr, tb + tr)

    def prepare(self, z, prep) -> None:
        """Prepare the program for a solve from the plan ``z`` with ``prep`` (a
        :class:`~metampc_drake.control.mpcc.guesses.Preparation`): the pinned parameters (also
        written into ``z``), the steering limits, the model's substeps, the track linearization."""
        self.pin(z, prep.x0, prep.theta0, prep.u_prev, prep.alpha)
        self.set_steer_limit(prep.steer_limit)
        self.model.substeps = prep.substeps
        self.band_margin = prep.band_margin
        if prep.slip_bound is not None:
            self.set_slip_bound(prep.slip_bound)
        self.set_linearization(prep.linearization)

    def linearize_dynamics(self, z) -> bool:
        """RTI: replace each stage's dynamics by its linearization about ``z``:
        ``x_{k+1} = F(x̄_k, ū_k, ᾱ) + S_k ([x_k, u_k, α] − [x̄_k, ū_k, ᾱ])``, and centre the step
        bounds on ``z``.  False (nothing changed) if the linearization is not finite."""
        N = self.N
        X = z[self.ix].reshape(N + 1, 6)
        U = z[self.iu].reshape(N, 2)
        a = z[self.ia]
        with self.model.quiet():  # α is pinned at ᾱ: its term vanishes, ∂/∂α is not needed
            F, S = self.model.discrete(X[:-1].T, U.T, a, jacobian=True, wrt_alpha=False)
        if not (np.isfinite(F).all() and np.isfinite(S).all()):
            return False
        zbar = np.concatenate([X[:-1], U], axis=1)  # (N, 8)
        b = F.T - np.einsum("kij,kj->ki", S, zbar)
        A = self._dynamics_A0.copy()  # [−S_k, I] over [x_k, u_k, x_{k+1}]
        np.negative(S, out=A[:, :, :8])
        self.dynamics_rows = (A, b)
        if not self.deviation:
            for k in range(N):
                self._dyn_lin[k].UpdateCoefficients(A[k], b[k])
        self.set_soft_box(self.u_step_box, U.ravel(), self._step_u_stages)
        self.set_soft_box(self.x_step_box, X[1:, 3:].ravel(), self._step_x_stages)
        if self.slip_rows:
            self._slip_rows_about(X, U)
        return True

    def write_deviation(self, zbar):
        """Write the RTI QP in the deviation variables ``Δ = z − z̄`` (docs/mpcc.md, "RTI QP
        variables"): every bound shifted by ``A z̄``, every cost re-expanded about ``z̄``."""
        for r in self._rows:
            r.write(zbar)
        for q in self._quadratics:
            q.write(zbar)
        Q, b2, c2, A, lb2, ub2, Ad, bd2 = self.stage_data_about(zbar)
        for k in range(self.N):
            self.stage_costs[k].UpdateCoefficients(Q[k], b2[k], c2[k], is_convex=True)
            self.band_rows[k].UpdateCoefficients(A[k], lb2[k], ub2[k])
            self._dyn_lin[k].UpdateCoefficients(Ad[k], bd2[k])

    def stage_data_about(self, zbar):
        """The per-stage data re-expanded about ``zbar`` (Δ = z − z̄): the contouring/lag costs
        (Q, b, c) over ``[X_k, Y_k, θ_k]``, the band rows (A, lb, ub) over ``[X_k, Y_k, slack]``
        and the linearized dynamics (A, b) over ``[x_k, u_k, x_{k+1}]``, k = 1..N (dynamics 0..N−1)."""
        lin = self.linearization
        Q, bq, cq = lin.Q, lin.b, lin.c
        v = zbar[self._stage_idx]
        Qv = np.einsum("kij,kj->ki", Q, v)
        b2, c2 = bq + Qv, cq + np.einsum("ki,ki->k", v, bq + 0.5 * Qv)
        A, lb, ub = lin.A, lin.lb, lin.ub
        sh = np.einsum("kij,kj->ki", A, zbar[self._track_idx])
        lb2, ub2 = lb - sh, ub - sh
        Ad, bd = self.dynamics_rows
        bd2 = bd - np.einsum("kij,kj->ki", Ad, zbar[self._dyn_idx])
        return Q, b2, c2, A, lb2, ub2, Ad, bd2

    # ------------------------------------------------------------------ dynamics evaluator
    def dynamics_values(self, v, jacobian):
        """The NLP's dynamics residual at its variables ``v`` = [x, u, α] and, with ``jacobian``,
        the dense Jacobian (a one-point memo)."""
        key = (v.tobytes(), self.model.substeps)
        if key == self._dyn_memo_key:
            r, J = self._dyn_memo_value
            return (r, J) if jacobian else r
        N = self.N
        X = v[:6 * (N + 1)].reshape(N + 1, 6)
        U = v[6 * (N + 1):6 * (N + 1) + 2 * N].reshape(N, 2)
        a = v[6 * (N + 1) + 2 * N:]
        if not jacobian:
            return (X[1:] - self.model.discrete(X[:-1].T, U.T, a).T).ravel()
        xn, S = self.model.discrete(X[:-1].T, U.T, a, jacobian=True)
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
    def embed(self, z) -> np.ndarray:
        """A plan of either form (``num_core_vars`` or ``num_vars`` entries) as this program's; the
        RTI's step slacks start at zero (they belong to one QP, not to the plan)."""
        z = np.asarray(z, dtype=float).ravel()
        if z.size == self.num_core_vars or (self.linearized and z.size == self.num_vars):
            z = np.concatenate([z[:self.num_core_vars], np.zeros(self.num_vars - self.num_core_vars)])
        return z

    def states_of(self, z) -> np.ndarray:
        return np.asarray(z)[self.ix].reshape(self.N + 1, 6)

    def inputs_of(self, z) -> np.ndarray:
        return np.asarray(z)[self.iu].reshape(self.N, 2)

    def theta_of(self, z) -> np.ndarray:
        return np.asarray(z)[self.ith]

    def dynamics_residual(self, z) -> np.ndarray:
        """``x_{k+1} − RK4(x_k, u_k, α)`` (N, 6) of a decision vector ``z``."""
        z = np.asarray(z, dtype=float)
        X = z[self.ix].reshape(self.N + 1, 6)
        U = z[self.iu].reshape(self.N, 2)
        return X[1:] - self.model.discrete(X[:-1].T, U.T, z[self.ia]).T

    def program_point(self, z):
        """The program's variables at the plan ``z``: z itself, or in deviation form Δ = 0 with the
        program written about z (the same constraint values and cost)."""
        z = np.asarray(z, dtype=float)
        if not self.deviation or self.dynamics_rows is None or self.linearization is None:
            return z  # (before the first QP the program still holds its data in plan variables)
        self.write_deviation(z)
        return np.zeros_like(z)

    def is_feasible(self, z, tol=None) -> bool:
        """All constraints of the program hold at ``z`` within ``tol`` (default
        ``feasibility_tol``); for the linearized program the nonlinear dynamics are checked too."""
        tol = self.settings.feasibility_tol if tol is None else tol
        ok = bool(self.prog.CheckSatisfied(self.prog.GetAllConstraints(), self.program_point(z), tol))
        if self.linearized:
            ok = ok and float(np.max(np.abs(self.dynamics_residual(z)))) <= tol
        return ok

    def cost(self, z) -> float:
        """Total cost of the decision vector ``z`` (the current linearization)."""
        return float(np.sum(self.prog.EvalBindings(self.prog.GetAllCosts(), self.program_point(z))))
