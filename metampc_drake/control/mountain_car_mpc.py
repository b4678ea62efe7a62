"""Mountain-car MPC as a Drake MathematicalProgram, built once and updated in place.

Prediction model (paper §4.1 with the residual replaced by the feature model, Algorithm 1 line 9)::

    p_{k+1} = p_k + Ts·v_k
    v_{k+1} = v_k + Ts·θ2·u_k + Φ(p_k)ᵀα

Cost and constraints::

    q·Σ_{k=1..N} max(0, p_goal − p_k) + r·Σ u_k²,  |u_0| ≤ u_max,  |u_k| ≤ (1 − ε)·u_max for
    k ≥ 1,  p_k ≥ p_min.

The input bound is tightened along the horizon (ε = ``tighten``, 0.1): the plan keeps 10 % of the
actuator in reserve for model error while the applied input u_0 may use all of it (constraint
tightening of robust MPC).  The hinge cost is the distance still to climb, summed over the horizon:
a smooth surrogate of the time to reach the goal.  Why both: docs/method.md and
docs/history.md.

α is a vector of decision variables pinned by a bounding box (lower = upper = current estimate), so a
new estimate only moves two bound vectors (``UpdateLowerBound/UpdateUpperBound``) and the program is
never rebuilt.  With the known cosine basis and α = θ1 this *is* the perfect-model MPC.
"""

from __future__ import annotations

import time

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import MathematicalProgram, SnoptSolver, SolverOptions

from ..learning.featuremap import FeatureMap
from ..models import mountain_car as mc
from .solution import NLP_SOLVERS, MpcSolution, make_solver

__all__ = ["MountainCarMpc", "MpcSolution", "SOLVERS"]

SOLVERS = NLP_SOLVERS


