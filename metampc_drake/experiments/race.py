"""Race-car experiments (paper §4.2): a closed-loop race of the MPCC diagram and its figures.

Figures of one race (``metampc race`` JSON):

* ``lap_times``: one per completed lap; lap 1 includes the standing start.  A lap is completed
  when the plant's cumulative progress passes a multiple of the centre-line length.
* ``max_boundary_violation_m``: the largest distance of the car's centre beyond the track edge
  pulled in by the MPCC's car margin, ``max(0, e_c − (w_left − margin), −e_c − (w_right −
  margin))`` over every 120 Hz sample; 0 if the centre never left the allowed band.
* ``solve_ms``: median, p95, p99, max of the controller's per-step solve time (all tries of a
  step included); ``solver_failures``: steps whose solve failed (the fallback plan was applied).
* ``rmse_vs_ground_truth``: first-lap RMSE of the position difference to the ground-truth MPCC
  under the same noise realization, at equal 120 Hz time steps over the first lap of the
  shorter of the two runs; null for the ground truth itself.
"""

from __future__ import annotations

import numpy as np
from ..builders import RACE_PLANT_DT, build_race_diagram, make_simulator
from ..control.mpcc import Mpcc, PacejkaFeatures, pacejka_alpha
from ..models.race_car import PAPER_PARAMS
from ..models.tires import GripSchedule, TirePair, base_tire_pair

CONTROLLERS = ("ground-truth", "nominal", "mmpc", "mmpc-gp", "alpaca")
LEARNED = ("mmpc", "mmpc-gp", "alpaca")
LAP_TIME_LIMIT_S = 30.0  #: a lap slower than this counts as not completed


def make_controller(name: str, track, tires: TirePair, *, solver: str = "snopt", horizon: int | None = None,
                    params=PAPER_PARAMS, model=None):
    """The MPCC problem and its tire weights α (for a learned controller: the initial α).

    ``ground-truth`` knows the plant's tires exactly (Pacejka features of the true B, C and
    α = [D_f, D_r]); ``nominal`` uses the base tire of the meta-training set, no learning;
    ``mmpc``/``mmpc-gp``/``alpaca`` use the meta-trained features of ``model`` (a 2-output
    FeatureModel: front, rear) with α = [μ_f, μ_r] from the online BLR, starting at the prior.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    kwargs = {"solver": solver, "params": params}
    if horizon is not None:
        kwargs["horizon"] = horizon
    if name in LEARNED:
        if model is None or model.output_dim != 2 or model.features.input_dim != 1:
            raise ValueError(f"controller {name!r} needs a 2-output tire model over the 1-D slip")
        mpcc = Mpcc(track, model.features, model.features, **kwargs)
        return mpcc, model.prior_mean.ravel().copy()
    model_tires = tires if name == "ground-truth" else base_tire_pair(params)
    mpcc = Mpcc(track, PacejkaFeatures.of(model_tires.front), PacejkaFeatures.of(model_tires.rear), **kwargs)
    return mpcc, pacejka_alpha(model_tires)


def simulate_race(track, tires: TirePair, mpcc, alpha, *, laps: int = 2, seed: int = 0,
                  grip: GripSchedule | None = None, params=PAPER_PARAMS, noise: bool = True,
                  time_limit: float | None = None, chunk: float = 0.5, tire_model=None, meshcat=None) -> dict:
    """Simulate the race diagram until ``laps`` laps are done (or the time limit); logged arrays."""
    bundle = build_race_diagram(track, tires, mpcc, alpha, grip=grip, params=params, noise=noise,
                                tire_model=tire_model, meshcat=meshcat)
    simulator, context = make_simulator(bundle.diagram, seed)
    plant_context = bundle.plant.GetMyContextFromRoot(context)
    limit = time_limit if time_limit is not None else LAP_TIME_LIMIT_S * laps
    t = 0.0
    while t < limit:
        t = min(t + chunk, limit)
        simulator.AdvanceTo(t)
        if bundle.plant.get_progress(plant_context)[1] >= laps * track.length:
            break
    logs = {name: logger.FindLog(context) for name, logger in bundle.loggers.items()}
    out = {name: log.data().T.copy() for name, log in logs.items()}
    out["t"] = logs["state"].sample_times().copy()
    out["t_control"] = logs["solve_stats"].sample_times().copy()
    controller_context = bundle.controller.GetMyContextFromRoot(context)
    out["final_solve_stats"] = bundle.controller.GetOutputPort("solve_stats").Eval(controller_context).copy()
    return out


def lap_times(t, s_cum, length: float, laps: int) -> list:
    """Times between successive crossings of multiples of the lap length (linear interpolation)."""
    crossings = [0.0]
    for n in range(1, laps + 1):
        idx = np.flatnonzero(s_cum >= n * length)
        if idx.size == 0:
            break
        i = idx[0]
        if i == 0:
            crossings.append(float(t[0]))
            continue
        frac = (n * length - s_cum[i - 1]) / (s_cum[i] - s_cum[i - 1])
        crossings.append(float(t[i - 1] + frac * (t[i] - t[i - 1])))
    return [b - a for a, b in zip(crossings[:-1], crossings[1:])]


def boundary_violation(track, x, s, margin: float) -> np.ndarray:
    """Per sample: distance of the car's centre beyond the edge minus margin (0 inside)."""
    e_c, _ = track.errors(x[:, 0], x[:, 1], s)
    left, right = track.half_widths(s)
    return np.maximum(0.0, np.maximum(e_c - (left - margin), -e_c - (right - margin)))


