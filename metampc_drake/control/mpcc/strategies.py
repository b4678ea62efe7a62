"""How a prepared MPCC program is solved (paper §4.2; docs/mpcc.md, "Solvers"): one interface,
:class:`SolveStrategy`, with the real-time iteration (:class:`RtiStrategy`: sequential convex QPs
with the dynamics linearized about the iterate) and the NLP (:class:`NlpStrategy`: SNOPT or IPOPT
on the full program, warm-started on the lean path by the QPs of an RTI strategy over an RTI
program of the same settings and model).  Every strategy returns an :class:`MpccSolution`; a
failure is reported, never raised.
"""

from __future__ import annotations

import numpy as np
from pydrake.solvers import ClarabelSolver, OsqpSolver, SolutionResult, SolverOptions

from ...models.track import Track
from ..solution import MpccSolution, make_solver
from .contouring import linearize_track
from .guesses import Preparation
from .program import MpccProgram
from .settings import default_solver_options
from .sparse_qp import DeviationQp
from .stage_qp import StageQp

#: the RTI backends that solve the program's own arrays, by ``RtiOptions.qp_solver``
DIRECT_QP = {"piqp": DeviationQp, "riccati": StageQp}

__all__ = ["SolveStrategy", "RtiStrategy", "NlpStrategy"]


class SolveStrategy:
    """Solves the prepared ``program`` from a plan: :meth:`run` ``(z, cold, prep) -> (MpccSolution, z)``.

    ``cold_solves``: solves of a cold start (each re-linearizing the track about the last answer);
    ``setup_s``: seconds of one-off set-up spent in the current solve call (left out of its
    ``solve_ms``; the controller resets it).  ``solver``, ``solver_id``, ``options`` (SolverOptions)
    are the Drake solver and options the strategy calls."""

    name = ""

    def __init__(self, program: MpccProgram, track: Track, safe_input):
        self.program = program
        self.track = track
        self.safe_input = safe_input
        self.settings = program.settings
        self.setup_s = 0.0
        self.cold_solves = 1

    def _set_options(self, solver_name: str, qp_solver: str):
        self.solver_id = self.solver.solver_id()
        self.options_dict = default_solver_options(solver_name, qp_solver)
        self.options_dict.update(self.settings.solver_options or {})
        self.options = self.solver_options_with()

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

    def run(self, z, cold: bool, prep: Preparation | None = None):
        raise NotImplementedError

    def solution(self, result, z, cold, solves, residual=None, max_residual=None):
        """The MpccSolution of the plan ``z`` (``result``: the solver's); ``residual``: its dynamics
        residual if known; a residual above ``max_residual`` is a failure."""
        p = self.program
        N = p.N
        X = z[p.ix].reshape(N + 1, 6)
        U = z[p.iu].reshape(N, 2)
        finite = bool(np.isfinite(z).all())
        ok = bool(result.is_success()) and finite
        status = result.get_solution_result().name
        if residual is None or not np.isfinite(residual):
            residual = float(np.max(np.abs(p.dynamics_residual(z)))) if finite else float("inf")
        if max_residual is not None and ok and residual > max_residual:
            ok, status = False, status + f"(dynamics residual {residual:.2g})"
        if (not ok and self.settings.accept_feasible_iterate and np.isfinite(z).all()
                and result.get_solution_result() == SolutionResult.kIterationLimit
                and p.is_feasible(z)):
            ok, status = True, status + "(feasible iterate)"
        cost = float("nan")
        if ok:  # the solver's objective is the program's cost at z (EvalBindings costs ~0.6 ms)
            cost = float(result.get_optimal_cost())
            if not np.isfinite(cost):
                cost = p.cost(z)
        sol = MpccSolution(U[0].copy(), U, X, ok, 0.0, theta=z[p.ith], vs=z[p.ivs],
                           slack=z[p.isl], cost=cost, status=status, solves=solves, iterations=solves,
                           cold=cold, dynamics_residual=residual)
        return sol, z


