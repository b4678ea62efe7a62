"""Where the time of one MPCC control step goes, in the closed loop of ``metampc bench``.

The bench lap (race diagram, paper track, ground-truth MPCC, N = 30, Ts = 1/30 s, seed 0, one
lap) with timers around the parts of the diagram: the controller's update (``MpcController``),
inside it Drake's ``Solve`` of each QP and Clarabel's own solve time (its solver details), for
the NLP (``snopt``, ``snopt_full``) also Drake's ``Solve`` of the NLP and, inside it, the
Python dynamics callback (``MpccProgram.dynamics_values``), and the plant's four 120 Hz updates
(inside them the RK4 step and the track projection).  Reported per warm control step (the
initialization's cold start left out): the means in ms, the ``Mpcc.solve`` median, and the
real-time factor after initialization.  What a real-time factor of 10 allows per step is
1/30 s / 10 = 3.33 ms for all of it.  For the NLP, also the cost of one SNOPT ``Solve`` (passes
capped at 3 major iterations) started at the last plan, which it accepts at once: what every
``Solve`` pays whatever its start (Drake's set-up, SNOPT's start on a new basis).

    python benchmarks/step_profile.py [--solver rti|rti_absolute|rti_tight|snopt|snopt_full] [--json OUT]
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

from metampc_drake.bench import runner as bench  # noqa: E402
from metampc_drake.models import race_car as race_car_model  # noqa: E402
from metampc_drake.models.track import Track  # noqa: E402
from metampc_drake.systems import mpc_controller, race_car  # noqa: E402

SOLVERS = ("rti", "rti_absolute", "rti_tight", "snopt", "snopt_full")
TIMES = defaultdict(list)
COLD = {}  #: entries of each timer recorded by the initialization's cold start


def timed(key, f):
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return f(*args, **kwargs)
        finally:
            TIMES[key].append(time.perf_counter() - t)
    return wrapper


class TimedSolver:
    """A solver of an Mpcc that times each ``Solve`` under ``key``; for Clarabel also its own
    solve time; keeps the last result's solution."""

    def __init__(self, solver, key):
        self.solver, self.key = solver, key
        self.last = None

    def Solve(self, prog, guess, options):
        t = time.perf_counter()
        result = self.solver.Solve(prog, guess, options)
        TIMES[self.key].append(time.perf_counter() - t)
        if self.key == "drake_qp_solve":
            TIMES["clarabel_solve_time"].append(result.get_solver_details().solve_time)
        self.last = result.GetSolution()
        return result

    def __getattr__(self, name):
        return getattr(self.solver, name)


def fixed_solve_cost(mpcc, nlp: TimedSolver, repeats: int = 20) -> dict:
    """One capped SNOPT ``Solve`` of the last problem, started at its own answer (median ms),
    and the dynamics callback's share of it."""
    strategy = mpcc.strategy
    options = strategy.capped_options[0] if strategy.capped_options else strategy.options
    z = nlp.last
    walls, callbacks = [], []
    for _ in range(repeats):
        n = len(TIMES["nlp_dynamics"])
        t = time.perf_counter()
        nlp.solver.Solve(mpcc.prog, z, options)
        walls.append(time.perf_counter() - t)
        callbacks.append(sum(TIMES["nlp_dynamics"][n:]))
    return {"solve_from_its_answer_ms": 1e3 * float(np.median(walls)),
            "dynamics_callback_in_it_ms": 1e3 * float(np.median(callbacks))}


