"""Closed-loop laps of the ground-truth MPCC in plain Python (development script, no diagram).

Plant: ``models.race_car.rk4_step`` at 120 Hz (4 plant steps per 1/30 s control step, input
held) with the true TirePair; controller: ``control.mpcc.ground_truth_mpcc`` with the true α.
The car starts from standstill (v_x = 0.05 m/s) on the start line (s = 0), aligned with the
centre line.  Failure handling mirrors ``systems.mpc_controller.MpcController``: a failed solve
applies the next input of the shifted previous plan; after N consecutive failures the safe
input.

Prints lap times (lap 1 from the standing start), peak speed, the maximum boundary violation
(distance of the car centre beyond the track edge minus the margin, from ``track.project`` and
``half_widths`` at every plant step), solve time median / p95 / max and the failures.

    python benchmarks/mpcc_lap.py --track paper --laps 2 [--solver snopt|ipopt] [--json OUT]
    python benchmarks/mpcc_lap.py --track orca
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from metampc_drake.control.mpcc import MpccWeights, ground_truth_mpcc
from metampc_drake.models import race_car as rc
from metampc_drake.models import tires as tr
from metampc_drake.models.track import Track

ROOT = Path(__file__).resolve().parents[1]
CONTROL_HZ = 30
PLANT_STEPS = 4  # 120 Hz plant


def load_track(name: str) -> Track:
    if name == "paper":
        return Track.paper()
    if name == "orca":
        return Track.from_orca_json(ROOT / "tests" / "data" / "orca_track.json")
    return Track.from_orca_json(name)


def run_laps(track: Track, tires: tr.TirePair, laps: int = 2, solver: str = "snopt",
             horizon: int = 25, weights: MpccWeights | None = None, plant_substeps: int = 1,
             max_time: float | None = None, verbose: bool = False, mpcc_kwargs=None) -> dict:
    mpcc_kwargs = dict(mpcc_kwargs or {})
    mpcc, alpha = ground_truth_mpcc(track, tires, horizon=horizon, solver=solver,
                                    weights=weights, **mpcc_kwargs)
    Ts = 1.0 / CONTROL_HZ
    dt = Ts / PLANT_STEPS
    L = track.length
    s0 = 0.0
    x = np.array([*track.position(s0), float(track.heading(s0)), 0.05, 0.0, 0.0])
    max_time = max_time if max_time is not None else 15.0 * laps + 5.0
    n_steps = int(round(max_time * CONTROL_HZ))

    plan = None
    consecutive = 0
    solve_ms, solve_cpu_ms, success = [], [], []
    progress, s_prev = 0.0, s0
    t = 0.0
    crossings = []
    viol = outside = 0.0
    peak = 0.0
    crashed = False
    traj = []
    for k in range(n_steps):
        guess = mpcc.shift(plan) if plan is not None else None
        c0 = time.process_time()
        sol, z = mpcc.solve(x, alpha, guess)
        solve_cpu_ms.append(1e3 * (time.process_time() - c0))
        solve_ms.append(sol.solve_ms)
        success.append(sol.success)
        if sol.success:
            u, plan, consecutive = sol.u, z, 0
        else:
            consecutive += 1
            if plan is not None:
                plan = mpcc.shift(plan)
            u = (mpcc.inputs_of(plan)[0] if plan is not None and consecutive < mpcc.N
                 else mpcc.safe_input(x))
        for _ in range(PLANT_STEPS):
            x = rc.rk4_step(x, u, dt, tires, n_substeps=plant_substeps)
            t += dt
            if not np.all(np.isfinite(x)):
                crashed = True
                break
            s, e_c, _ = track.project(x[0], x[1], s_guess=s_prev, window=0.5)
            s, e_c = float(s), float(e_c)
            ds = (s - s_prev + 0.5 * L) % L - 0.5 * L
            new_progress = progress + ds
            for lap in range(len(crossings) + 1, laps + 1):
                if progress < lap * L <= new_progress:  # interpolate the crossing time
                    crossings.append(t - dt + dt * (lap * L - progress) / max(ds, 1e-12))
            progress, s_prev = new_progress, s
            wl, wr = track.half_widths(s)
            viol = max(viol, e_c - (wl - mpcc.margin), -e_c - (wr - mpcc.margin))
            outside = max(outside, e_c - wl, -e_c - wr)
            peak = max(peak, float(np.hypot(x[3], x[4])))
            traj.append((t, *x, s, e_c))
            if abs(e_c) > max(wl, wr) + 0.3:
                crashed = True
                break
        if verbose and (k % 30 == 0 or verbose > 1):
            print(f"  t={t:6.2f}s progress={progress:7.2f}m v_x={x[3]:5.2f} e_c={e_c:+.3f} "
                  f"solve={sol.solve_ms:6.1f}ms {sol.status}", flush=True)
        if crashed or len(crossings) >= laps:
            break
    ms = np.asarray(solve_ms)
    warm = ms[1:] if len(ms) > 1 else ms
    lap_times = [crossings[0]] + list(np.diff(crossings)) if crossings else []
    return {
        "track": track.name,
        "solver": solver,
        "horizon": horizon,
        "laps_requested": laps,
        "completed": len(crossings) >= laps and not crashed,
        "crashed": crashed,
        "lap_times": [float(v) for v in lap_times],
        "peak_speed_mps": peak,
        "max_boundary_violation_m": float(max(viol, 0.0)),
        "max_outside_edge_m": float(max(outside, 0.0)),
        "margin_m": mpcc.margin,
        "solve_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
                     "max": float(ms.max()), "first": float(ms[0]),
                     "warm_median": float(np.median(warm)), "warm_p95": float(np.percentile(warm, 95)),
                     "warm_max": float(warm.max())},
        "solve_cpu_ms": {"median": float(np.median(solve_cpu_ms)),
                         "p95": float(np.percentile(solve_cpu_ms, 95)),
                         "max": float(np.max(solve_cpu_ms))},
        "solves": int(len(ms)),
        "solver_failures": int(len(success) - sum(success)),
        "trajectory": np.asarray(traj),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--track", default="paper", help="paper | orca | path to an ORCA json")
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--solver", default="snopt", choices=["snopt", "ipopt", "rti"])
    ap.add_argument("--qp-solver", default="clarabel", choices=["clarabel", "piqp", "riccati"],
                    help="QP solver of --solver rti")
    ap.add_argument("--horizon", type=int, default=25)
    ap.add_argument("--task", type=int, default=None, help="paper tire task 0..6 (default: base)")
    ap.add_argument("--plant-substeps", type=int, default=1)
    ap.add_argument("--max-time", type=float, default=None)
    ap.add_argument("--weights", default="{}", help="JSON dict of MpccWeights overrides")
    ap.add_argument("--mpcc", default="{}", help="JSON dict of MpccSettings changes (groups as dicts: "
                                                 "{\"rti\": {\"iterations\": 1}})")
    ap.add_argument("--json", default=None, help="write the summary here")
    ap.add_argument("--save-trajectory", default=None, help="write the plant trajectory (npy)")
    ap.add_argument("-v", "--verbose", action="count", default=0,
                    help="progress every second (-vv: every control step)")
    args = ap.parse_args(argv)
    track = load_track(args.track)
    tires = tr.base_tire_pair() if args.task is None else tr.task_tire_pair(args.task)
    weights = MpccWeights(**json.loads(args.weights))
    mpcc_kwargs = json.loads(args.mpcc)
    if args.solver == "rti":
        mpcc_kwargs.setdefault("rti", {}).setdefault("qp_solver", args.qp_solver)
    t0 = time.perf_counter()
    res = run_laps(track, tires, laps=args.laps, solver=args.solver, horizon=args.horizon,
                   weights=weights, plant_substeps=args.plant_substeps, max_time=args.max_time,
                   verbose=args.verbose, mpcc_kwargs=mpcc_kwargs)
    wall = time.perf_counter() - t0
    traj = res.pop("trajectory")
    if args.save_trajectory:
        np.save(args.save_trajectory, traj)
    sm = res["solve_ms"]
    print(f"track {res['track']} ({track.length:.2f} m), solver {res['solver']}"
          f"{' (' + args.qp_solver + ')' if args.solver == 'rti' else ''}, N={res['horizon']}")
    print(f"  completed {res['completed']}  crashed {res['crashed']}  laps "
          f"{', '.join(f'{v:.3f}' for v in res['lap_times'])} s")
    print(f"  peak speed {res['peak_speed_mps']:.2f} m/s  max violation "
          f"{1e3 * res['max_boundary_violation_m']:.1f} mm (margin {res['margin_m']} m; beyond the "
          f"edge itself {1e3 * res['max_outside_edge_m']:.1f} mm)")
    print(f"  solve ms median {sm['median']:.1f} p95 {sm['p95']:.1f} max {sm['max']:.1f} "
          f"(first {sm['first']:.0f}; warm max {sm['warm_max']:.1f})  failures "
          f"{res['solver_failures']}/{res['solves']}  wall {wall:.0f} s")
    cm = res["solve_cpu_ms"]
    print(f"  solve CPU ms median {cm['median']:.1f} p95 {cm['p95']:.1f} max {cm['max']:.1f} "
          f"(process time; less sensitive to other load on the machine)")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0 if res["completed"] else 1


if __name__ == "__main__":
    sys.exit(main())