def first_lap_rmse(run: dict, reference: dict, length: float) -> float | None:
    """RMSE of the position difference at equal time steps over the first lap of the shorter run."""
    ends = []
    for r in (run, reference):
        idx = np.flatnonzero(r["progress"][:, 1] >= length)
        if idx.size == 0:
            return None
        ends.append(idx[0])
    n = min(ends)
    d = run["state"][:n, :2] - reference["state"][:n, :2]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def figures(run: dict, track, laps: int, margin: float) -> dict:
    """The race JSON figures of one simulated race (see the module docstring)."""
    x, progress = run["state"], run["progress"]
    times = lap_times(run["t"], progress[:, 1], track.length, laps)
    stats = run["solve_stats"]
    solved = stats[:, 3] > 0  # samples taken after at least one solve
    ms = stats[solved, 0]
    final = run["final_solve_stats"]
    return {
        "completed": len(times) >= laps and all(dt <= LAP_TIME_LIMIT_S for dt in times),
        "laps_completed": len(times),
        "lap_times": times,
        "max_boundary_violation_m": float(np.max(boundary_violation(track, x, progress[:, 0], margin))),
        "solve_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)),
                     "p99": float(np.percentile(ms, 99)), "max": float(np.max(ms))} if ms.size else None,
        "solver_failures": int(final[2]),
        "solves": int(final[3]),
        "peak_speed": float(np.max(np.hypot(x[:, 3], x[:, 4]))),
        "simulated_s": float(run["t"][-1]),
    }


def race(controller: str, track, tires: TirePair, *, laps: int = 2, seed: int = 0, solver: str = "snopt",
         grip: GripSchedule | None = None, horizon: int | None = None, params=PAPER_PARAMS,
         model=None, meshcat=None) -> tuple[dict, dict]:
    """One ``metampc race``: returns (figures, logged run)."""
    mpcc, alpha = make_controller(controller, track, tires, solver=solver, horizon=horizon, params=params,
                                  model=model)
    run = simulate_race(track, tires, mpcc, alpha, laps=laps, seed=seed, grip=grip, params=params,
                        tire_model=model if controller in LEARNED else None, meshcat=meshcat)
    result = figures(run, track, laps, mpcc.margin)
    result["rmse_vs_ground_truth"] = None
    if controller != "ground-truth":
        gt, gt_alpha = make_controller("ground-truth", track, tires, solver=solver, horizon=horizon,
                                       params=params)
        reference = simulate_race(track, tires, gt, gt_alpha, laps=1, seed=seed, grip=grip, params=params)
        result["rmse_vs_ground_truth"] = first_lap_rmse(run, reference, track.length)
    result.update({"controller": controller, "seed": int(seed), "solver": solver, "horizon": int(mpcc.N),
                   "control_period_s": float(mpcc.Ts), "plant_period_s": RACE_PLANT_DT,
                   "margin_m": float(mpcc.margin), "track": {"name": track.name, "length_m": float(track.length)},
                   "tires": {"front": tires.front.as_dict(), "rear": tires.rear.as_dict()},
                   "grip_change": None if grip is None else {"factor": grip.factor, "start": grip.start,
                                                             "end": grip.end}})
    return result, run