class MountainCarMpc:
    """Receding-horizon controller for the mountain car with a feature-based velocity residual."""

    def __init__(self, features: FeatureMap, horizon: int = 40, solver: str = "snopt",
                 q: float = 1.0, r: float = 0.01, p_goal: float = mc.P_GOAL,
                 Ts: float = mc.TS, theta2: float = mc.THETA2, u_max: float = mc.U_MAX,
                 p_min: float = mc.P_MIN,
                 tighten: float = 0.1):
        if horizon < 1:
            raise ValueError(f"horizon must be ≥ 1, got {horizon}")
        self.features = features
        self.N = int(horizon)
        self.Ts, self.theta2, self.u_max = float(Ts), float(theta2), float(u_max)
        self.solver_name = solver
        self._solver = make_solver(solver)
        self._options = SolverOptions()
        # the default (1e-6, scaled) leaves the dynamics violated by ~2e-6; 1e-9 costs no time
        self._options.SetOption(SnoptSolver.id(), "Major feasibility tolerance", 1e-9)
        E = features.num_features
        prog = MathematicalProgram()
        self.X = prog.NewContinuousVariables(self.N + 1, 2, "x")
        self.U = prog.NewContinuousVariables(self.N, "u")
        self.alpha = prog.NewContinuousVariables(E, "alpha")
        self._x0 = prog.AddBoundingBoxConstraint(np.zeros(2), np.zeros(2), self.X[0]).evaluator()
        self._alpha_box = prog.AddBoundingBoxConstraint(np.zeros(E), np.zeros(E), self.alpha).evaluator()
        prog.AddBoundingBoxConstraint(-u_max, u_max, self.U[:1])
        if self.N > 1:
            u_tight = u_max * (1.0 - tighten)
            prog.AddBoundingBoxConstraint(-u_tight, u_tight, self.U[1:])
        prog.AddBoundingBoxConstraint(p_min, np.inf, self.X[1:, 0])
        X, U = self.X, self.U
        for k in range(self.N):
            prog.AddLinearEqualityConstraint(X[k + 1, 0] - X[k, 0] - Ts * X[k, 1] == 0)
        # velocity update of all stages as ONE numeric constraint with an analytic Jacobian:
        # a symbolic Φ(p)ᵀα per stage is fine for 4 SoR features but takes seconds per solve
        # for a 700-parameter ALPaCA network
        self._dyn_vars = np.concatenate([X[:-1, 0], X[:, 1], U, self.alpha])
        prog.AddConstraint(self._velocity_residual, np.zeros(self.N), np.zeros(self.N),
                           self._dyn_vars, "velocity_dynamics")
        # hinge cost q·Σ max(0, p_goal − p_k) through slacks s_k ≥ p_goal − p_k, s_k ≥ 0
        S = prog.NewContinuousVariables(self.N, "s")
        prog.AddBoundingBoxConstraint(0.0, np.inf, S)
        for k in range(self.N):
            prog.AddLinearConstraint(S[k] + X[k + 1, 0] >= p_goal)
        prog.AddLinearCost(q * np.ones(self.N), 0.0, S)
        prog.AddQuadraticCost(r * U @ U)
        self.prog = prog
        self.num_vars = prog.num_vars()
        self.nx, self.nu, self.num_features = 2, 1, E
        self._gradient_evaluations = 0
        self._ix = np.array(prog.FindDecisionVariableIndices(self.X.ravel()))
        self._iu = np.array(prog.FindDecisionVariableIndices(self.U))

    def velocity_residual_values(self, v, jacobian: bool = False):
        """r_k = v_{k+1} − v_k − Ts·θ2·u_k − Φ(p_k)ᵀα (k < N) at ``v`` = [p_0..p_{N−1}, v_0..v_N,
        u_0..u_{N−1}, α], and with ``jacobian`` also ∂r/∂v (N, len(v))."""
        N = self.N
        p, vel, u, alpha = v[:N], v[N:2 * N + 1], v[2 * N + 1:3 * N + 1], v[3 * N + 1:]
        Phi = self.features.batch(p)
        r = vel[1:] - vel[:-1] - self.Ts * self.theta2 * u - Phi @ alpha
        if not jacobian:
            return r
        J = np.zeros((N, len(v)))
        k = np.arange(N)
        J[k, k] = -self.features.batch_derivative(p) @ alpha
        J[k, N + k] = -1.0
        J[k, N + 1 + k] = 1.0
        J[k, 2 * N + 1 + k] = -self.Ts * self.theta2
        J[:, 3 * N + 1:] = -Phi
        return r, J

    def _velocity_residual(self, z):
        if z.dtype != object:
            return self.velocity_residual_values(np.asarray(z, dtype=float))
        self._gradient_evaluations += 1
        r, J = self.velocity_residual_values(ExtractValue(z).ravel(), True)
        return InitializeAutoDiff(r, J @ ExtractGradient(z))[:, 0]

    def initial_guess(self, x0, u_const: float = 0.0, alpha=None) -> np.ndarray:
        """A cold start: constant input ``u_const`` rolled out through the prediction model."""
        alpha = np.zeros(self.num_features) if alpha is None else np.asarray(alpha, float)
        X = np.empty((self.N + 1, 2))
        X[0] = x0
        for k in range(self.N):
            X[k + 1] = mc.step(X[k], u_const, self.features(X[k, :1]) @ alpha, Ts=self.Ts, theta2=self.theta2)
        guess = np.zeros(self.num_vars)
        self.prog.SetDecisionVariableValueInVector(self.X, X, guess)
        self.prog.SetDecisionVariableValueInVector(self.U, np.full(self.N, u_const), guess)
        return guess

    def shift(self, plan: np.ndarray) -> np.ndarray:
        """The previous plan shifted one step (last state/input repeated): the next warm start."""
        Xp = plan[self._ix].reshape(self.N + 1, 2)
        Up = plan[self._iu]
        out = plan.copy()
        self.prog.SetDecisionVariableValueInVector(self.X, np.vstack([Xp[1:], Xp[-1:]]), out)
        self.prog.SetDecisionVariableValueInVector(self.U, np.r_[Up[1:], Up[-1:]], out)
        return out

    def set_solver_option(self, name: str, value) -> None:
        """Set one option of the solver (SNOPT's names), e.g. a tighter feasibility tolerance."""
        self._options.SetOption(self._solver.solver_id(), name, value)

    def solve(self, x0, alpha, guess=None) -> tuple[MpcSolution, np.ndarray]:
        """Solve from state x0 with weights α; returns the solution and the full decision vector.

        ``guess=None`` solves from several starts, see ``_multistart_solve``;
        a warm start that fails is retried from those cold starts.  ``solve_ms`` covers all tries.
        """
        x0 = np.asarray(x0, dtype=float)
        alpha = np.asarray(alpha, dtype=float).ravel()
        if guess is None:
            return self._multistart_solve(x0, alpha)
        sol, z = self._solve_from(x0, alpha, guess)
        if sol.success:
            return sol, z
        # the warm start led the solver astray: retry from the cold starts before giving up
        retry, z_retry = self._multistart_solve(x0, alpha)
        retry.solve_ms += sol.solve_ms
        retry.iterations += sol.iterations
        return (retry, z_retry) if retry.success else (sol, z)

    def _solve_from(self, x0, alpha, guess):
        x0 = np.asarray(x0, dtype=float)
        alpha = np.asarray(alpha, dtype=float).ravel()
        self._x0.UpdateLowerBound(x0)
        self._x0.UpdateUpperBound(x0)
        self._alpha_box.UpdateLowerBound(alpha)
        self._alpha_box.UpdateUpperBound(alpha)
        guess = guess.copy()
        self.prog.SetDecisionVariableValueInVector(self.alpha, alpha, guess)
        self._gradient_evaluations = 0
        t0 = time.perf_counter()
        result = self._solver.Solve(self.prog, guess, self._options)
        solve_ms = 1e3 * (time.perf_counter() - t0)
        z = result.GetSolution()
        U = z[self._iu]
        X = z[self._ix].reshape(self.N + 1, 2)
        ok = bool(result.is_success()) and bool(np.isfinite(z).all())
        return MpcSolution(U[:1].copy(), U, X, ok, solve_ms, self._gradient_evaluations), z

    def _multistart_solve(self, x0, alpha):
        """The problem is non-convex (swing left or right first, how many swings): solve from
        rollouts of u ≡ −u_max, 0, +u_max and keep the cheapest success."""
        best = None
        total_ms, total_iterations = 0.0, 0
        for u_const in (-self.u_max, 0.0, self.u_max):
            sol, z = self._solve_from(x0, alpha, self.initial_guess(x0, u_const, alpha))
            total_ms += sol.solve_ms
            total_iterations += sol.iterations
            cost = self.prog.EvalBindings(self.prog.GetAllCosts(), z).sum() if sol.success else np.inf
            if best is None or cost < best[0]:
                best = (cost, sol, z)
        best[1].solve_ms = total_ms
        best[1].iterations = total_iterations
        return best[1], best[2]

    def inputs_of(self, z) -> np.ndarray:
        """The planned inputs (N, 1) inside a decision vector."""
        return np.asarray(z)[self._iu].reshape(self.N, 1)

    def states_of(self, z) -> np.ndarray:
        """The predicted states (N+1, 2) inside a decision vector."""
        return np.asarray(z)[self._ix].reshape(self.N + 1, 2)

    def safe_input(self, x0) -> np.ndarray:
        """Input once a failed plan has run out: coast (u = 0)."""
        return np.zeros(1)
