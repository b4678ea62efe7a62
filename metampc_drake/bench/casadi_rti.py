"""An SQP real-time iteration written in CasADi: a benchmark peer of :class:`RtiStrategy`
(paper §4.2; docs/mpcc.md, "RTI").

Each warm step solves one QP of the CasADi NLP of :class:`~.casadi.CasadiStrategy` about the
prepared shifted plan ``z̄``: the cost's own Hessian (the cost is quadratic, so this is the
Gauss-Newton Hessian: the constraints' curvature is left out), its gradient, and the
constraints linearized, ``lbg − g(z̄) ≤ J(z̄) Δ ≤ ubg − g(z̄)``, ``lbx − z̄ ≤ Δ ≤ ubx − z̄``, and
a trust region: the inputs' and the speeds' (v_x, v_y, ω) steps bounded by ``RtiOptions.step_u``
and ``step_x`` (hard bounds here; soft in the Drake RTI program).  The plan is ``z̄ + Δ``.  The QP
goes to a CasADi ``conic`` plugin (``qp_solver``; OSQP by default, at :data:`OSQP_OPTIONS`).  A
cold start (the first solve, and after failures) is IPOPT's converged NLP, as in
:class:`~.casadi.CasadiStrategy`; a plan whose nonlinear dynamics residual exceeds
``RtiOptions.max_residual`` fails.
"""

from __future__ import annotations

from functools import partial

import numpy as np
from pydrake.solvers import SolutionResult

from ..models.race_car import PAPER_PARAMS
from ..control.solution import SolverResult
from .casadi import CasadiStrategy
from ..control.mpcc.controller import Mpcc
from ..control.mpcc.settings import MpccSettings

__all__ = ["CasadiRtiStrategy", "CasadiRtiMpcc", "OSQP_OPTIONS"]

#: the ``conic`` options of the OSQP plugin when none are given: quiet, absolute and relative
#: tolerances 1e-4, at most 10000 ADMM iterations
OSQP_OPTIONS = {"osqp": {"verbose": False, "eps_abs": 1e-4, "eps_rel": 1e-4, "max_iter": 10000}}


class CasadiRtiStrategy(CasadiStrategy):
    """:class:`~.casadi.CasadiStrategy` whose warm solves are one QP (module docstring);
    ``qp_solver``: a CasADi ``conic`` plugin (``casadi.has_conic``), ``qp_options`` its options."""

    def __init__(self, settings, layout, model, track, safe_input, qp_solver: str = "osqp", qp_options=None,
                 casadi_options=None):
        super().__init__(settings, layout, model, track, safe_input, casadi_options=casadi_options)
        import casadi as ca
        if not ca.has_conic(qp_solver):
            raise ValueError(f"CasADi has no QP plugin {qp_solver!r}")
        self.name = f"casadi_rti_{qp_solver}"
        self.qp_solver = qp_solver
        if qp_options is None and qp_solver == "osqp":
            qp_options = OSQP_OPTIONS
        self.qp_options = {"print_time": False, "error_on_fail": False, **(qp_options or {})}
        self.qp_functions = {}  #: substep count -> (linearization Function, cost Function, conic)

    def build_qp(self, M: int):
        """The QP data about a plan (Hessian, gradient, g, J), the cost, and the ``conic`` of their sparsity."""
        import casadi as ca
        nlp = self.nlp(M)
        z, P, f, g = nlp["x"], nlp["p"], nlp["f"], nlp["g"]
        H, grad = ca.hessian(f, z)
        J = ca.jacobian(g, z)
        lin = ca.Function(f"qp_data_M{M}", [z, P], [H, grad, g, J])
        cost = ca.Function(f"cost_M{M}", [z, P], [f])
        qp = ca.conic(f"qp_M{M}", self.qp_solver, {"h": H.sparsity(), "a": J.sparsity()}, self.qp_options)
        return lin, cost, qp

    def qp_functions_of(self, M: int):
        """The QP functions of ``M`` substeps, built on first use (their set-up time is left out of ``solve_ms``)."""
        return self.built(self.qp_functions, M, self.build_qp)

    def run(self, z, cold: bool, prep=None):
        self.program.prepare(z, prep)
        self.setup_s = 0.0
        M = int(self.program.substeps)
        if cold:
            self.qp_functions_of(M)  # built with the cold start, not in the first warm step
            return super().run(z, cold, prep)  # IPOPT's converged NLP
        lin, cost, qp = self.qp_functions_of(M)
        lbx, ubx, par, lbg, ubg = self.numbers()
        z = np.clip(z, lbx, ubx)
        H, grad, gz, J = lin(z, par)
        gz = np.asarray(gz, dtype=float).ravel()
        dlb, dub = lbx - z, ubx - z
        iu = self.program.iu
        step = np.tile(self.settings.rti.step_u, self.program.N)  # the inputs' step bound (a trust region)
        dlb[iu], dub[iu] = np.maximum(dlb[iu], -step), np.minimum(dub[iu], step)
        ixv = self.program.ix.reshape(-1, 6)[1:, 3:].ravel()
        step = np.tile(self.settings.rti.step_x, self.program.N)
        dlb[ixv], dub[ixv] = np.maximum(dlb[ixv], -step), np.minimum(dub[ixv], step)
        r = qp(h=H, g=grad, a=J, lba=lbg - gz, uba=ubg - gz, lbx=dlb, ubx=dub)
        ok = bool(qp.stats().get("success", False))
        z_new = z + np.asarray(r["x"], dtype=float).ravel()
        status = SolutionResult.kSolutionFound if ok else SolutionResult.kSolverSpecificError
        f = float(cost(z_new, par)) if ok and np.isfinite(z_new).all() else float("nan")
        sol, z_new = self.solution(SolverResult(status, f), z_new, cold, 1,
                                   max_residual=self.settings.rti.max_residual)
        sol.setup_s = self.setup_s
        if not ok:
            sol.status += f"({qp.stats().get('return_status', '')})"
        return sol, z_new


def CasadiRtiMpcc(track, front_features, rear_features, params=PAPER_PARAMS, settings=None, qp_solver: str = "osqp",
                  qp_options=None) -> Mpcc:
    """The :class:`Mpcc` of these arguments solved by :class:`CasadiRtiStrategy` (default settings:
    the NLP settings without the lean path's warm-start QPs)."""
    settings = settings if settings is not None else MpccSettings(solver="snopt").replace(nlp={"qp_warm_start": 0})
    if settings.is_rti:
        raise ValueError("CasadiRtiMpcc runs on the NLP program: settings.solver must be 'snopt' or 'ipopt'")
    return Mpcc(track, front_features, rear_features, params=params, settings=settings,
                backend=partial(CasadiRtiStrategy, qp_solver=qp_solver, qp_options=qp_options))
