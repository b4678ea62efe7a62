"""The same MPCC NLP written with CasADi and solved by IPOPT with its exact Hessian (benchmark only).

:class:`CasadiMpcc` is a :class:`~metampc_drake.control.mpcc.Mpcc` whose NLP solve (``_run``)
is replaced by CasADi's ``nlpsol("ipopt")``: everything else -- the decision vector and its
layout, the warm start (shifted plan), the cold start, θ re-projection, the track linearization,
the substep choice, the failure rules -- is the Drake class's own code.  Each solve reads the
numbers the Drake program holds at that moment (bounding boxes, the contouring/lag costs and
track rows updated in place) and hands them to CasADi as bounds and parameters, so both solve
exactly the same problem:

* dynamics: ``x_{k+1} − RK4_M(x_k, u_k, α) = 0``, written symbolically in CasADi (the same
  equations as :meth:`Mpcc.continuous`, Pacejka features ``φ(s) = sin(C atan(B s))``); one
  CasADi solver per substep count M (built lazily, cached);
* the linear constraints and quadratic costs of the Drake program, constant ones copied once,
  the per-stage ones (contouring/lag cost, track rows) as parameters.

IPOPT runs with CasADi's defaults (exact Hessian by CasADi's automatic differentiation, MUMPS,
``tol`` = 1e-8, ``mu_init`` = 0.1), primal warm start from the guess; only printing is off.
``casadi`` is an optional dependency (``pip install metampc_drake[bench]``, casadi 3.8.2) and is
imported only when a :class:`CasadiMpcc` is built.
"""

from __future__ import annotations

import time

import numpy as np
from pydrake.solvers import SolutionResult

from .mpcc import Mpcc
from ..features.pacejka import PacejkaFeatures

__all__ = ["CasadiMpcc", "casadi_version"]

#: IPOPT options on top of CasADi's defaults (printing off only)
DEFAULT_CASADI_IPOPT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}


def casadi_version() -> str:
    import casadi
    return str(casadi.__version__)


class _Result:
    """The part of a Drake MathematicalProgramResult that :meth:`Mpcc._pack` reads."""

    def __init__(self, success: bool, status: SolutionResult, cost: float):
        self._ok, self._status, self._cost = success, status, cost

    def is_success(self):
        return self._ok

    def get_solution_result(self):
        return self._status

    def get_optimal_cost(self):
        return self._cost