def profile(solver: str) -> dict:
    """Instrument the classes (before the diagram is built: Drake binds the methods then)."""
    race_car.RaceCarPlant._update = timed("plant_update", race_car.RaceCarPlant._update)
    update = timed("controller_update", mpc_controller.MpcController._update)

    def controller_update(*args):
        update(*args)
        if len(TIMES["controller_update"]) == 1:  # the cold start: left out
            COLD.update({key: len(v) for key, v in TIMES.items()})

    mpc_controller.MpcController._update = controller_update
    race_car.rc.rk4_step = timed("plant_rk4", race_car_model.rk4_step)
    Track.project = timed("project", Track.project)
    make = bench.make_mpcc
    built = {}

    def make_timed(*args):
        mpcc, alpha = make(*args)
        strategy = mpcc.strategy
        if mpcc.settings.is_rti:
            strategy.solver = TimedSolver(strategy.solver, "drake_qp_solve")
        else:
            strategy.solver = built["nlp"] = TimedSolver(strategy.solver, "drake_nlp_solve")
            mpcc.program.dynamics_values = timed("nlp_dynamics", mpcc.program.dynamics_values)
            if strategy.qp is not None:
                strategy.qp.solver = TimedSolver(strategy.qp.solver, "drake_qp_solve")
        built["mpcc"] = mpcc
        return mpcc, alpha

    bench.make_mpcc = make_timed
    out = bench.closed_loop(solver)
    steps = out["control_steps"] - 1  # warm steps (the first update is the cold start)

    def ms(key):
        return 1e3 * float(np.sum(TIMES[key][COLD.get(key, 0):])) / steps

    per_step = {"diagram_total": 1e3 * out["advance_wall_s"] / steps,
                "controller_update": ms("controller_update"),
                "mpcc_solve_median": out["median_ms"],
                "drake_qp_solve": ms("drake_qp_solve"),
                "clarabel_solve_time": ms("clarabel_solve_time")}
    if not built["mpcc"].settings.is_rti:
        per_step["drake_nlp_solve"] = ms("drake_nlp_solve")
        per_step["nlp_dynamics_callback"] = ms("nlp_dynamics")
    per_step["mpcc_python"] = (per_step["controller_update"] - per_step["drake_qp_solve"]
                               - per_step.get("drake_nlp_solve", 0.0))
    per_step["plant_updates"] = ms("plant_update")
    per_step["plant_rk4"] = ms("plant_rk4")
    per_step["rest_of_diagram"] = (per_step["diagram_total"] - per_step["controller_update"]
                                   - per_step["plant_updates"])
    qps = len(TIMES["drake_qp_solve"]) - COLD.get("drake_qp_solve", 0)
    report = {"solver": solver, "warm_steps": steps, "qps_per_warm_step": qps / steps,
              "ms_per_control_step": per_step,
              "plant_updates_per_step": len(TIMES["plant_update"]) / out["control_steps"],
              "real_time_factor_after_initialize": out["simulated_s"] / out["advance_wall_s"],
              "budget_ms_for_factor_10": 1e3 / 30 / 10, "lap_time_s": out["lap_time_s"]}
    if not built["mpcc"].settings.is_rti:
        report["nlp_solves_per_warm_step"] = (len(TIMES["drake_nlp_solve"])
                                              - COLD.get("drake_nlp_solve", 0)) / steps
        report["nlp_dynamics_evaluations_per_warm_step"] = (len(TIMES["nlp_dynamics"])
                                                            - COLD.get("nlp_dynamics", 0)) / steps
        report["snopt_fixed_cost"] = fixed_solve_cost(built["mpcc"], built["nlp"])
    return report


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--solver", choices=SOLVERS, default="rti")
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    report = profile(args.solver)
    for key, value in report["ms_per_control_step"].items():
        print(f"{key:>22}: {value:6.2f} ms")
    for key in ("qps_per_warm_step", "nlp_solves_per_warm_step", "nlp_dynamics_evaluations_per_warm_step"):
        if key in report:
            print(f"{key}: {report[key]:.2f}")
    if "snopt_fixed_cost" in report:
        print("one capped SNOPT Solve from its own answer:", report["snopt_fixed_cost"])
    print(f"real-time factor after initialization {report['real_time_factor_after_initialize']:.2f} "
          f"(10 needs {report['budget_ms_for_factor_10']:.2f} ms per step)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
