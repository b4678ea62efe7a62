"""A receding-horizon controller LeafSystem around an MPC problem object.

The problem (e.g. ``control.mountain_car_mpc.MountainCarMpc``) owns the MathematicalProgram; this
system only keeps what must live in the Context: the held input, the last plan (the warm start) and
solve statistics, and re-solves at a periodic discrete update (plus once at initialization, so the
first input exists before the plant's first step).

Problem protocol: ``num_vars``, ``nx``, ``nu``, ``num_features``, ``N``, ``shift(z)``,
``solve(x0, alpha, guess) -> (MpcSolution, z)`` (``guess=None``: a cold start of its choosing), ``inputs_of(z) -> (N, nu)``,
``states_of(z) -> (N+1, nx)``,
``safe_input(x0) -> (nu,)``; optionally ``uses_alpha_cov``, ``alpha_cov_size`` and
``set_alpha_cov(cov)`` (a problem that also takes the weights' posterior covariance).

Failure handling: when a solve fails (solver status, non-finite result or non-finite measurement),
the controller applies the next input of the shifted previous plan, keeps the shifted plan as the
warm start, and counts the failure; after N consecutive failures the plan has run out and it applies
``safe_input``.  The simulation always goes on.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

#: layout of the ``solve_stats`` output
STATS = ("solve_ms", "success", "failures", "solves", "consecutive_failures", "iterations")


class MpcController(LeafSystem):
    """Input ports ``state`` (nx), ``alpha`` (E) and, for a problem that ``uses_alpha_cov``,
    ``alpha_cov`` (``alpha_cov_size``; unconnected: none, non-finite: ignored); outputs ``control`` (nu), ``plan`` (the
    decision vector z), ``predicted_states`` ((N+1)·nx, the plan's predicted horizon, row-major)
    and ``solve_stats`` (see ``STATS``)."""

    def __init__(self, problem, period: float, offset: float = 0.0):
        super().__init__()
        self.problem = problem
        self.DeclareVectorInputPort("state", problem.nx)
        self.DeclareVectorInputPort("alpha", problem.num_features)
        #: the weights' posterior covariance, for a problem that uses it (a cautious MPCC)
        self._alpha_cov = (self.DeclareVectorInputPort("alpha_cov", problem.alpha_cov_size)
                           if getattr(problem, "uses_alpha_cov", False) else None)
        self._u = self.DeclareDiscreteState(problem.nu)
        self._plan = self.DeclareDiscreteState(problem.num_vars)
        self._stats = self.DeclareDiscreteState(BasicVector(np.zeros(len(STATS))))
        self.DeclareStateOutputPort("control", self._u)
        self.DeclareStateOutputPort("plan", self._plan)
        self.DeclareStateOutputPort("solve_stats", self._stats)
        self.DeclareVectorOutputPort("predicted_states", (problem.N + 1) * problem.nx, self._calc_predicted,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._plan)})
        self.DeclareInitializationDiscreteUpdateEvent(self._update)
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._update)

    def _calc_predicted(self, context, output):
        plan = context.get_discrete_state(self._plan).get_value()
        output.SetFromVector(np.asarray(self.problem.states_of(plan), dtype=float).ravel())

    def _update(self, context, discrete_state):
        problem = self.problem
        x = self.get_input_port(0).Eval(context)
        alpha = self.get_input_port(1).Eval(context)
        plan = context.get_discrete_state(self._plan).get_value()
        stats = context.get_discrete_state(self._stats).get_value().copy()
        have_plan = stats[3] > stats[2]  # at least one successful solve so far
        solve_ms, ok, iterations = 0.0, False, 0
        if self._alpha_cov is not None:
            cov = self._alpha_cov.Eval(context) if self._alpha_cov.HasValue(context) else None
            problem.set_alpha_cov(cov if cov is None or np.isfinite(cov).all() else None)
        if np.isfinite(x).all() and np.isfinite(alpha).all():
            guess = problem.shift(plan) if have_plan else None  # None: the problem's cold start
            sol, z = problem.solve(x, alpha, guess)
            solve_ms, ok, iterations = sol.solve_ms, sol.success, getattr(sol, "iterations", 0)
        if ok:
            u, new_plan, consecutive = sol.u, z, 0.0
        else:
            consecutive = stats[4] + 1
            new_plan = problem.shift(plan) if have_plan else plan
            if have_plan and consecutive < problem.N:
                u = problem.inputs_of(new_plan)[0]
            else:
                u = problem.safe_input(x)
        stats[:] = [solve_ms, float(ok), stats[2] + (not ok), stats[3] + 1, consecutive, iterations]
        discrete_state.get_mutable_vector(self._u).SetFromVector(np.atleast_1d(u))
        discrete_state.get_mutable_vector(self._plan).SetFromVector(new_plan)
        discrete_state.get_mutable_vector(self._stats).SetFromVector(stats)
