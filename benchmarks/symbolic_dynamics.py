"""Symbolic dynamics constraints against the vectorized Python evaluator, SNOPT side by side.

Issue 6 asked for "symbolic constraints (no Python callbacks in the solver's inner loop)".  This
script measures that choice on the ground-truth MPCC (N = 30, paper track): the same program,
warm-started from the same shifted plans, with its dynamics written three ways:

* ``callback``: the shipped one, one numpy evaluator over all stages with an analytic Jacobian
  (:meth:`metampc_drake.control.mpcc.program.MpccProgram.dynamics_values`);
* ``lifted``: Drake ``Expression`` constraints, RK4 with its four stage derivatives as decision
  variables (``K_j = f(x_k + c_j h K_{j-1}, u_k)``, 24 more variables per stage, then
  ``x_{k+1} = x_k + h/6 (K_1 + 2K_2 + 2K_3 + K_4)`` linear), so every expression is one
  evaluation of :func:`metampc_drake.models.race_car.continuous_dynamics`;
* ``midpoint``: Drake ``Expression`` constraints of the implicit midpoint rule (one f per stage,
  A-stable; a different discretization, so its plans differ slightly);
* ``nested`` (``--nested``, very slow): the RK4 step as one nested expression per stage.

Drake evaluates ``Expression`` constraints and their symbolic Jacobians by walking the expression
trees (no code generation), so C++ alone does not make them fast.

    python benchmarks/symbolic_dynamics.py [--steps 6] [--nested] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from metampc_drake.control.mpcc import ground_truth_mpcc
from metampc_drake.models import race_car as rc
from metampc_drake.models.tires import base_tire_pair
from metampc_drake.models.track import Track


def symbolic_f(mpcc, x, u):
    """f(x, u) of the MPCC's prediction model on Expressions (α: the program's variables)."""
    model, alpha = mpcc.model, mpcc.program.alpha
    a_f, a_r = alpha[:model.E_f], alpha[model.E_f:]
    tires = (lambda s: model.features_front(np.array([s])) @ a_f,
             lambda s: model.features_rear(np.array([s])) @ a_r)
    return rc.continuous_dynamics(np.asarray(x), np.asarray(u), tires, model.params, model.vx_min)


def replace_dynamics(mpcc, variant: str):
    """Swap the Python dynamics evaluator of ``mpcc`` for Expression constraints; returns the
    stage-derivative variables of ``lifted`` (else empty)."""
    program = mpcc.program
    prog, h, N = mpcc.prog, mpcc.Ts, mpcc.N
    prog.RemoveConstraint(program.dynamics_binding)
    Ks = []
    for k in range(N):
        x, u, xn = program.x[k], program.u[k], program.x[k + 1]
        if variant == "lifted":
            K = prog.NewContinuousVariables(4, 6, f"K{k}")
            Ks.append(K)
            points = (x, x + 0.5 * h * K[0], x + 0.5 * h * K[1], x + h * K[2])
            rows = [K[j] - symbolic_f(mpcc, points[j], u) for j in range(4)]
            prog.AddLinearEqualityConstraint(xn - x - (h / 6.0) * (K[0] + 2 * K[1] + 2 * K[2] + K[3]),
                                             np.zeros(6))
        elif variant == "midpoint":
            rows = [xn - x - h * symbolic_f(mpcc, 0.5 * (x + xn), u)]
        elif variant == "nested":
            k1 = symbolic_f(mpcc, x, u)
            k2 = symbolic_f(mpcc, x + 0.5 * h * k1, u)
            k3 = symbolic_f(mpcc, x + 0.5 * h * k2, u)
            k4 = symbolic_f(mpcc, x + h * k3, u)
            rows = [xn - x - (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)]
        else:
            raise ValueError(f"unknown variant {variant!r}")
        for e in np.concatenate(rows):
            prog.AddConstraint(e, 0.0, 0.0)
    program.num_vars = prog.num_vars()  # the variables shared with the warm-start QPs stay the same
    return Ks


def lifted_guess(mpcc, Ks, ref, guess, alpha):
    """A shifted plan of ``ref`` (the callback MPCC) extended with its RK4 stage derivatives."""
    z = np.zeros(mpcc.num_vars)
    z[:ref.num_vars] = guess
    X, U, h = ref.states_of(guess), ref.inputs_of(guess), ref.Ts
    for k, K in enumerate(Ks):
        ks = []
        for c in (0.0, 0.5, 0.5, 1.0):
            point = X[k] if not ks else X[k] + c * h * ks[-1]
            ks.append(ref.model.continuous(point[:, None], U[k][:, None], alpha, False)[:, 0])
        z[mpcc.prog.FindDecisionVariableIndices(K.ravel())] = np.concatenate(ks)
    return z


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=6, help="warm solves per variant")
    ap.add_argument("--nested", action="store_true", help="also the nested RK4 (minutes per solve)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    track, tires = Track.paper(), base_tire_pair()
    ref, alpha = ground_truth_mpcc(track, tires, horizon=30, solver="snopt")
    s0 = 1.0  # on the start straight, at 1.5 m/s, perturbed each step (seeded)
    p, t = track.position(s0), track.tangent(s0)
    x = np.array([p[0], p[1], np.arctan2(t[1], t[0]), 1.5, 0.0, 0.0])
    sol, z = ref.solve(x, alpha)
    rng = np.random.default_rng(0)
    problems = []
    for _ in range(args.steps):
        guess = ref.shift(z)
        x = ref.states_of(z)[1] + rng.normal(0, 1, 6) * np.array([1e-3, 1e-3, 5e-3, 1e-2, 1e-2, 5e-2])
        problems.append((x, guess))
        sol, z = ref.solve(x, alpha, guess)
    out = {"N": ref.N, "Ts_s": ref.Ts, "solver": "snopt", "variants": {}}
    for variant in ["callback", "lifted", "midpoint"] + (["nested"] if args.nested else []):
        mpcc, _ = ground_truth_mpcc(track, tires, horizon=30, solver="snopt")
        t0 = time.perf_counter()
        Ks = replace_dynamics(mpcc, variant) if variant != "callback" else []
        build = time.perf_counter() - t0
        ms, costs, ok = [], [], []
        for x, guess in problems:
            g = lifted_guess(mpcc, Ks, ref, guess, alpha) if variant == "lifted" else guess
            t0 = time.perf_counter()
            sol, _ = mpcc.solve(x, alpha, g)
            ms.append(1e3 * (time.perf_counter() - t0))
            costs.append(sol.cost)
            ok.append(bool(sol.success))
        out["variants"][variant] = {"build_s": build, "solve_ms": ms, "median_ms": float(np.median(ms)),
                                    "cost": costs, "success": ok, "num_vars": mpcc.prog.num_vars()}
        print(f"{variant:9s} median {np.median(ms):8.1f} ms  per solve {np.round(ms).astype(int).tolist()}"
              f"  build {build:.2f} s  successes {sum(ok)}/{len(ok)}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
