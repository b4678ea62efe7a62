"""How a prepared MPCC solve is computed (paper §4.2; docs/mpcc.md, "Solvers"): one interface,
:class:`SolveStrategy`, with the real-time iteration (:class:`RtiStrategy`: sequential convex QPs in
stage form, the dynamics linearized about the iterate, solved by one of the QP solvers of
:mod:`metampc_drake.control.qp`) and the NLP (:class:`NlpStrategy`: SNOPT or IPOPT on the
MathematicalProgram, warm-started on the lean path by the QPs of an RTI strategy of the same
settings and model).  Every strategy returns an :class:`MpccSolution`; a failure is reported, never
raised.  What a solve needs travels in its arguments (the plan, the :class:`~.guesses.Preparation`):
a strategy writes no other object's state.
"""

from __future__ import annotations

import numpy as np
from pydrake.solvers import SolutionResult, SolverOptions

from ...models.track import Track
from ..qp import ITERATION_LIMIT, SOLVED, make_qp_solver
from ..solution import MpccSolution, make_solver
from .contouring import linearize_track
from .guesses import Preparation
from .layout import PlanLayout
from .model import FeatureBicycle
from .program import MpccProgram
from .rti_qp import RtiQp
from .settings import MpccSettings, default_solver_options

__all__ = ["SolveStrategy", "RtiStrategy", "NlpStrategy"]


class SolveStrategy:
    """Solves a prepared MPCC from a plan: :meth:`run` ``(z, cold, prep) -> (MpccSolution, z)``.

    ``cold_solves``: solves of a cold start (each re-linearizing the track about the last answer).
    A solution's ``setup_s`` is the one-off set-up inside the call (left out of its ``solve_ms``)."""

    name = ""

    def __init__(self, settings: MpccSettings, layout: PlanLayout, model: FeatureBicycle, track: Track, safe_input):
        self.settings = settings
        self.layout = layout
        self.model = model
        self.track = track
        self.safe_input = safe_input
        self.cold_solves = 1

    def run(self, z, cold: bool, prep: Preparation):
        raise NotImplementedError

    def residual(self, z, substeps: int) -> float:
        """The plan's largest dynamics residual ``max |x_{k+1} − RK4(x_k, u_k, α)|`` (inf if not finite)."""
        L = self.layout
        if not np.isfinite(z).all():
            return float("inf")
        X, U = L.states_of(z), L.inputs_of(z)
        with self.model.quiet():
            r = X[1:] - self.model.discrete(X[:-1].T, U.T, z[L.ia], substeps).T
        value = float(np.max(np.abs(r)))
        return value if np.isfinite(value) else float("inf")

    def plan_solution(self, z, ok: bool, status: str, cold: bool, solves: int, residual: float, cost: float):
        """The MpccSolution of the plan ``z``."""
        L = self.layout
        U = L.inputs_of(z)
        return MpccSolution(U[0].copy(), U, L.states_of(z), ok, 0.0, theta=z[L.ith], vs=z[L.ivs], slack=z[L.isl],
                            cost=cost if ok else float("nan"), status=status, solves=solves, iterations=solves,
                            cold=cold, dynamics_residual=residual)