class RtiStrategy(SolveStrategy):
    """Sequential QP with the exact (convex quadratic) cost Hessian and the dynamics linearized
    about the current iterate (Clarabel or OSQP): ``RtiOptions.iterations`` QPs
    (``cold_iterations`` on a cold start), stopping early once a step moves no state or input by
    more than ``step_tol``; a plan whose nonlinear dynamics residual exceeds ``max_residual`` fails."""

    name = "rti"

    def __init__(self, program: MpccProgram, track: Track, safe_input):
        if not program.linearized:
            raise ValueError("the RTI strategy solves the linearized program")
        super().__init__(program, track, safe_input)
        self.rti = rti = self.settings.rti
        self._state_input_index = None  #: the plan's state and input entries (for the step test)
        #: the backend on the program's own arrays (qp_solver "piqp" or "riccati")
        self.direct = None
        if rti.qp_solver in DIRECT_QP:
            self.solver = self.solver_id = self.options = None
            self.options_dict = default_solver_options("rti", rti.qp_solver)
            self.options_dict.update(self.settings.solver_options or {})
            self.direct = DIRECT_QP[rti.qp_solver](program, self.options_dict)
            program.mirror_slip_rows = False  # the QP reads program.slip_data, not the bindings
            return
        self.solver = ClarabelSolver() if rti.qp_solver == "clarabel" else OsqpSolver()
        if not self.solver.available() or not self.solver.enabled():
            raise RuntimeError(f"QP solver {rti.qp_solver!r} is not available in this Drake build")
        self._set_options("rti", rti.qp_solver)

    def set_solver_option(self, name: str, value) -> None:
        if self.direct is None:
            return super().set_solver_option(name, value)
        self.options_dict[name] = value
        self.direct = type(self.direct)(self.program, self.options_dict)

    def solve_qp(self, z, warm: bool = False):
        """One QP about the iterate ``z`` (dynamics linearized there): its result and plan;
        ``warm``: the step's QP after another (a backend may start from that one's multipliers)."""
        p = self.program
        if self.direct is not None:
            result = self.direct.solve(z, warm and self.rti.warm_multipliers)
            return result, z + result.GetSolution()
        if not p.deviation:
            result = self.solver.Solve(p.prog, z, self.options)
            return result, result.GetSolution()
        p.write_deviation(z)
        result = self.solver.Solve(p.prog, np.zeros(p.num_vars), self.options)
        return result, z + result.GetSolution()

    def _largest_step(self, z_old, z) -> float:
        """The largest change of a state or input from ``z_old`` to ``z``."""
        p = self.program
        if self._state_input_index is None:
            self._state_input_index = np.concatenate([p.ix, p.iu])
        idx = self._state_input_index
        return float(np.max(np.abs(z[idx] - z_old[idx])))

    def run(self, z, cold: bool, prep: Preparation | None = None):
        sol, z = self._run(z, cold)
        if cold and self.direct is not None:
            # the warm QPs after a cold start begin with a fresh PIQP set-up (its scaling from their
            # first QP), whether the cold start was computed or taken from a ColdStartMemo
            self.direct.reset()
        return sol, z

    def _run(self, z, cold: bool):
        p, rti = self.program, self.rti
        n_iter = max(1, rti.cold_iterations if cold else rti.iterations)
        result = None
        residual, best = np.inf, None
        for it in range(n_iter + rti.extra_iterations):
            if it > 0 and rti.relinearize_track:
                p.set_linearization(linearize_track(self.track, self.settings.weights, p.band_margin, z[p.ith]))
            if not p.linearize_dynamics(z):
                if result is None:
                    x0 = z[p.ix[:6]]
                    return MpccSolution.failure(self.safe_input(x0), p.N, 0.0, "non-finite linearization"), z
                break  # keep the last QP's plan (judged by solution())
            result, z_new = self.solve_qp(z, warm=it > 0 and not cold)
            if (not rti.soft_steps
                    and result.get_solution_result() == SolutionResult.kInfeasibleConstraints):
                # the measured state is off the plan by more than a step: solve again with the
                # step bounds soft (slack at the track slack's penalty weights)
                p.soften_step_boxes(True)
                result, z_new = self.solve_qp(z)
                p.soften_step_boxes(False)
            if not (result.is_success() and np.isfinite(z_new).all()):
                return self.solution(result, z_new, cold, it + 1, max_residual=rti.max_residual)
            z, z_old = z_new, z
            if it + 1 >= n_iter:
                # done unless the plan breaks the nonlinear dynamics: then re-linearize about
                # it (an extra SQP iteration), at most extra_iterations times
                previous, residual = residual, float(np.max(np.abs(p.dynamics_residual(z))))
                if residual >= previous:  # the extra iteration did not help: keep the better plan
                    result, z, residual = best
                    break
                best = (result, z, residual)
                if residual <= rti.max_residual:
                    break
            elif self._largest_step(z_old, z) < rti.step_tol:
                residual = None
                break
        return self.solution(result, z, cold, it + 1, residual, max_residual=rti.max_residual)


