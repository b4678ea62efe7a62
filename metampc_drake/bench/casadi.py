"""The MPCC's NLP solved by CasADi + IPOPT with its exact Hessian: a solve strategy of the same
interface as the Drake ones (paper §4.2; a benchmark reference, docs/mpcc.md, "Solvers").

:class:`CasadiStrategy` reads the numbers the Drake program holds at each solve (bounding boxes,
the contouring/lag costs and band rows updated in place) and hands them to CasADi's
``nlpsol("ipopt")`` as bounds and parameters, with the dynamics ``x_{k+1} − RK4_M(x_k, u_k, α)``
written symbolically (Pacejka features; one CasADi solver per substep count M, built lazily).
Everything else (plan layout, guesses, preparation, the lean path's warm-start QPs, failure rules)
is the Drake MPCC's.  IPOPT runs with CasADi's defaults, printing off; with IPOPT's warm start
(:data:`WARM_START_IPOPT_OPTIONS`) each warm solve also starts from the previous solve's bound and
constraint multipliers, shifted one stage like the plan.  ``casadi`` is an optional dependency
(``pip install metampc_drake[bench]``), imported when a strategy is built.
"""

from __future__ import annotations

import time
from functools import partial

import numpy as np
from pydrake.solvers import SolutionResult

from ..learning.pacejka import PacejkaFeatures
from ..models.race_car import PAPER_PARAMS
from ..control.solution import SolverResult
from ..control.mpcc.controller import Mpcc
from ..control.mpcc.settings import MpccSettings
from ..control.mpcc.strategies import NlpStrategy

__all__ = ["CasadiStrategy", "CasadiMpcc", "casadi_version", "DEFAULT_CASADI_IPOPT_OPTIONS",
           "WARM_START_IPOPT_OPTIONS"]

#: IPOPT options on top of CasADi's defaults (printing off only)
DEFAULT_CASADI_IPOPT_OPTIONS = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}
#: IPOPT's warm start (``casadi_options`` of ``metampc bench``'s ``casadi_ipopt_warm``): start from
#: the given primal and dual point with a small barrier parameter, barely pushed off the bounds,
#: and stop at ``tol`` = 1e-6
WARM_START_IPOPT_OPTIONS = {"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": 1e-4,
                            "ipopt.warm_start_bound_push": 1e-8, "ipopt.warm_start_mult_bound_push": 1e-8,
                            "ipopt.tol": 1e-6}


def casadi_version() -> str:
    import casadi
    return str(casadi.__version__)


def casadi_continuous(ca, model, x, u, a):
    """:func:`metampc_drake.models.race_car.bicycle_dynamics` of the feature model ``model`` (a
    :class:`~metampc_drake.control.mpcc.model.FeatureBicycle` of Pacejka features) in CasADi
    symbols, the same operations (pinned by tests/test_bench.py)."""
    p = model.params
    psi, vx, vy, om = x[2], x[3], x[4], x[5]
    T, d = u[0], u[1]
    vxs = vx if model.vx_min is None else ca.fmax(vx, model.vx_min)
    s_f = d - ca.atan2(vy + om * p.lf, vxs)
    s_r = -ca.atan2(vy - om * p.lr, vxs)
    ff, fr = model.features_front, model.features_rear
    Ff = ca.sin(ff.C * ca.atan(ff.B * s_f)) * a[0]
    Fr = ca.sin(fr.C * ca.atan(fr.B * s_r)) * a[1]
    Fx = (p.Cm1 - p.Cm2 * vx) * T - p.Cr0 - p.Cr2 * vx * vx
    c, s, cd, sd = ca.cos(psi), ca.sin(psi), ca.cos(d), ca.sin(d)
    return ca.vertcat(vx * c - vy * s, vx * s + vy * c, om,
                      (Fx - Ff * sd) / p.m + vy * om,
                      (Fr + Ff * cd) / p.m - vx * om,
                      (Ff * p.lf * cd - Fr * p.lr) / p.Iz)


