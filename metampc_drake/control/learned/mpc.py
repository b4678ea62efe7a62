"""A learned-residual MPC for a user's model, as one Drake MathematicalProgram built once.

Direct multiple shooting over N stages (paper Algorithm 1 line 9 with the residual model of
:mod:`.residual`)::

    min  Σ_{k=1..N-1} ‖x_k − x_ref‖²_Q + Σ_{k=0..N-1} ‖u_k − u_ref‖²_R + ‖x_N − x_ref‖²_Qf
    s.t. x_0 = x̂,   x_{k+1} = F(x_k, u_k) + B_d [Φ(g(x_k, u_k))ᵀα_j]_j,
         u_min ≤ u_k ≤ u_max,   x_min ≤ x_k ≤ x_max (k ≥ 1)

The decision variables are the states X (N+1, nx) and inputs U (N, nu).  The dynamics of all
stages are one vectorized constraint whose Jacobian is analytic (the compiled symbolic model's
derivatives through RK4, ∂Φ/∂z and ∂g/∂(x, u)) and declared sparse, so SNOPT or IPOPT never
differentiates Python; each solve only moves x̂'s bounds, sets α and passes the warm start.  With
no basis (or a ``NominalDynamics`` alone) the same program is the nominal MPC, and with the true
system's own model the perfect-model MPC, in the same configuration.

It follows the problem protocol of :class:`~metampc_drake.systems.mpc_controller.MpcController`
(``num_vars``, ``nx``, ``nu``, ``num_features`` = D·E, ``N``, ``shift``, ``solve``, ``inputs_of``,
``states_of``, ``safe_input``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import MathematicalProgram, SolverOptions

from ..solution import NLP_SOLVERS, MpcSolution, make_solver
from .dynamics import NominalDynamics
from .residual import ResidualModel

__all__ = ["QuadraticCost", "LearnedResidualMpc", "SOLVERS"]

SOLVERS = NLP_SOLVERS


def _matrix(M, n, name):
    M = np.asarray(M, dtype=float)
    if M.ndim == 1 and M.size == n:
        M = np.diag(M)
    if M.shape != (n, n) or not np.isfinite(M).all():
        raise ValueError(f"{name} must be a finite ({n}, {n}) matrix or its diagonal, got shape {M.shape}")
    if np.abs(M - M.T).max() > 1e-12 * max(1.0, np.abs(M).max()) or np.linalg.eigvalsh(0.5 * (M + M.T)).min() < 0:
        raise ValueError(f"{name} must be symmetric positive semidefinite")
    return 0.5 * (M + M.T)


def _vector(v, n, name, default=0.0):
    v = np.full(n, default, dtype=float) if v is None else np.asarray(v, dtype=float).reshape(-1)
    if v.size == 1 and n > 1:
        v = np.full(n, float(v[0]))
    if v.shape != (n,):
        raise ValueError(f"{name} must have {n} entries, got {v.size}")
    return v


@dataclass(frozen=True)
class QuadraticCost:
    """Stage cost ‖x − x_ref‖²_Q + ‖u − u_ref‖²_R and terminal cost ‖x_N − x_ref‖²_Qf (Qf
    default Q); matrices or their diagonals, references default 0."""

    Q: object
    R: object
    Qf: object = None
    x_ref: object = None
    u_ref: object = None

    def resolved(self, nx: int, nu: int):
        """(Q, R, Qf, x_ref, u_ref) as checked arrays."""
        Q = _matrix(self.Q, nx, "Q")
        return (Q, _matrix(self.R, nu, "R"), Q if self.Qf is None else _matrix(self.Qf, nx, "Qf"),
                _vector(self.x_ref, nx, "x_ref"), _vector(self.u_ref, nu, "u_ref"))


class LearnedResidualMpc:
    """The MPC of the module docstring for ``model`` (a :class:`ResidualModel`, or a
    :class:`NominalDynamics` for an MPC without residual), ``cost``, ``horizon`` N and bounds.

    ``cold_starts``: constant inputs whose rollouts seed a cold solve (the cheapest success is
    kept; default: u = 0 clipped into the bounds).  ``options``: solver options by name.
    """

    def __init__(self, model, cost: QuadraticCost, horizon: int, u_min, u_max, x_min=None, x_max=None, *,
                 solver: str = "snopt", cold_starts=None, options: dict | None = None):
        if isinstance(model, NominalDynamics):
            self.dynamics, self.residual_model = model, None
        elif isinstance(model, ResidualModel):
            self.dynamics = model.dynamics
            self.residual_model = model if model.features is not None else None
        else:
            raise TypeError(f"model must be a ResidualModel or NominalDynamics, got {type(model).__name__}")
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        N, nx, nu = int(horizon), self.dynamics.nx, self.dynamics.nu
        self.N, self.nx, self.nu, self.dt = N, nx, nu, self.dynamics.dt
        self.u_min, self.u_max = _vector(u_min, nu, "u_min"), _vector(u_max, nu, "u_max")
        self.x_min = _vector(x_min, nx, "x_min", -np.inf)
        self.x_max = _vector(x_max, nx, "x_max", np.inf)
        if (self.u_min > self.u_max).any() or (self.x_min > self.x_max).any():
            raise ValueError("a lower bound exceeds its upper bound")
        if not (np.isfinite(self.u_min).all() and np.isfinite(self.u_max).all()):
            raise ValueError("the input bounds must be finite")
        rm = self.residual_model
        self.num_features = 0 if rm is None else rm.alpha_size
        self._alpha = np.zeros(self.num_features)
        self.solver_name = solver
        self._solver = make_solver(solver)
        self._options = SolverOptions()
        for name, value in (options or {}).items():
            self._options.SetOption(self._solver.solver_id(), name, value)
        Q, R, Qf, x_ref, u_ref = cost.resolved(nx, nu)
        self.cost = (Q, R, Qf, x_ref, u_ref)
        prog = MathematicalProgram()
        self.X = prog.NewContinuousVariables(N + 1, nx, "x")
        self.U = prog.NewContinuousVariables(N, nu, "u")
        self._x0 = prog.AddBoundingBoxConstraint(np.zeros(nx), np.zeros(nx), self.X[0]).evaluator()
        prog.AddBoundingBoxConstraint(np.tile(self.u_min, N), np.tile(self.u_max, N), self.U.ravel())
        if np.isfinite(self.x_min).any() or np.isfinite(self.x_max).any():
            prog.AddBoundingBoxConstraint(np.tile(self.x_min, N), np.tile(self.x_max, N), self.X[1:].ravel())
        self._dyn_vars = np.concatenate([self.X.ravel(), self.U.ravel()])
        rows, cols = self._jacobian_pattern()
        self._rows, self._cols = rows, cols
        binding = prog.AddConstraint(self._dynamics_constraint, np.zeros(N * nx), np.zeros(N * nx), self._dyn_vars,
                                     "dynamics")
        binding.evaluator().SetGradientSparsityPattern(list(zip(rows.tolist(), cols.tolist())))
        for k in range(N):
            if k > 0 and Q.any():
                prog.AddQuadraticErrorCost(Q, x_ref, self.X[k])
            if R.any():
                prog.AddQuadraticErrorCost(R, u_ref, self.U[k])
        if Qf.any():
            prog.AddQuadraticErrorCost(Qf, x_ref, self.X[N])
        self.prog = prog
        self.num_vars = prog.num_vars()
        self._ix = np.array(prog.FindDecisionVariableIndices(self.X.ravel()))
        self._iu = np.array(prog.FindDecisionVariableIndices(self.U.ravel()))
        self._dyn_index = np.array(prog.FindDecisionVariableIndices(self._dyn_vars))
        if cold_starts is None:
            cold_starts = [np.clip(0.0, self.u_min, self.u_max)]
        self.cold_starts = [_vector(u, nu, "cold start") for u in cold_starts]
        if not self.cold_starts:
            raise ValueError("cold_starts needs at least one input")
        self._jacobian_evaluations, self._callback_s, self.last_callback_ms = 0, 0.0, 0.0

    # ------------------------------------------------------------------ dynamics constraint

    def _jacobian_pattern(self):
        """Row and column of every structurally nonzero entry of ∂r/∂[vec X, vec U]: per stage k
        the blocks of x_k (nx × nx), u_k (nx × nu) and x_{k+1} (the identity)."""
        N, nx, nu = self.N, self.nx, self.nu
        k, i, j = np.meshgrid(np.arange(N), np.arange(nx), np.arange(nx), indexing="ij")
        ax_r, ax_c = k * nx + i, k * nx + j
        k, i, j = np.meshgrid(np.arange(N), np.arange(nx), np.arange(nu), indexing="ij")
        bu_r, bu_c = k * nx + i, (N + 1) * nx + k * nu + j
        self._a_index = (ax_r.ravel(), ax_c.ravel())
        self._b_index = (bu_r.ravel(), bu_c.ravel())
        eye_r = np.arange(N * nx)
        self._eye_index = (eye_r, eye_r + nx)
        rows = np.concatenate([ax_r.ravel(), bu_r.ravel(), eye_r])
        cols = np.concatenate([ax_c.ravel(), bu_c.ravel(), eye_r + nx])
        return rows, cols

    def dynamics_values(self, v, jacobian: bool = False):
        """r = [x_{k+1} − F(x_k, u_k) − B_d r(z_k)]_k (N·nx) at ``v`` = [vec X, vec U], and with
        ``jacobian`` also ∂r/∂v (N·nx, len(v)), dense."""
        N, nx, nu = self.N, self.nx, self.nu
        X = v[:(N + 1) * nx].reshape(N + 1, nx)
        U = v[(N + 1) * nx:].reshape(N, nu)
        rm = self.residual_model
        if not jacobian:
            pred = self.dynamics.batch(X[:-1], U)
            if rm is not None:
                pred = pred + rm.residual(rm.feature_inputs(X[:-1], U), self._alpha) @ rm.Bd.T
            return (X[1:] - pred).ravel()
        pred, A, B = self.dynamics.batch(X[:-1], U, jacobian=True)
        if rm is not None:
            Z, Gx, Gu = rm.feature_inputs(X[:-1], U, jacobian=True)
            r, dr = rm.residual(Z, self._alpha, jacobian=True)
            pred = pred + r @ rm.Bd.T
            BdR = np.einsum("ij,njd->nid", rm.Bd, dr)  # (N, nx, d)
            A = A + BdR @ Gx
            B = B + BdR @ Gu
        J = np.zeros((N * nx, v.size))
        J[self._a_index] = -A.ravel()
        J[self._b_index] = -B.ravel()
        J[self._eye_index] = 1.0
        return (X[1:] - pred).ravel(), J

    def _dynamics_constraint(self, z):
        t0 = time.perf_counter()
        if z.dtype != object:
            out = self.dynamics_values(np.asarray(z, dtype=float))
        else:
            self._jacobian_evaluations += 1
            r, J = self.dynamics_values(ExtractValue(z).ravel(), True)
            if not self._seeded_by_identity(z):
                J = J @ ExtractGradient(z)
            out = InitializeAutoDiff(r, J)[:, 0]
        self._callback_s += time.perf_counter() - t0
        return out

    @staticmethod
    def _seeded_by_identity(z) -> bool:
        """SNOPT and IPOPT evaluate a constraint at ``InitializeAutoDiff(values)``, ∂z/∂z = I, so
        the chain rule through ∂z/∂z is skipped (it costs a dense product); checked on the first
        and last entries' derivatives, which any other seed a caller may pass changes."""
        n = z.size
        first, last = z[0].derivatives(), z[-1].derivatives()
        return (first.size == n and last.size == n and first[0] == 1.0 and last[-1] == 1.0
                and np.count_nonzero(first) == 1 and np.count_nonzero(last) == 1)

    # ------------------------------------------------------------------ protocol

    def initial_guess(self, x0, u_const=None) -> np.ndarray:
        """A cold start: the constant input ``u_const`` rolled out through the prediction model."""
        u = self.cold_starts[0] if u_const is None else _vector(u_const, self.nu, "u_const")
        X = np.empty((self.N + 1, self.nx))
        X[0] = x0
        U = np.tile(u, (self.N, 1))
        rm = self.residual_model
        for k in range(self.N):
            X[k + 1] = (self.dynamics.batch(X[k:k + 1], U[k:k + 1]) if rm is None
                        else rm.predict(X[k:k + 1], U[k:k + 1], self._alpha))[0]
        X = np.where(np.isfinite(X), X, 0.0)
        guess = np.zeros(self.num_vars)
        self.prog.SetDecisionVariableValueInVector(self.X, X, guess)
        self.prog.SetDecisionVariableValueInVector(self.U, U, guess)
        return guess

    def shift(self, plan: np.ndarray) -> np.ndarray:
        """The previous plan shifted one stage (the last state and input repeated): the warm start."""
        X, U = self.states_of(plan), self.inputs_of(plan)
        out = np.array(plan, dtype=float)
        out[self._ix] = np.vstack([X[1:], X[-1:]]).ravel()
        out[self._iu] = np.vstack([U[1:], U[-1:]]).ravel()
        return out

    def set_solver_option(self, name: str, value) -> None:
        """Set one option of the solver by its own name (SNOPT's or IPOPT's)."""
        self._options.SetOption(self._solver.solver_id(), name, value)

    @property
    def alpha(self) -> np.ndarray:
        """The stacked weights α (D·E) of the last solve (a copy)."""
        return self._alpha.copy()

    def set_alpha(self, alpha) -> None:
        """The residual's stacked weights α (D·E) the next solves use."""
        alpha = np.asarray(alpha, dtype=float).reshape(-1)
        if alpha.size != self.num_features:
            raise ValueError(f"alpha must have {self.num_features} entries (D·E), got {alpha.size}")
        self._alpha = alpha.copy()

    def solve(self, x0, alpha, guess=None) -> tuple[MpcSolution, np.ndarray]:
        """Solve from x0 with weights α (D·E); the solution and the decision vector.  ``guess=None``
        solves from the cold starts; a failed warm start is retried from them."""
        x0 = np.asarray(x0, dtype=float).reshape(self.nx)
        self.set_alpha(alpha)
        self._x0.UpdateLowerBound(x0)
        self._x0.UpdateUpperBound(x0)
        if guess is None:
            return self._cold_solve(x0)
        sol, z = self._solve_from(guess)
        if sol.success:
            return sol, z
        retry, z_retry = self._cold_solve(x0)
        retry.solve_ms += sol.solve_ms
        retry.iterations += sol.iterations
        return (retry, z_retry) if retry.success else (sol, z)

    def _solve_from(self, guess):
        self._jacobian_evaluations, self._callback_s = 0, 0.0
        t0 = time.perf_counter()
        result = self._solver.Solve(self.prog, np.asarray(guess, dtype=float), self._options)
        solve_ms = 1e3 * (time.perf_counter() - t0)
        #: wall time of the last Solve spent in the dynamics constraint's Python evaluations
        self.last_callback_ms = 1e3 * self._callback_s
        z = result.GetSolution()
        ok = bool(result.is_success()) and bool(np.isfinite(z).all())
        U, X = self.inputs_of(z), self.states_of(z)
        return MpcSolution(U[0].copy(), U, X, ok, solve_ms, self._jacobian_evaluations), z

    def _cold_solve(self, x0):
        best, total_ms, total_iterations = None, 0.0, 0
        for u in self.cold_starts:
            sol, z = self._solve_from(self.initial_guess(x0, u))
            total_ms += sol.solve_ms
            total_iterations += sol.iterations
            cost = self.prog.EvalBindings(self.prog.GetAllCosts(), z).sum() if sol.success else np.inf
            if best is None or cost < best[0]:
                best = (cost, sol, z)
        best[1].solve_ms, best[1].iterations = total_ms, total_iterations
        return best[1], best[2]

    def inputs_of(self, z) -> np.ndarray:
        """The planned inputs (N, nu) inside a decision vector."""
        return np.asarray(z)[self._iu].reshape(self.N, self.nu)

    def states_of(self, z) -> np.ndarray:
        """The predicted states (N+1, nx) inside a decision vector."""
        return np.asarray(z)[self._ix].reshape(self.N + 1, self.nx)

    def safe_input(self, x0) -> np.ndarray:
        """The input once a failed plan has run out: u = 0 clipped into the bounds."""
        return np.clip(np.zeros(self.nu), self.u_min, self.u_max)

    def cost_of(self, z) -> float:
        """The program's cost at a decision vector."""
        return float(self.prog.EvalBindings(self.prog.GetAllCosts(), np.asarray(z, dtype=float)).sum())