class RtiStrategy(SolveStrategy):
    """Sequential QP with the exact (convex quadratic) cost Hessian and the dynamics linearized
    about the current iterate: ``RtiOptions.iterations`` QPs (``cold_iterations`` on a cold start),
    stopping early once a step moves no state or input by more than ``step_tol``; while the plan
    breaks the nonlinear dynamics by more than ``max_residual``, up to ``extra_iterations`` more
    (keeping the better plan), and a plan still beyond it fails.  The QP solver is
    ``RtiOptions.qp_solver`` with its default options and ``settings.solver_options`` over them."""

    name = "rti"

    def __init__(self, settings, layout, model, track, safe_input):
        super().__init__(settings, layout, model, track, safe_input)
        self.rti = rti = settings.rti
        self.qp = RtiQp(settings, layout)
        self.options_dict = default_solver_options("rti", rti.qp_solver)
        self.options_dict.update(settings.solver_options or {})
        self.qp_solver = make_qp_solver(rti.qp_solver, self.options_dict)
        self._state_input_index = np.concatenate([layout.ix, layout.iu])

    @property
    def solver_options(self) -> dict:
        """The QP solver's options (name: value)."""
        return dict(self.options_dict)

    def set_solver_option(self, name: str, value) -> None:
        self.options_dict[name] = value
        self.qp_solver = make_qp_solver(self.rti.qp_solver, self.options_dict)

    def linearize(self, z, substeps: int):
        """The RK4 stages' values F (6, N) and ∂/∂[x, u] (N, 6, 8) at the plan ``z``, and the slip
        angles with their Jacobians there (with a slip bound); None if not finite."""
        L = self.layout
        X, U = L.states_of(z), L.inputs_of(z)
        with self.model.quiet():  # α is pinned: ∂/∂α is not needed
            F, S = self.model.discrete(X[:-1].T, U.T, z[L.ia], substeps, jacobian=True, wrt_alpha=False)
        if not (np.isfinite(F).all() and np.isfinite(S).all()):
            return None
        slip = self.model.slip_angles(X[:-1], U, jacobian=True) if L.slip else None
        return F, S, slip

    def solve_qp(self, z, prep: Preparation, lin, warm: bool = False):
        """One QP about the iterate ``z`` with the track linearization ``lin``: (QpResult, the new
        plan), or (None, z) if the linearization is not finite."""
        got = self.linearize(z, prep.substeps)
        if got is None:
            return None, z
        qp = self.qp.build(z, prep, lin, *got)
        result = self.qp_solver.solve(qp, warm=warm and self.rti.warm_multipliers)
        return result, self.qp.step(z, result.z, result.e)

    def run(self, z, cold: bool, prep: Preparation):
        sol, z = self._run(z, cold, prep)
        if cold:  # the warm QPs after a cold start begin afresh (PIQP's scaling from their first QP),
            self.qp_solver.reset()  # whether the cold start was computed or taken from a ColdStartMemo
        return sol, z

    def _run(self, z, cold: bool, prep: Preparation):
        rti, L = self.rti, self.layout
        n_iter = max(1, rti.cold_iterations if cold else rti.iterations)
        lin = prep.linearization
        result, residual, best, qp_lin = None, np.inf, None, lin
        it = 0
        for it in range(n_iter + rti.extra_iterations):
            if it > 0 and rti.relinearize_track:
                lin = linearize_track(self.track, self.settings.weights, prep.band_margin, z[L.ith])
            r, z_new = self.solve_qp(z, prep, lin, warm=it > 0 and not cold)
            if r is None:
                if result is None:
                    return MpccSolution.failure(self.safe_input(prep.x0), L.N, 0.0, "non-finite linearization"), z
                break  # keep the last QP's plan
            result, qp_lin = r, lin
            if not (r.solved and np.isfinite(z_new).all()):
                return self._solution(r, z_new, z, cold, it + 1, prep, qp_lin), z_new
            z, z_old = z_new, z
            if it + 1 >= n_iter:
                # done unless the plan breaks the nonlinear dynamics: then re-linearize about it (an
                # extra SQP iteration), at most extra_iterations times, keeping the better plan
                previous, residual = residual, self.residual(z, prep.substeps)
                if best is not None and residual >= previous:
                    result, z, residual, z_old, qp_lin = best
                    break
                best = (result, z, residual, z_old, qp_lin)
                if residual <= rti.max_residual:
                    break
            elif float(np.max(np.abs(z[self._state_input_index] - z_old[self._state_input_index]))) < rti.step_tol:
                residual = None
                break
        return self._solution(result, z, z_old, cold, it + 1, prep, qp_lin, residual), z

    def _solution(self, result, z, zbar, cold, solves, prep, lin, residual=None):
        """The MpccSolution of the plan ``z``, the answer of the QP ``result`` about ``zbar``."""
        if residual is None:
            residual = self.residual(z, prep.substeps)
        ok = result.solved and bool(np.isfinite(z).all())
        status = {SOLVED: "SolutionFound", ITERATION_LIMIT: "IterationLimit"}.get(result.status, result.status)
        if ok and residual > self.rti.max_residual:
            ok, status = False, status + f"(dynamics residual {residual:.2g})"
        if (not ok and result.status == ITERATION_LIMIT and self.settings.accept_feasible_iterate
                and np.isfinite(z).all() and residual <= self.settings.feasibility_tol
                and result.qp.violation(result.z, result.e) <= self.settings.feasibility_tol):
            ok, status = True, status + "(feasible iterate)"
        cost = self.qp.cost(result.qp, zbar, lin) + result.objective() if ok else float("nan")
        return self.plan_solution(z, ok, status, cold, solves, residual, cost)


