"""Where the time of one control step goes, in the closed loop of ``metampc bench``.

A ``metampc bench`` variant's race (``mmpc_rti_riccati``: the main job; ``rti_riccati``: the
ground truth) with timers around the parts of the diagram: the controller's update
(``MpcController``) and inside it the RTI's parts (the preparation of the guess, the linearization
of the model, the QP's build, the QP solver, the plan's dynamics residual), the tire estimator's
updates and output, and the plant's updates.  Reported per warm control step (the initialization's
cold start left out), in ms of CPU time (``time.process_time``: less sensitive to other load than
wall time), with the whole diagram's wall time per step and its real-time factor.  What a
real-time factor of 12 allows per step is 1/30 s / 12 = 2.78 ms for all of it.

    python benchmarks/step_profile.py [--solver mmpc_rti_riccati] [--laps 1] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

from metampc_drake.bench import runner as bench  # noqa: E402
from metampc_drake.control.mpcc import guesses, strategies  # noqa: E402
from metampc_drake.control.mpcc.rti_qp import RtiQp  # noqa: E402
from metampc_drake.control.qp.riccati import RiccatiSolver  # noqa: E402
from metampc_drake.systems import blr_estimator, mpc_controller, race_car  # noqa: E402

TIMES = defaultdict(float)
CALLS = defaultdict(int)
COLD = {}


def timed(key, f):
    def wrapper(*args, **kwargs):
        t = time.process_time()
        try:
            return f(*args, **kwargs)
        finally:
            TIMES[key] += time.process_time() - t
            CALLS[key] += 1
    return wrapper


def profile(solver: str, laps: int) -> dict:
    """Instrument the classes (before the diagram is built: Drake binds the methods then) and race."""
    update = timed("controller_update", mpc_controller.MpcController._update)

    def controller_update(*args):
        update(*args)
        if CALLS["controller_update"] == 1:  # the cold start: left out
            COLD.update({k: (TIMES[k], CALLS[k]) for k in list(TIMES)})

    mpc_controller.MpcController._update = controller_update
    guesses.prepare_guess = timed("prepare_guess", guesses.prepare_guess)
    strategies.RtiStrategy.linearize = timed("linearize_model", strategies.RtiStrategy.linearize)
    strategies.RtiStrategy.residual = timed("dynamics_residual", strategies.RtiStrategy.residual)
    RtiQp.build = timed("qp_build", RtiQp.build)
    RtiQp.step = timed("qp_step", RtiQp.step)
    RiccatiSolver.solve = timed("qp_solve", RiccatiSolver.solve)
    strategies.linearize_track = timed("linearize_track", strategies.linearize_track)
    blr_estimator.BlrEstimator._update = timed("estimator_update", blr_estimator.BlrEstimator._update)
    blr_estimator.BlrEstimator._calc_mean = timed("estimator_mean", blr_estimator.BlrEstimator._calc_mean)
    race_car.RaceCarPlant._update = timed("plant_update", race_car.RaceCarPlant._update)
    out = bench.closed_loop(solver, laps=laps)
    steps = out["control_steps"] - 1

    def ms(key):
        t0, _ = COLD.get(key, (0.0, 0))
        return 1e3 * (TIMES[key] - t0) / steps

    parts = ("prepare_guess", "linearize_model", "linearize_track", "qp_build", "qp_solve", "qp_step",
             "dynamics_residual", "estimator_update", "estimator_mean", "plant_update")
    per_step = {"diagram_wall": 1e3 * out["advance_wall_s"] / steps, "controller_update": ms("controller_update"),
                **{k: ms(k) for k in parts}}
    per_step["controller_rest"] = per_step["controller_update"] - sum(per_step[k] for k in parts[:7])
    qps = CALLS["qp_solve"] - COLD.get("qp_solve", (0, 0))[1]
    return {"solver": solver, "warm_steps": steps, "qps_per_warm_step": qps / steps,
            "cpu_ms_per_control_step": per_step, "real_time_factor": out["real_time_factor"],
            "solve_ms_median": out["median_ms"], "budget_ms_for_factor_12": 1e3 / 30 / 12}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solver", default="mmpc_rti_riccati", help="a metampc bench variant")
    ap.add_argument("--laps", type=int, default=1)
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    report = profile(args.solver, args.laps)
    for key, value in report["cpu_ms_per_control_step"].items():
        print(f"{key:>20}: {value:6.3f} ms")
    print(f"QPs per warm step {report['qps_per_warm_step']:.2f}; real-time factor {report['real_time_factor']:.2f} "
          f"(12 needs {report['budget_ms_for_factor_12']:.2f} ms per step)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