class CasadiMpcc(Mpcc):
    """:class:`Mpcc` (same arguments; Pacejka tire features only) solved by CasADi + IPOPT.

    ``casadi_options``: extra ``nlpsol`` options (e.g. ``{"ipopt.tol": 1e-6}``).
    """

    def __init__(self, track, front_features, rear_features, casadi_options=None, **kwargs):
        import casadi  # noqa: F401  (optional dependency: fail here, not mid-race)
        for fm in (front_features, rear_features):
            if not isinstance(fm, PacejkaFeatures):
                raise ValueError("CasadiMpcc supports Pacejka tire features only")
        kwargs.setdefault("qp_warm_start", 0)  # no SQP warm start (CasADi solves the NLP itself)
        kwargs["solver"] = "snopt"  # the Drake NLP layout (no RTI rows); SNOPT itself is never called
        super().__init__(track, front_features, rear_features, **kwargs)
        self.solver_name = "casadi_ipopt"
        self.casadi_options = dict(DEFAULT_CASADI_IPOPT_OPTIONS)
        self.casadi_options.update(casadi_options or {})
        self._casadi_solvers = {}
        self._collect_program_data()

    # ------------------------------------------------------------------ program data
    def _collect_program_data(self):
        prog = self.prog
        idx = lambda b: np.asarray(prog.FindDecisionVariableIndices(b.variables()))  # noqa: E731
        self._boxes = [(b.evaluator(), idx(b)) for b in prog.bounding_box_constraints()]
        err_vars = {tuple(np.asarray(prog.FindDecisionVariableIndices(
            [self.x[k, 0], self.x[k, 1], self.th[k]]))): k - 1 for k in range(1, self.N + 1)}
        trk_vars = {tuple(np.asarray(prog.FindDecisionVariableIndices(
            [self.x[k, 0], self.x[k, 1], self.sl[k - 1]]))): k - 1 for k in range(1, self.N + 1)}
        self._const_costs, self._err_idx = [], [None] * self.N
        for b in prog.quadratic_costs():
            i = idx(b)
            if tuple(i) in err_vars:
                self._err_idx[err_vars[tuple(i)]] = i
            else:
                e = b.evaluator()
                self._const_costs.append((np.array(e.Q()), np.array(e.b()), float(e.c()), i))
        self._const_lin, self._trk_idx = [], [None] * self.N
        for b in list(prog.linear_equality_constraints()) + list(prog.linear_constraints()):
            i = idx(b)
            if tuple(i) in trk_vars:
                self._trk_idx[trk_vars[tuple(i)]] = i
            else:
                e = b.evaluator()
                self._const_lin.append((np.array(e.GetDenseA()), np.array(e.lower_bound()),
                                        np.array(e.upper_bound()), i))
        if prog.generic_costs() or len(prog.generic_constraints()) != 1:
            raise RuntimeError("unexpected Drake program structure for the CasADi twin")

    # ------------------------------------------------------------------ CasADi model
    def _casadi_continuous(self, ca, x, u, a):
        """:meth:`Mpcc.continuous` in CasADi symbols (Pacejka features)."""
        p = self.params
        psi, vx, vy, om = x[2], x[3], x[4], x[5]
        T, d = u[0], u[1]
        vxs = vx if self.vx_min is None else ca.fmax(vx, self.vx_min)
        s_f = d - ca.atan2(vy + om * p.lf, vxs)
        s_r = -ca.atan2(vy - om * p.lr, vxs)
        ff, fr = self.features_front, self.features_rear
        Ff = ca.sin(ff.C * ca.atan(ff.B * s_f)) * a[0]
        Fr = ca.sin(fr.C * ca.atan(fr.B * s_r)) * a[1]
        Fx = (p.Cm1 - p.Cm2 * vx) * T - p.Cr0 - p.Cr2 * vx * vx
        c, s, cd, sd = ca.cos(psi), ca.sin(psi), ca.cos(d), ca.sin(d)
        return ca.vertcat(vx * c - vy * s, vx * s + vy * c, om,
                          (Fx - Ff * sd) / p.m + vy * om,
                          (Fr + Ff * cd) / p.m - vx * om,
                          (Ff * p.lf * cd - Fr * p.lr) / p.Iz)

    def _build_solver(self, M: int):
        import casadi as ca
        N, nv = self.N, self.num_vars
        z = ca.SX.sym("z", nv)
        P = ca.SX.sym("p", 13 * N + 2 * N)  # per stage: Q (9), b (3), c (1); track normal (2)
        a = z[self._ia.tolist()]
        h = self.Ts / M
        xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 2)
        xn = xs
        for _ in range(M):
            k1 = self._casadi_continuous(ca, xn, us, a)
            k2 = self._casadi_continuous(ca, xn + 0.5 * h * k1, us, a)
            k3 = self._casadi_continuous(ca, xn + 0.5 * h * k2, us, a)
            k4 = self._casadi_continuous(ca, xn + h * k3, us, a)
            xn = xn + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        g = []
        for k in range(N):
            ix0 = self._ix[6 * k:6 * k + 6].tolist()
            ix1 = self._ix[6 * k + 6:6 * k + 12].tolist()
            iu = self._iu[2 * k:2 * k + 2].tolist()
            g.append(z[ix1] - ca.substitute(xn, ca.vertcat(xs, us), ca.vertcat(z[ix0], z[iu])))
        f = 0
        for Q, b, c, i in self._const_costs:
            zi = z[i.tolist()]
            f += 0.5 * ca.dot(zi, ca.mtimes(ca.DM(Q), zi)) + ca.dot(ca.DM(b), zi) + c
        for A, _, _, i in self._const_lin:
            g.append(ca.mtimes(ca.DM(A), z[i.tolist()]))
        for k in range(N):
            q = P[13 * k:13 * k + 13]
            zi = z[self._err_idx[k].tolist()]
            Q = ca.reshape(q[:9], 3, 3)
            f += 0.5 * ca.dot(zi, ca.mtimes(Q, zi)) + ca.dot(q[9:12], zi) + q[12]
            nk = P[13 * N + 2 * k:13 * N + 2 * k + 2]
            zt = z[self._trk_idx[k].tolist()]
            pos = nk[0] * zt[0] + nk[1] * zt[1]
            g.append(ca.vertcat(pos - zt[2], pos + zt[2]))
        nlp = {"x": z, "p": P, "f": f, "g": ca.vertcat(*g)}
        return ca.nlpsol(f"mpcc_M{M}", "ipopt", nlp, self.casadi_options)

    # ------------------------------------------------------------------ solve
    def _numbers(self):
        """Bounds and parameters from the Drake program's current (updated in place) data."""
        N = self.N
        lbx = np.full(self.num_vars, -np.inf)
        ubx = np.full(self.num_vars, np.inf)
        for e, i in self._boxes:
            np.maximum.at(lbx, i, e.lower_bound())
            np.minimum.at(ubx, i, e.upper_bound())
        par = np.empty(15 * N)
        lbg = [np.zeros(6 * N)]
        ubg = [np.zeros(6 * N)]
        for A, lb, ub, _ in self._const_lin:
            lbg.append(lb)
            ubg.append(ub)
        for k in range(N):
            e = self._err_costs[k]
            par[13 * k:13 * k + 9] = np.asarray(e.Q()).ravel(order="F")
            par[13 * k + 9:13 * k + 12] = e.b()
            par[13 * k + 12] = e.c()
            t = self._track_cons[k]
            par[13 * N + 2 * k:13 * N + 2 * k + 2] = t.GetDenseA()[0, :2]
            lbg.append(t.lower_bound())
            ubg.append(t.upper_bound())
        return lbx, ubx, par, np.concatenate(lbg), np.concatenate(ubg)

    def solve(self, x0, alpha, guess=None):
        """:meth:`Mpcc.solve`; ``solve_ms`` leaves out the one-off construction of a CasADi
        solver for a new substep count (the analogue of building the Drake program), which
        is added up in ``build_s``."""
        self._build_in_call = 0.0
        sol, z = super().solve(x0, alpha, guess)
        sol.solve_ms -= 1e3 * self._build_in_call
        return sol, z

    build_s = 0.0  #: seconds spent constructing CasADi solvers so far
    _build_in_call = 0.0

    def _run(self, guess, cold):
        M = int(self.substeps)
        if M not in self._casadi_solvers:
            t0 = time.perf_counter()
            self._casadi_solvers[M] = self._build_solver(M)
            dt = time.perf_counter() - t0
            self.build_s += dt
            self._build_in_call += dt
        solver = self._casadi_solvers[M]
        lbx, ubx, par, lbg, ubg = self._numbers()
        x0 = np.clip(guess, lbx, ubx)
        r = solver(x0=x0, p=par, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = solver.stats()
        z = np.asarray(r["x"], dtype=float).ravel()
        ok = bool(stats.get("success", False))
        rs = str(stats.get("return_status", ""))
        status = (SolutionResult.kSolutionFound if ok else
                  SolutionResult.kIterationLimit if "Maximum_Iterations" in rs or "Maximum_CpuTime" in rs
                  else SolutionResult.kSolverSpecificError)
        sol, z = self._pack(_Result(ok, status, float(r["f"])), z, cold, 1)
        sol.iterations = int(stats.get("iter_count", 0))
        if not ok:
            sol.status += f"({rs})"
        return sol, z