class NlpStrategy(SolveStrategy):
    """The full NLP with SNOPT or IPOPT.  On the lean path (``NlpOptions.qp_warm_start`` > 0) a
    warm solve first runs that many QPs of :attr:`qp` (an :class:`RtiStrategy` of the same settings
    and model, from the same :class:`Preparation`) and starts from the last QP plan; SNOPT then
    runs passes capped at ``warm_major_iterations`` major iterations, stopping at the first
    success, then one uncapped pass."""

    name = "nlp"

    def __init__(self, settings, layout, model, track, safe_input):
        super().__init__(settings, layout, model, track, safe_input)
        s = settings
        self.program = MpccProgram(s, model)
        self.name = s.solver
        self.cold_solves = max(1, s.cold.iterations)
        self.solver = self._make_solver()
        if self.solver is not None:
            self.solver_id = self.solver.solver_id()
            self.options_dict = default_solver_options(s.solver)
            self.options_dict.update(s.solver_options or {})
            self.options = self.solver_options_with()
        else:  # a backend that solves the NLP itself
            self.solver_id, self.options_dict, self.options = None, {}, None
        #: the lean path's warm-start QPs (None: the NLP from the shifted plan)
        self.qp = RtiStrategy(s.qp_settings(), layout, model, track, safe_input) if s.qp_warm_start > 0 else None
        #: SNOPT options of the capped passes
        self.capped_options = []
        if self.qp is not None and s.solver == "snopt" and self.solver is not None:
            self.capped_options = [self.solver_options_with(**{"Major iterations limit": cap})
                                   for cap in s.nlp.warm_major_iterations]

    def _make_solver(self):
        """The Drake NLP solver (None in a backend that solves the NLP itself)."""
        return make_solver(self.settings.solver)

    def solver_options_with(self, **changes) -> SolverOptions:
        """Drake SolverOptions of :attr:`options_dict` with ``changes`` on top."""
        options = SolverOptions()
        for k, v in {**self.options_dict, **changes}.items():
            options.SetOption(self.solver_id, k, v)
        return options

    @property
    def solver_options(self) -> dict:
        """The options (name: value) the solver runs with."""
        return dict(self.options_dict)

    def set_solver_option(self, name: str, value) -> None:
        self.options_dict[name] = value
        self.options.SetOption(self.solver_id, name, value)
        if name != "Major iterations limit":
            for o in self.capped_options:
                o.SetOption(self.solver_id, name, value)

    def warm_start(self, z, prep: Preparation):
        """The lean path's start: the last plan of the QPs about the prepared guess ``z``, or None
        (no QPs, or they failed)."""
        if self.qp is None or prep is None:
            return None
        qsol, zq = self.qp.run(z.copy(), cold=False, prep=prep)
        return zq if qsol.success and np.isfinite(zq).all() else None

    def run(self, z, cold: bool, prep: Preparation):
        self.program.prepare(z, prep)
        start = None if cold else self.warm_start(z, prep)
        return self.solve_nlp(z, cold, start)

    def solution(self, result, z, cold, solves, max_residual=None):
        """The MpccSolution of the plan ``z`` (``result``: the solver's); a dynamics residual above
        ``max_residual`` is a failure."""
        p = self.program
        finite = bool(np.isfinite(z).all())
        ok = bool(result.is_success()) and finite
        status = result.get_solution_result().name
        residual = self.residual(z, p.substeps)
        if max_residual is not None and ok and residual > max_residual:
            ok, status = False, status + f"(dynamics residual {residual:.2g})"
        if (not ok and self.settings.accept_feasible_iterate and finite
                and result.get_solution_result() == SolutionResult.kIterationLimit and p.is_feasible(z)):
            ok, status = True, status + "(feasible iterate)"
        cost = float("nan")
        if ok:  # the solver's objective is the program's cost at z (EvalBindings costs ~0.6 ms)
            cost = float(result.get_optimal_cost())
            if not np.isfinite(cost):
                cost = p.cost(z)
        return self.plan_solution(z, ok, status, cold, solves, residual, cost), z

    def solve_nlp(self, guess, cold, start=None):
        """The NLP from ``guess`` (prepared), or from ``start`` (the QPs' plan): then first the
        passes capped at ``warm_major_iterations``, accepted if successful, else continued from
        their iterate with the full options."""
        p = self.program
        p.gradient_evaluations = 0
        if start is not None and self.capped_options:
            z = start
            for i, options in enumerate(self.capped_options + [self.options]):
                result = self.solver.Solve(p.prog, z, options)
                sol, z = self.solution(result, result.GetSolution(), cold, i + 1)
                if sol.success or not np.isfinite(z).all():
                    break
        else:
            result = self.solver.Solve(p.prog, guess if start is None else start, self.options)
            sol, z = self.solution(result, result.GetSolution(), cold, 1)
        sol.iterations = p.gradient_evaluations
        return sol, z
