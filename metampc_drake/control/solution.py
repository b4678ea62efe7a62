"""What an MPC solve returns, and the Drake NLP solver objects both MPCs use (paper §4).

:class:`MpcSolution` is the part :class:`~metampc_drake.systems.mpc_controller.MpcController`
reads (mountain car, §4.1); :class:`MpccSolution` adds the race car MPCC's plan (§4.2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.solvers import IpoptSolver, SnoptSolver, SolutionResult

__all__ = ["NLP_SOLVERS", "make_solver", "MpcSolution", "MpccSolution", "SolverResult"]

#: the Drake NLP solvers by name
NLP_SOLVERS = ("snopt", "ipopt")


def make_solver(name: str):
    """The Drake solver object for ``name`` ∈ NLP_SOLVERS; a clear error if unknown or unavailable."""
    if name not in NLP_SOLVERS:
        raise ValueError(f"unknown solver {name!r}; choose one of {', '.join(NLP_SOLVERS)}")
    solver = SnoptSolver() if name == "snopt" else IpoptSolver()
    if not solver.available() or not solver.enabled():
        raise RuntimeError(f"solver {name!r} is not available in this Drake build")
    return solver


class SolverResult:
    """What the MPCC's solve strategies read of a Drake MathematicalProgramResult, for a solver
    outside Drake (CasADi, PIQP): its status, optimal cost and solution.  ``cost`` may be a
    function of no arguments, evaluated on the first :meth:`get_optimal_cost` (most QPs' costs
    are never read)."""

    def __init__(self, status: SolutionResult, cost, x=None):
        self._status, self._cost, self._x = status, cost, x

    def is_success(self):
        return self._status == SolutionResult.kSolutionFound

    def get_solution_result(self):
        return self._status

    def get_optimal_cost(self):
        if callable(self._cost):
            self._cost = float(self._cost())
        return self._cost

    def GetSolution(self):
        return self._x


@dataclass
class MpcSolution:
    u: np.ndarray  #: input to apply now (nu,)
    U: np.ndarray  #: planned inputs (N,)
    X: np.ndarray  #: predicted states (N+1, 2)
    success: bool  #: the solver reported success
    solve_ms: float  #: wall time of the Solve call
    iterations: int = 0  #: solver iterations: gradient evaluations of the nonlinear dynamics (NLP), QPs (RTI)


@dataclass
class MpccSolution(MpcSolution):
    """:class:`MpcSolution` plus the MPCC's own plan."""

    theta: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: progress (N+1,)
    vs: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: virtual speed (N,)
    slack: np.ndarray = field(default_factory=lambda: np.zeros(0))  #: track slack (N,)
    cost: float = float("nan")
    status: str = ""  #: solver result ("SolutionFound", ...) of the last Solve
    solves: int = 0  #: number of Solve calls made
    cold: bool = False  #: the answer came from a cold start
    dynamics_residual: float = float("nan")  #: max |x_{k+1} − RK4(x_k, u_k)| of the plan
    setup_s: float = 0.0  #: one-off set-up inside the solve (a solver's first build), left out of solve_ms

    @classmethod
    def failure(cls, u_safe, N: int, solve_ms: float, status: str) -> "MpccSolution":
        """A failed solve without a plan: hold ``u_safe`` over the horizon."""
        return cls(u_safe, np.tile(u_safe, (N, 1)), np.full((N + 1, 6), np.nan), False, solve_ms,
                   status=status)