class NlpStrategy(SolveStrategy):
    """The full NLP with SNOPT or IPOPT.  On the lean path (``NlpOptions.qp_warm_start`` > 0) a
    warm solve first runs that many QPs of :attr:`qp` (an :class:`RtiStrategy` over an RTI program
    of the same settings and model, prepared with the same :class:`Preparation`) and starts from
    the last QP plan; SNOPT then runs passes capped at ``warm_major_iterations`` major iterations,
    stopping at the first success, then one uncapped pass."""

    name = "nlp"

    def __init__(self, program: MpccProgram, track: Track, safe_input):
        if program.linearized:
            raise ValueError("the NLP strategy solves the nonlinear program")
        super().__init__(program, track, safe_input)
        s = self.settings
        self.name = s.solver
        self.cold_solves = max(1, s.cold.iterations)
        self.solver = self._make_solver()
        if self.solver is not None:
            self._set_options(s.solver, s.rti.qp_solver)
        else:  # a backend that solves the NLP itself
            self.solver_id, self.options_dict, self.options = None, {}, None
        #: the lean path's warm-start QPs (None: the NLP from the shifted plan)
        self.qp = None
        if s.qp_warm_start > 0:
            qp_program = MpccProgram(s.qp_settings(), program.model, linearized=True)
            self.qp = RtiStrategy(qp_program, track, safe_input)
        #: SNOPT options of the capped passes
        self.capped_options = []
        if self.qp is not None and s.solver == "snopt" and self.solver is not None:
            self.capped_options = [self.solver_options_with(**{"Major iterations limit": cap})
                                   for cap in s.nlp.warm_major_iterations]

    def _make_solver(self):
        """The Drake NLP solver (None in a backend that solves the NLP itself)."""
        return make_solver(self.settings.solver)

    def set_solver_option(self, name: str, value) -> None:
        super().set_solver_option(name, value)
        if name != "Major iterations limit":
            for o in self.capped_options:
                o.SetOption(self.solver_id, name, value)

    def warm_start(self, z, prep: Preparation):
        """The lean path's start: the last plan of the QPs about the prepared guess ``z``, or None
        (no QPs, or they failed)."""
        if self.qp is None or prep is None:
            return None
        q = self.qp.program
        zq = np.zeros(q.num_vars)
        zq[:self.program.num_core_vars] = z[:self.program.num_core_vars]
        q.prepare(zq, prep)
        qsol, zq = self.qp.run(zq, cold=False)
        if qsol.success and np.isfinite(zq).all():
            start = z.copy()  # (the NLP's own variables beyond the shared ones: from the guess)
            start[:self.program.num_core_vars] = zq[:self.program.num_core_vars]
            return start
        return None

    def run(self, z, cold: bool, prep: Preparation | None = None):
        start = None if cold else self.warm_start(z, prep)
        return self.solve_nlp(z, cold, start)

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
