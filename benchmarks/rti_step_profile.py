"""Where the time of one RTI control step goes, in the closed loop of ``metampc bench``.

The bench lap (race diagram, paper track, ground-truth MPCC, N = 30, Ts = 1/30 s, seed 0, one
lap) with timers around the parts of the diagram: the controller's update (``MpcController``),
inside it ``Mpcc.solve``, inside that Drake's ``Solve`` of the QP and Clarabel's own solve time
(its solver details), and the plant's four 120 Hz updates (inside them the RK4 step and the
track projection).  Reported per warm control step (the initialization's cold start left out):
the means in ms, the Mpcc.solve median, and the real-time factor after initialization.  What
a real-time factor of 10 allows per step is 1/30 s / 10 = 3.33 ms for all of it.

    python benchmarks/rti_step_profile.py [--solver rti|rti_absolute] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

from metampc_drake import bench  # noqa: E402
from metampc_drake.models import race_car as race_car_model  # noqa: E402
from metampc_drake.models.track import Track  # noqa: E402
from metampc_drake.systems import mpc_controller, race_car  # noqa: E402

TIMES = defaultdict(list)


def timed(key, f):
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return f(*args, **kwargs)
        finally:
            TIMES[key].append(time.perf_counter() - t)
    return wrapper


class TimedSolver:
    """The QP solver of an Mpcc, timing each Solve and reading Clarabel's own solve time."""

    def __init__(self, solver):
        self.solver = solver

    def Solve(self, prog, guess, options):
        t = time.perf_counter()
        result = self.solver.Solve(prog, guess, options)
        TIMES["drake_solve"].append(time.perf_counter() - t)
        TIMES["clarabel"].append(result.get_solver_details().solve_time)
        return result

    def __getattr__(self, name):
        return getattr(self.solver, name)


def profile(solver: str) -> dict:
    """Instrument the classes (before the diagram is built: Drake binds the methods then)."""
    race_car.RaceCarPlant._update = timed("plant_update", race_car.RaceCarPlant._update)
    update = timed("controller_update", mpc_controller.MpcController._update)

    def controller_update(*args):
        update(*args)
        if len(TIMES["controller_update"]) == 1:  # the cold start: its QPs are left out
            TIMES["cold_qps"] = [len(TIMES["drake_solve"])]

    mpc_controller.MpcController._update = controller_update
    race_car.rc.rk4_step = timed("rk4", race_car_model.rk4_step)
    Track.project = timed("project", Track.project)
    make = bench.make_mpcc

    def make_timed(*args):
        mpcc, alpha = make(*args)
        mpcc._solver = TimedSolver(mpcc._solver)
        return mpcc, alpha

    bench.make_mpcc = make_timed
    out = bench.closed_loop(solver)
    steps = out["control_steps"] - 1  # warm steps (the first update is the cold start)
    qps_cold = TIMES["cold_qps"][0]
    ms = lambda key, skip=0: 1e3 * float(np.sum(TIMES[key][skip:])) / steps  # noqa: E731
    per_step = {
        "diagram_total": 1e3 * out["advance_wall_s"] / steps,
        "controller_update": ms("controller_update", 1),
        "mpcc_solve_median": out["median_ms"],
        "drake_qp_solve": ms("drake_solve", qps_cold),
        "clarabel_solve_time": ms("clarabel", qps_cold),
        "plant_updates": 1e3 * float(np.sum(TIMES["plant_update"])) / steps,
        "plant_rk4": 1e3 * float(np.sum(TIMES["rk4"])) / steps,
    }
    per_step["mpcc_python"] = per_step["controller_update"] - per_step["drake_qp_solve"]
    per_step["rest_of_diagram"] = (per_step["diagram_total"] - per_step["controller_update"]
                                   - per_step["plant_updates"])
    return {"solver": solver, "warm_steps": steps, "qps_per_warm_step": (len(TIMES["drake_solve"]) - qps_cold) / steps,
            "ms_per_control_step": per_step,
            "plant_updates_per_step": len(TIMES["plant_update"]) / out["control_steps"],
            "real_time_factor_after_initialize": out["simulated_s"] / out["advance_wall_s"],
            "budget_ms_for_factor_10": 1e3 / 30 / 10, "lap_time_s": out["lap_time_s"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solver", choices=("rti", "rti_absolute"), default="rti")
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    report = profile(args.solver)
    for key, value in report["ms_per_control_step"].items():
        print(f"{key:>22}: {value:6.2f} ms")
    print(f"real-time factor after initialization {report['real_time_factor_after_initialize']:.2f} "
          f"(10 needs {report['budget_ms_for_factor_10']:.2f} ms per step)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
