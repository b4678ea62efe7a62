"""The RTI's QPs solved by other QP solvers: is there a faster one for this problem? (issue 16)

Races the main job's controller in the races' configuration (MMPC on the unseen tire, RTI, N = 25,
the slip bound, 2 QPs per step, seed 0, one lap) and keeps every warm QP as Drake hands it to
Clarabel: the deviation-form QP (docs/mpcc.md, "RTI QP variables") read back from the
MathematicalProgram's bindings as sparse ``½ zᵀPz + qᵀz``, ``l ≤ Az ≤ u``, ``lb ≤ z ≤ ub``.  Each
QP is then solved again by every solver installed of ``clarabel`` (the same solver as Drake's,
from PyPI, called directly), ``piqp`` (a proximal interior point) and ``osqp`` (ADMM), at
tolerances comparable to the RTI's Clarabel options, and compared with Drake's answer: the
solver's own time, its iterations, and the largest difference in the plan and in the applied
input u_0.  Drake's own figures (``Solve`` wall time and Clarabel's ``solve_time``) come from the
race.  Not installed solvers are skipped (``pip install clarabel piqp osqp``).

    python benchmarks/rti_qp_solvers.py [--every 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402

from metampc_drake.control.mpcc import strategies  # noqa: E402
from metampc_drake.data import SHIPPED, data_path  # noqa: E402
from metampc_drake.experiments import race as exp  # noqa: E402
from metampc_drake.experiments.race_config import RaceConfig  # noqa: E402
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint  # noqa: E402

QPS = []


def sparse_qp(prog):
    """(P, q, A, l, u, lb, ub) of a MathematicalProgram of linear constraints and quadratic costs."""
    n = prog.num_vars()
    rows, cols, vals, q = [], [], [], np.zeros(n)
    for b in prog.quadratic_costs():
        idx = np.asarray(prog.FindDecisionVariableIndices(b.variables()))
        Q = np.asarray(b.evaluator().Q())
        i, j = np.nonzero(Q)
        rows.append(idx[i]), cols.append(idx[j]), vals.append(Q[i, j])
        q[idx] += b.evaluator().b()
    P = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    for b in prog.bounding_box_constraints():
        idx = np.asarray(prog.FindDecisionVariableIndices(b.variables()))
        lb[idx] = np.maximum(lb[idx], b.evaluator().lower_bound())
        ub[idx] = np.minimum(ub[idx], b.evaluator().upper_bound())
    blocks, lo, hi = [], [], []
    for b in list(prog.linear_constraints()) + list(prog.linear_equality_constraints()):
        idx = np.asarray(prog.FindDecisionVariableIndices(b.variables()))
        A = np.asarray(b.evaluator().GetDenseA())
        M = np.zeros((A.shape[0], n))
        M[:, idx] = A
        blocks.append(sp.csr_matrix(M)), lo.append(b.evaluator().lower_bound()), hi.append(b.evaluator().upper_bound())
    return P, q, sp.vstack(blocks).tocsc(), np.concatenate(lo), np.concatenate(hi), lb, ub


def record_qps(every: int):
    """Race the main job's controller, keeping every ``every``-th warm QP with Drake's answer."""
    solve_qp = strategies.RtiStrategy.solve_qp
    count = [0]

    def recording(self, z):
        t = time.perf_counter()
        result, z_new = solve_qp(self, z)
        wall = time.perf_counter() - t
        count[0] += 1
        if self.program.deviation and result.is_success() and count[0] % every == 0:
            QPS.append({"qp": sparse_qp(self.program.prog), "x": result.GetSolution(), "drake_ms": 1e3 * wall,
                        "clarabel_ms": 1e3 * result.get_solver_details().solve_time,
                        "iu0": self.program.iu[:2]})
        return result, z_new

    strategies.RtiStrategy.solve_qp = recording
    try:
        cfg = RaceConfig(solver="rti", laps=1, seed=0)
        track, tires = cfg.load_track(), cfg.plant_tires()
        model = feature_model_from_checkpoint(str(data_path(SHIPPED["race-car"]["mmpc"])))
        mpcc, alpha0 = exp.make_controller("mmpc", track, tires, settings=cfg.mpcc_settings(track), model=model)
        exp.simulate_race(track, tires, mpcc, alpha0, laps=1, seed=0)
    finally:
        strategies.RtiStrategy.solve_qp = solve_qp
    return QPS[len(QPS) // 10:]  # the launch's cold-start QPs aside


def all_rows(P, q, A, l, u, lb, ub):
    """The bounds as rows too: (P, q, [A; I], [l; lb], [u; ub]) keeping the finite ones."""
    n = P.shape[0]
    box = np.isfinite(lb) | np.isfinite(ub)
    return P, q, sp.vstack([A, sp.identity(n, format="csr")[box]]).tocsc(), np.r_[l, lb[box]], np.r_[u, ub[box]]


def solve_clarabel(qp):
    import clarabel
    P, q, A, l, u = all_rows(*qp)
    eq = l == u
    lo, up = np.isfinite(l) & ~eq, np.isfinite(u) & ~eq
    M = sp.vstack([A[eq], A[up], -A[lo]]).tocsc()
    b = np.r_[u[eq], u[up], -l[lo]]
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.tol_gap_abs, s.tol_gap_rel, s.tol_feas, s.tol_ktratio = 1e-5, 1e-5, 1e-6, 1e-4  # the RTI's
    s.iterative_refinement_enable = False
    cones = [clarabel.ZeroConeT(int(eq.sum())), clarabel.NonnegativeConeT(int(up.sum() + lo.sum()))]
    sol = clarabel.DefaultSolver(sp.triu(P).tocsc(), q, M, b, cones, s).solve()
    return np.asarray(sol.x), 1e3 * sol.solve_time, sol.iterations


def solve_piqp(qp):
    import piqp
    P, q, A, l, u = all_rows(*qp)
    eq = l == u
    solver = piqp.SparseSolver()
    solver.settings.verbose = False
    solver.settings.eps_abs = solver.settings.eps_rel = 1e-6
    solver.setup(sp.triu(P).tocsc(), q, A[eq].tocsc(), u[eq], A[~eq].tocsc(), l[~eq], u[~eq])
    t = time.perf_counter()
    solver.solve()
    return np.asarray(solver.result.x), 1e3 * (time.perf_counter() - t), solver.result.info.iter


def solve_osqp(qp):
    import osqp
    P, q, A, l, u = all_rows(*qp)
    m = osqp.OSQP()
    m.setup(sp.triu(P).tocsc(), q, A, l, u, verbose=False, eps_abs=1e-6, eps_rel=1e-6, max_iter=20000, polishing=True)
    t = time.perf_counter()
    r = m.solve()
    return np.asarray(r.x), 1e3 * (time.perf_counter() - t), r.info.iter


SOLVERS = {"clarabel": solve_clarabel, "piqp": solve_piqp, "osqp": solve_osqp}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--every", type=int, default=2, help="keep every k-th warm QP (default 2)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    qps = record_qps(args.every)
    out = {"qps": len(qps), "variables": int(qps[0]["qp"][0].shape[0]),
           "rows": int(qps[0]["qp"][2].shape[0]),
           "drake_solve_ms_median": float(np.median([d["drake_ms"] for d in qps])),
           "drake_clarabel_ms_median": float(np.median([d["clarabel_ms"] for d in qps])), "solvers": {}}
    for name, solve in SOLVERS.items():
        if importlib.util.find_spec(name) is None:
            out["solvers"][name] = "not installed"
            continue
        ms, iters, dz, du = [], [], [], []
        for d in qps:
            x, t, k = solve(d["qp"])
            ms.append(t), iters.append(k)
            dz.append(float(np.max(np.abs(x - d["x"])))), du.append(float(np.max(np.abs((x - d["x"])[d["iu0"]]))))
        out["solvers"][name] = {"ms_median": float(np.median(ms)), "ms_p95": float(np.percentile(ms, 95)),
                                "iterations_median": float(np.median(iters)),
                                "plan_difference_max": float(np.max(dz)), "plan_difference_median": float(np.median(dz)),
                                "u0_difference_max": float(np.max(du))}
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