class CasadiStrategy(NlpStrategy):
    """:class:`NlpStrategy` whose NLP solve is CasADi's IPOPT on the same problem (Pacejka tire
    features only).  ``casadi_options``: extra ``nlpsol`` options (e.g. ``{"ipopt.tol": 1e-6}``);
    ``build_s``: seconds spent constructing CasADi solvers so far (left out of ``solve_ms``).

    With ``ipopt.warm_start_init_point`` = ``yes`` a warm solve passes the multipliers
    (``lam_x0``, ``lam_g0``) of the previous successful solve: shifted one stage like the plan
    (:meth:`shift_multipliers`; ``shift_multipliers=False``: as they were); a cold solve, or one
    after a failure, starts from zero multipliers."""

    def __init__(self, settings, layout, model, track, safe_input, casadi_options=None, shift_multipliers: bool = True):
        import casadi  # noqa: F401  (optional dependency: fail here, not mid-race)
        for fm in (model.features_front, model.features_rear):
            if not isinstance(fm, PacejkaFeatures):
                raise ValueError("CasadiMpcc supports Pacejka tire features only")
        super().__init__(settings, layout, model, track, safe_input)
        self.setup_s = 0.0  #: set-up seconds of the current solve
        self.name = "casadi_ipopt"
        self.casadi_options = dict(DEFAULT_CASADI_IPOPT_OPTIONS)
        self.casadi_options.update(casadi_options or {})
        self.casadi_solvers = {}  #: substep count -> CasADi solver
        self.build_s = 0.0
        self.shifted_multipliers = bool(shift_multipliers)  #: pass them shifted one stage
        self.multipliers = None  #: (lam_x, lam_g) of the last successful warm-startable solve
        self._collect_program_data()

    def _make_solver(self):
        return None  # no Drake NLP solver: CasADi solves

    @property
    def solver_options(self) -> dict:
        return dict(self.casadi_options)

    def set_solver_option(self, name: str, value) -> None:
        self.casadi_options[name] = value
        self.casadi_solvers.clear()

    @property
    def warm_starts_multipliers(self) -> bool:
        return self.casadi_options.get("ipopt.warm_start_init_point") == "yes"

    def shift_multipliers(self, lam_x, lam_g):
        """The multipliers of a plan shifted by one stage (as :func:`guesses.shift` shifts the
        plan): per stage-major block (states, θ, inputs, v_θ, slacks; the dynamics, the linear
        rows and the band rows), the first stage dropped and the last repeated; α and u_prev,
        fixed by their bounds, keep theirs."""
        p = self.program
        N = p.N
        out_x = np.array(lam_x, dtype=float)
        for idx, per in ((p.ix, 6), (p.ith, 1), (p.iu, 2), (p.ivs, 1), (p.isl, 1)):
            v = out_x[idx]
            out_x[idx] = np.r_[v[per:], v[-per:]]
        out_g = np.array(lam_g, dtype=float)
        sizes = [6 * N] + [len(lb) for _, lb, _, _ in self._const_lin] + [2 * N]  # the order of g
        start = 0
        for n in sizes:
            if n % N == 0:  # one block of n / N rows per stage
                per = n // N
                v = out_g[start:start + n].copy()
                out_g[start:start + n] = np.r_[v[per:], v[-per:]]
            start += n
        return out_x, out_g

    # ------------------------------------------------------------------ program data
    def _collect_program_data(self):
        p = self.program
        prog = p.prog
        idx = lambda b: np.asarray(prog.FindDecisionVariableIndices(b.variables()))  # noqa: E731
        self._boxes = [(b.evaluator(), idx(b)) for b in prog.bounding_box_constraints()]
        err_vars = {tuple(np.asarray(prog.FindDecisionVariableIndices(
            [p.x[k, 0], p.x[k, 1], p.th[k]]))): k - 1 for k in range(1, p.N + 1)}
        trk_vars = {tuple(np.asarray(prog.FindDecisionVariableIndices(
            [p.x[k, 0], p.x[k, 1], p.sl[k - 1]]))): k - 1 for k in range(1, p.N + 1)}
        self._const_costs, self._err_idx = [], [None] * p.N
        for b in prog.quadratic_costs():
            i = idx(b)
            if tuple(i) in err_vars:
                self._err_idx[err_vars[tuple(i)]] = i
            else:
                e = b.evaluator()
                self._const_costs.append((np.array(e.Q()), np.array(e.b()), float(e.c()), i))
        self._const_lin, self._trk_idx = [], [None] * p.N
        for b in list(prog.linear_equality_constraints()) + list(prog.linear_constraints()):
            i = idx(b)
            if tuple(i) in trk_vars:
                self._trk_idx[trk_vars[tuple(i)]] = i
            else:
                e = b.evaluator()
                self._const_lin.append((np.array(e.GetDenseA()), np.array(e.lower_bound()),
                                        np.array(e.upper_bound()), i))
        if p.slip_max is not None:
            raise ValueError("the CasADi transcription has no slip-angle bound: use bounds.slip_max=None")
        if prog.generic_costs() or len(prog.generic_constraints()) != 1:
            raise RuntimeError("unexpected Drake program structure for the CasADi twin")

    def build_solver(self, M: int):
        """The CasADi ``nlpsol`` of the program with ``M`` RK4 substeps per stage."""
        import casadi as ca
        return ca.nlpsol(f"mpcc_M{M}", "ipopt", self.nlp(M), self.casadi_options)

    def nlp(self, M: int) -> dict:
        """The program with ``M`` RK4 substeps per stage in CasADi symbols: ``{"x": z, "p":
        parameters (:meth:`numbers`), "f": cost, "g": constraints}``."""
        import casadi as ca
        p = self.program
        N, nv = p.N, p.num_vars
        z = ca.SX.sym("z", nv)
        P = ca.SX.sym("p", 13 * N + 2 * N)  # per stage: Q (9), b (3), c (1); track normal (2)
        a = z[p.ia.tolist()]
        h = p.Ts / M
        xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 2)
        xn = xs
        f_ = partial(casadi_continuous, ca, p.model)
        for _ in range(M):
            k1 = f_(xn, us, a)
            k2 = f_(xn + 0.5 * h * k1, us, a)
            k3 = f_(xn + 0.5 * h * k2, us, a)
            k4 = f_(xn + h * k3, us, a)
            xn = xn + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        g = []
        for k in range(N):
            ix0 = p.ix[6 * k:6 * k + 6].tolist()
            ix1 = p.ix[6 * k + 6:6 * k + 12].tolist()
            iu = p.iu[2 * k:2 * k + 2].tolist()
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
        return {"x": z, "p": P, "f": f, "g": ca.vertcat(*g)}

    def numbers(self):
        """Bounds and parameters from the Drake program's current (updated in place) data."""
        p = self.program
        N = p.N
        lbx = np.full(p.num_vars, -np.inf)
        ubx = np.full(p.num_vars, np.inf)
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
            e = p.stage_costs[k]
            par[13 * k:13 * k + 9] = np.asarray(e.Q()).ravel(order="F")
            par[13 * k + 9:13 * k + 12] = e.b()
            par[13 * k + 12] = e.c()
            t = p.band_rows[k]
            par[13 * N + 2 * k:13 * N + 2 * k + 2] = t.GetDenseA()[0, :2]
            lbg.append(t.lower_bound())
            ubg.append(t.upper_bound())
        return lbx, ubx, par, np.concatenate(lbg), np.concatenate(ubg)

    def built(self, cache: dict, M: int, build):
        """``cache[M]``, built by ``build(M)`` on first use; the build time counts as set-up
        (``build_s``, ``setup_s``: left out of ``solve_ms``)."""
        if M not in cache:
            t0 = time.perf_counter()
            cache[M] = build(M)
            dt = time.perf_counter() - t0
            self.build_s += dt
            self.setup_s += dt
        return cache[M]

    def solve_nlp(self, guess, cold, start=None):
        """IPOPT (CasADi) from ``start`` (the lean path's QP plan) or the prepared ``guess``."""
        self.setup_s = 0.0
        M = int(self.program.substeps)
        solver = self.built(self.casadi_solvers, M, self.build_solver)
        lbx, ubx, par, lbg, ubg = self.numbers()
        x0 = np.clip(guess if start is None else start, lbx, ubx)
        warm = self.warm_starts_multipliers
        duals = {}
        if warm and not cold and self.multipliers is not None:
            lam_x, lam_g = self.multipliers
            if self.shifted_multipliers:
                lam_x, lam_g = self.shift_multipliers(lam_x, lam_g)
            if lam_x.shape == lbx.shape and lam_g.shape == lbg.shape:
                duals = {"lam_x0": lam_x, "lam_g0": lam_g}
        r = solver(x0=x0, p=par, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, **duals)
        stats = solver.stats()
        z = np.asarray(r["x"], dtype=float).ravel()
        ok = bool(stats.get("success", False))
        if warm:
            self.multipliers = ((np.asarray(r["lam_x"], dtype=float).ravel(),
                                 np.asarray(r["lam_g"], dtype=float).ravel()) if ok else None)
        rs = str(stats.get("return_status", ""))
        status = (SolutionResult.kSolutionFound if ok else
                  SolutionResult.kIterationLimit if "Maximum_Iterations" in rs or "Maximum_CpuTime" in rs
                  else SolutionResult.kSolverSpecificError)
        sol, z = self.solution(SolverResult(status, float(r["f"])), z, cold, 1)
        sol.iterations = int(stats.get("iter_count", 0))
        sol.setup_s = self.setup_s
        if not ok:
            sol.status += f"({rs})"
        return sol, z


def CasadiMpcc(track, front_features, rear_features, params=PAPER_PARAMS, settings=None,
               casadi_options=None, shift_multipliers: bool = True) -> Mpcc:
    """The :class:`Mpcc` of these arguments solved by :class:`CasadiStrategy` (default settings:
    the NLP without the lean path's warm-start QPs, i.e. CasADi's IPOPT from the shifted plan)."""
    settings = settings if settings is not None else MpccSettings(solver="snopt").replace(nlp={"qp_warm_start": 0})
    if settings.is_rti:
        raise ValueError("CasadiMpcc solves the NLP: settings.solver must be 'snopt' or 'ipopt'")
    return Mpcc(track, front_features, rear_features, params=params, settings=settings,
                backend=partial(CasadiStrategy, casadi_options=casadi_options,
                                shift_multipliers=shift_multipliers))
