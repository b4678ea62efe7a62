"""How far the RTI's Clarabel QP is from its own optimum, per formulation and tolerance.

The RTI QP in the plan's variables (``RtiOptions(deviation=False)``) has an objective that, as
Clarabel sees it, leaves out the constants of the linearized contouring/lag costs (Σ c ≈ 1e5 on
the paper track), so it is ≈ −1e5 + O(1) and Clarabel's relative duality-gap test
(``tol_gap_rel``) is an absolute test of ≈ 1e5 · tol_gap_rel.  This script takes QPs along a
closed-loop lap of the ground-truth MPCC (N = 30, paper track, the model as plant, no noise)
and reports per setting: iterations, the QP cost above the exactly solved QP (``tol_gap`` 1e-9
with iterative refinement), the difference of the applied input from it, and the solve time.
The same QPs in deviation variables ``Δ = z − z̄`` (an O(1) objective) twice: as
``RtiOptions(deviation=True)`` writes them, and rebuilt here binding by binding (a second
implementation of the shift).

    python benchmarks/rti_qp_tolerance.py [--steps 150] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
from pydrake.solvers import MathematicalProgram, SolverOptions  # noqa: E402

from metampc_drake.control.mpcc import RTI_TIGHT_QP_OPTIONS, ground_truth_mpcc  # noqa: E402
from metampc_drake.models.tires import base_tire_pair  # noqa: E402
from metampc_drake.models.track import Track  # noqa: E402

EXACT = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "tol_ktratio": 1e-7,
         "iterative_refinement_enable": True}
SETTINGS = {
    "plan variables, defaults (gap 1e-5)": {},
    "plan variables, + iterative refinement": {"iterative_refinement_enable": True},
    "plan variables, RTI_TIGHT (gap 1e-6)": RTI_TIGHT_QP_OPTIONS,
    "plan variables, abs. gap 1e-5, rel. 1e-8": {"tol_gap_abs": 1e-5, "tol_gap_rel": 1e-8},
}


def deviation_program(prog, zbar):
    """The same QP in the variables Δ = z − z̄ (linear constraints and quadratic costs only)."""
    dev = MathematicalProgram()
    v = dev.NewContinuousVariables(prog.num_vars(), "d")
    for b in prog.GetAllConstraints():
        idx = np.asarray(prog.FindDecisionVariableIndices(b.variables()))
        e = b.evaluator()
        A = e.GetDenseA()
        shift = A @ zbar[idx]
        lb, ub = e.lower_bound() - shift, e.upper_bound() - shift
        if np.array_equal(lb, ub):
            dev.AddLinearEqualityConstraint(A, lb, v[idx])
        elif type(e).__name__ == "BoundingBoxConstraint":
            dev.AddBoundingBoxConstraint(lb, ub, v[idx])
        else:
            dev.AddLinearConstraint(A, lb, ub, v[idx])
    for b in prog.GetAllCosts():
        idx = np.asarray(prog.FindDecisionVariableIndices(b.variables()))
        e = b.evaluator()
        Q, q, c, zb = e.Q(), e.b(), e.c(), zbar[idx]
        dev.AddQuadraticCost(Q, q + Q @ zb, c + 0.5 * zb @ Q @ zb + q @ zb, v[idx], is_convex=True)
    return dev


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150, help="closed-loop steps whose QPs are measured")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    track, tires = Track.paper(), base_tire_pair()
    mpcc, alpha = ground_truth_mpcc(track, tires, horizon=30, solver="rti", rti_deviation=False)
    dev_mpcc, _ = ground_truth_mpcc(track, tires, horizon=30, solver="rti", rti_deviation=True)
    qp = mpcc.strategy  # the RTI strategy: its QP solver and options
    sid = qp.solver_id

    def options(extra):
        o = SolverOptions()
        for k, v in {**qp.solver_options, **extra}.items():
            o.SetOption(sid, k, v)
        return o

    opts = {name: options(extra) for name, extra in SETTINGS.items()}
    exact = options(EXACT)
    rows = {name: [] for name in [*SETTINGS, "deviation variables (Mpcc), defaults", "deviation variables, rebuilt"]}
    constants = []
    x = np.array([*track.position(0.0), float(track.heading(0.0)), 0.0, 0.0, 0.0])
    sol, z = mpcc.solve(x, alpha)
    for _ in range(args.steps):
        x = mpcc.step(x, sol.u, alpha)
        guess = mpcc.shift(z)
        zq = guess.copy()
        p = mpcc.program
        mpcc.prepare(zq, x, float(guess[p.ith[0]]), guess[p.iup], alpha)
        p.linearize_dynamics(zq)
        ref = qp.solver.Solve(mpcc.prog, zq, exact)
        u_ref, cost_ref = ref.GetSolution()[p.iu[:2]], ref.get_optimal_cost()
        constants.append(sum(b.evaluator().c() for b in mpcc.prog.GetAllCosts()))
        dev = deviation_program(mpcc.prog, zq)
        zd = guess.copy()
        dp = dev_mpcc.program
        dev_mpcc.prepare(zd, x, float(guess[dp.ith[0]]), guess[dp.iup], alpha)
        dp.linearize_dynamics(zd)
        dp.write_deviation(zd)
        cases = [(name, mpcc.prog, zq, o, 0.0) for name, o in opts.items()]
        defaults = opts["plan variables, defaults (gap 1e-5)"]
        cases.append(("deviation variables (Mpcc), defaults", dev_mpcc.prog, np.zeros(len(zq)), defaults, zd))
        cases.append(("deviation variables, rebuilt", dev, np.zeros(len(zq)), defaults, zq))
        for name, prog, start, o, offset in cases:
            t0 = time.perf_counter()
            r = qp.solver.Solve(prog, start, o)
            ms = 1e3 * (time.perf_counter() - t0)
            zs = r.GetSolution() + offset
            rows[name].append((r.get_solver_details().iterations, r.get_optimal_cost() - cost_ref,
                               float(np.max(np.abs(zs[p.iu[:2]] - u_ref))), ms))
        sol, z = mpcc.solve(x, alpha, guess)
    out = {"steps": args.steps, "N": mpcc.N, "median_cost_constant": float(np.median(constants)), "settings": {}}
    print(f"{args.steps} QPs of a lap, N = {mpcc.N}; median Σ cost constants {out['median_cost_constant']:.3g}")
    for name, r in rows.items():
        a = np.array(r)
        out["settings"][name] = {"iterations_median": float(np.median(a[:, 0])),
                                 "cost_above_optimum_median": float(np.median(a[:, 1])),
                                 "input_error_median": float(np.median(a[:, 2])),
                                 "input_error_max": float(np.max(a[:, 2])), "solve_ms_median": float(np.median(a[:, 3]))}
        s = out["settings"][name]
        print(f"{name:42s} iterations {s['iterations_median']:4.1f}  cost above optimum {s['cost_above_optimum_median']:.2e}"
              f"  |Δu0| median {s['input_error_median']:.2e} max {s['input_error_max']:.2e}  {s['solve_ms_median']:.2f} ms")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
