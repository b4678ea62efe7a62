"""Solve times of the generic learned-residual MPC on the cart-pole, against the same problem with a
derivative-free Python-callback dynamics constraint, side by side in one run.

The analytic MPC (``metampc_drake.control.learned.LearnedResidualMpc``: one vectorized constraint,
compiled symbolic Jacobians, declared sparsity) drives the MMPC closed loop on a held-out task
(online BLR from the shipped MMPC checkpoint, the experiment's noise and configuration).  At every
step the same program with its dynamics written as a user would without derivatives (one Python
constraint per stage, RK4 over the MultibodyPlant's ``ToAutoDiffXd()`` and the feature map on
AutoDiffXd scalars, so Drake differentiates the Python by forward-mode AutoDiff) is solved from the
same state, weights and warm start.  Both are timed around SNOPT's Solve; the control period is
T = 0.1 s.

    python benchmarks/learned_mpc_solve_times.py [--task 1] [--seed 0] [--steps 80] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
from pydrake.autodiffutils import AutoDiffXd  # noqa: E402

from metampc_drake.builders import make_simulator  # noqa: E402
from metampc_drake.builders.learned_mpc import build_learned_mpc_diagram  # noqa: E402
from metampc_drake.data import data_path  # noqa: E402
from metampc_drake.experiments import cart_pole as cp  # noqa: E402
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint  # noqa: E402
from metampc_drake.systems.cart_pole import task_context  # noqa: E402


def callback_variant(setup, problem):
    """``problem`` with its dynamics replaced by N per-stage Python callbacks without derivatives
    (evaluated on AutoDiffXd by Drake's SNOPT interface); the same variables, costs, bounds."""
    prog = problem.prog
    dyn = [b for b in prog.GetAllConstraints() if b.evaluator().get_description() == "dynamics"]
    prog.RemoveConstraint(dyn[0])
    plant = setup.plant
    contexts = {float: plant.CreateDefaultContext()}
    ad_plant = plant.ToAutoDiffXd()
    contexts[AutoDiffXd] = ad_plant.CreateDefaultContext()
    plants = {float: plant, AutoDiffXd: ad_plant}
    rm, h, nx, nu = problem.residual_model, problem.dt, problem.nx, problem.nu

    def f(x, u, kind):
        p, ctx = plants[kind], contexts[kind]
        ctx.SetContinuousState(x)
        p.get_actuation_input_port().FixValue(ctx, u)
        return p.EvalTimeDerivatives(ctx).CopyToVector()

    def stage(v):
        kind = AutoDiffXd if v.dtype == object else float
        x, u, xn = v[:nx], v[nx:nx + nu], v[nx + nu:]
        k1 = f(x, u, kind)
        k2 = f(x + 0.5 * h * k1, u, kind)
        k3 = f(x + 0.5 * h * k2, u, kind)
        k4 = f(x + h * k3, u, kind)
        pred = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        if rm is not None:
            phi = rm.features(cp.feature_input(x, u))
            alpha = problem.alpha.reshape(rm.output_dim, -1)
            pred = pred + rm.Bd @ np.array([phi @ a for a in alpha], dtype=v.dtype)
        return xn - pred

    for k in range(problem.N):
        prog.AddConstraint(stage, np.zeros(nx), np.zeros(nx),
                           np.concatenate([problem.X[k], problem.U[k], problem.X[k + 1]]), f"stage {k}")
    return problem


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=int, default=1, help="held-out task index (default 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=80, help="control steps (default 80: the 8 s run)")
    parser.add_argument("--checkpoint", default=None, help="MMPC checkpoint (default: the shipped one)")
    parser.add_argument("--json", metavar="OUT")
    args = parser.parse_args()
    setup = cp.CartPoleSetup()
    task = cp.TEST_TASKS[args.task]
    model = feature_model_from_checkpoint(args.checkpoint or data_path("cart_pole_mmpc.pt"))
    analytic, _ = setup.controller("mmpc", task, model)
    callback, _ = setup.controller("mmpc", task, model)
    callback_variant(setup, callback)
    bundle = build_learned_mpc_diagram(setup.plant, analytic, model, plant_context=task_context(setup.plant, task),
                                          x0=np.zeros(4), noise_std=cp.NOISE_STD)
    rows = []
    original_solve = analytic.solve

    def solve_both(x0, alpha, guess):
        sol, z = original_solve(x0, alpha, guess)
        start = guess if guess is not None else analytic.initial_guess(x0, cp.COLD_STARTS[0])
        cb, zc = callback.solve(x0, alpha, start)
        rows.append({"analytic_ms": sol.solve_ms, "analytic_callback_ms": analytic.last_callback_ms,
                     "analytic_evaluations": sol.iterations, "analytic_success": bool(sol.success),
                     "callback_ms": cb.solve_ms, "callback_success": bool(cb.success),
                     "u_difference": float(np.abs(cb.u - sol.u).max()), "warm": guess is not None})
        return sol, z

    analytic.solve = solve_both
    simulator, _ = make_simulator(bundle.diagram, args.seed)  # the first (cold) solve, at initialization
    t0 = time.perf_counter()
    for k in range(args.steps):
        simulator.AdvanceTo((k + 1) * cp.DT)
    wall = time.perf_counter() - t0
    warm = [r for r in rows if r["warm"]]

    def stats(key, subset):
        v = np.array([r[key] for r in subset])
        return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "p99": float(np.percentile(v, 99)),
                "max": float(v.max())}

    out = {"task": task.as_dict(), "seed": args.seed, "steps": args.steps, "period_ms": 1e3 * cp.DT,
           "checkpoint": str(args.checkpoint or data_path("cart_pole_mmpc.pt")),
           "horizon": cp.HORIZON, "solves": len(rows), "warm_solves": len(warm),
           "analytic_ms": stats("analytic_ms", rows), "callback_ms": stats("callback_ms", rows),
           "analytic_ms_warm": stats("analytic_ms", warm), "callback_ms_warm": stats("callback_ms", warm),
           "analytic_python_fraction": float(sum(r["analytic_callback_ms"] for r in rows)
                                             / sum(r["analytic_ms"] for r in rows)),
           "ratio_median": float(np.median([r["callback_ms"] / r["analytic_ms"] for r in rows])),
           "analytic_failures": int(sum(not r["analytic_success"] for r in rows)),
           "callback_failures": int(sum(not r["callback_success"] for r in rows)),
           "u_difference_median": float(np.median([r["u_difference"] for r in rows])),
           "within_period_analytic": float(np.mean([r["analytic_ms"] < 1e3 * cp.DT for r in rows])),
           "within_period_callback": float(np.mean([r["callback_ms"] < 1e3 * cp.DT for r in rows])),
           "wall_s": wall, "load_average": os.getloadavg(), "host": platform.node(), "rows": rows}
    a, c = out["analytic_ms"], out["callback_ms"]
    print(f"{len(rows)} solves, T = {1e3 * cp.DT:.0f} ms: analytic median {a['median']:.1f} ms, p99 {a['p99']:.1f} ms "
          f"({100 * out['within_period_analytic']:.0f} % within T; {100 * out['analytic_python_fraction']:.0f} % of it in "
          f"Python); callback median {c['median']:.1f} ms, p99 {c['p99']:.1f} ms "
          f"({100 * out['within_period_callback']:.0f} % within T); median ratio {out['ratio_median']:.1f}x; "
          f"load average {out['load_average'][0]:.2f}")
    if args.json:
        with open(args.json + ".tmp", "w") as f:
            json.dump(out, f, indent=1)
        os.replace(args.json + ".tmp", args.json)


if __name__ == "__main__":
    main()
