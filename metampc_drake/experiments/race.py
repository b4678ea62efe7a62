"""Race-car experiments (paper §4.2): a closed-loop race of the MPCC diagram and its figures.

Figures of one race (``metampc race`` JSON):

* ``lap_times``: one per completed lap; lap 1 includes the standing start.  A lap is completed
  when the plant's cumulative progress passes a multiple of the centre-line length.
* ``crashed``: the race stopped early because the car's centre was more than
  ``CRASH_DISTANCE_M`` (0.5 m) beyond a track edge (not completed).
* ``max_boundary_violation_m``: the largest distance of the car's centre beyond the track edge
  pulled in by the MPCC's car margin, ``max(0, e_c − (w_left − margin), −e_c − (w_right −
  margin))`` over every 120 Hz sample; 0 if the centre never left the allowed band.
* ``solve_ms``: median, p95, p99, max of the controller's per-step solve time (all tries of a
  step included); ``solver_failures``: steps whose solve failed (the fallback plan was applied).
* ``rmse_vs_ground_truth`` (m): first-lap cumulative RMSE with respect to the ground-truth MPCC
  under the same noise realization, at EQUAL PROGRESS: over the run's 120 Hz samples of lap 1
  (cumulative progress ``s_k < L``), the difference of the car's lateral (contouring) offset
  ``e_c`` from the ground truth's offset at the same arc length (linear interpolation of the
  ground-truth lap in ``s``)::

      rmse = sqrt( mean_k ( e_c,k − e_c^GT(s_k) )² )

  i.e. the RMS distance between the two paths measured across the track.  Null for the ground
  truth itself and when either run does not finish lap 1.
* ``rmse_vs_ground_truth_time`` (m): the same at EQUAL TIME: RMS of the position difference
  ``‖p_k − p_k^GT‖`` at equal 120 Hz time steps over the first lap of the shorter run.  It
  also charges being a few ms ahead or behind (at 3 m/s, 10 ms is 3 cm), so it is larger.
* ``grip`` (grip-change races only): see :func:`grip_change_figures`.

The ground truth of a grip-change race knows the changing grip: its Pacejka weights
``[D_f, D_r]`` are scaled by the grip factor at the car's current progress
(:class:`~metampc_drake.systems.race_car.GripScaledWeights`).
"""

from __future__ import annotations

import time

import numpy as np
from ..builders import RACE_PLANT_DT, build_race_diagram, make_simulator
from ..control.mpcc import Mpcc, MpccSettings
from ..defaults import RTI_QP_FORMS
from ..features.pacejka import PacejkaFeatures, pacejka_alpha
from ..models.race_car import PAPER_PARAMS
from ..models.tires import GripSchedule, TirePair, base_tire_pair

CONTROLLERS = ("ground-truth", "nominal", "mmpc", "mmpc-gp", "alpaca")
LEARNED = ("mmpc", "mmpc-gp", "alpaca")
LAP_TIME_LIMIT_S = 30.0  #: a lap slower than this counts as not completed
#: a car whose centre is this far (m) beyond a track edge has crashed: the race stops there
CRASH_DISTANCE_M = 0.5


def rti_deviation_of(controller: str) -> bool:
    """The RTI QP formulation of a controller (``Mpcc(rti_deviation=...)``): the ground truth, whose
    model is exact, solves each QP in the deviation variables, to its tolerance; the controllers
    with model error (nominal, learned) keep the QP in the plan's variables, whose early stop
    leaves the plan at a centred interior point, a margin they need (control.mpcc, "RTI QP
    variables": under the paper's grip change MMPC leaves the track by a median of 18 mm with it
    and 88 mm without, seeds 0..9)."""
    return controller == "ground-truth"


def rti_deviation_for(controller: str, rti_qp: str = "auto") -> bool:
    """``Mpcc(rti_deviation=...)`` of ``controller`` under the ``--rti-qp`` choice ``rti_qp``."""
    if rti_qp not in RTI_QP_FORMS:
        raise ValueError(f"unknown RTI QP form {rti_qp!r}; choose one of {', '.join(RTI_QP_FORMS)}")
    return rti_deviation_of(controller) if rti_qp == "auto" else rti_qp == "deviation"


def make_controller(name: str, track, tires: TirePair, *, solver: str = "snopt", horizon: int | None = None,
                    params=PAPER_PARAMS, model=None, rti_deviation: bool | None = None,
                    rti_tightening: float = 0.0):
    """The MPCC problem and its tire weights α (for a learned controller: the initial α).

    ``rti_deviation`` (RTI only): the QP formulation; None: :func:`rti_deviation_of` the controller.
    ``rti_tightening`` (RTI only, m): ``Mpcc(rti_tightening=...)``, the band narrowed on each side.

    ``ground-truth`` knows the plant's tires exactly (Pacejka features of the true B, C and
    α = [D_f, D_r]); ``nominal`` uses the base tire of the meta-training set, no learning;
    ``mmpc``/``mmpc-gp``/``alpaca`` use the meta-trained features of ``model`` (a 2-output
    FeatureModel: front, rear) with α = [μ_f, μ_r] from the online BLR, starting at the prior.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    changes = {"solver": solver}
    if solver == "rti":
        changes["rti_deviation"] = rti_deviation_of(name) if rti_deviation is None else bool(rti_deviation)
        changes["rti_tightening"] = float(rti_tightening)
    if horizon is not None:
        changes["horizon"] = horizon
    kwargs = {"params": params, "settings": MpccSettings.make(**changes)}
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
                  time_limit: float | None = None, chunk: float = 0.5, tire_model=None,
                  forgetting: float = 1.0, grip_aware: bool = False, meshcat=None) -> dict:
    """Simulate the race diagram until ``laps`` laps are done, the time limit, or a crash (the
    car's centre more than :data:`CRASH_DISTANCE_M` beyond an edge, checked every ``chunk``
    seconds; ``run["crashed"]``); logged arrays, and the wall seconds of the simulator's
    initialization (``run["initialize_wall_s"]``: the controller's cold start) and of the
    ``AdvanceTo`` calls (``run["advance_wall_s"]``)."""
    bundle = build_race_diagram(track, tires, mpcc, alpha, grip=grip, params=params, noise=noise,
                                tire_model=tire_model, forgetting=forgetting, grip_aware=grip_aware,
                                meshcat=meshcat)
    wall0 = time.perf_counter()
    simulator, context = make_simulator(bundle.diagram, seed)
    wall1 = time.perf_counter()
    plant_context = bundle.plant.GetMyContextFromRoot(context)
    limit = time_limit if time_limit is not None else LAP_TIME_LIMIT_S * laps
    t, crashed = 0.0, False
    while t < limit:
        t = min(t + chunk, limit)
        simulator.AdvanceTo(t)
        if bundle.plant.get_progress(plant_context)[1] >= laps * track.length:
            break
        x, s = bundle.plant.get_state(plant_context), bundle.plant.get_progress(plant_context)[0]
        if boundary_violation(track, x[None, :], np.array([s]), 0.0)[0] > CRASH_DISTANCE_M:
            crashed = True
            break
    wall2 = time.perf_counter()
    logs = {name: logger.FindLog(context) for name, logger in bundle.loggers.items()}
    out = {name: log.data().T.copy() for name, log in logs.items()}
    out["t"] = logs["state"].sample_times().copy()
    out["t_control"] = logs["solve_stats"].sample_times().copy()
    out["crashed"] = crashed
    out["initialize_wall_s"], out["advance_wall_s"] = wall1 - wall0, wall2 - wall1
    if "alpha_mean" in logs:
        out["t_alpha"] = logs["alpha_mean"].sample_times().copy()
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


def _first_lap(run: dict, length: float):
    """Index one past the last lap-1 sample (cumulative progress below ``length``), or None."""
    idx = np.flatnonzero(run["progress"][:, 1] >= length)
    return None if idx.size == 0 else int(idx[0])


def contouring_error(track, run: dict) -> np.ndarray:
    """``e_c`` (m, left positive) of every logged sample."""
    e_c, _ = track.errors(run["state"][:, 0], run["state"][:, 1], run["progress"][:, 0])
    return e_c


def rmse_equal_progress(run: dict, reference: dict, track) -> float | None:
    """First-lap RMSE of the contouring-offset difference at equal progress (module docstring)."""
    n, m = _first_lap(run, track.length), _first_lap(reference, track.length)
    if n is None or m is None:
        return None
    s, s_ref = run["progress"][:n, 1], reference["progress"][:m, 1]
    e, e_ref = contouring_error(track, run)[:n], contouring_error(track, reference)[:m]
    order = np.argsort(s_ref, kind="stable")  # the progress may dither backwards at standstill
    d = e - np.interp(s, s_ref[order], e_ref[order])
    return float(np.sqrt(np.mean(d**2)))


def rmse_equal_time(run: dict, reference: dict, length: float) -> float | None:
    """First-lap RMSE of the position difference at equal time steps (module docstring)."""
    n, m = _first_lap(run, length), _first_lap(reference, length)
    if n is None or m is None:
        return None
    n = min(n, m)
    d = run["state"][:n, :2] - reference["state"][:n, :2]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def tire_prediction_error(run: dict, model, window: float = 0.25) -> np.ndarray:
    """Tire-force prediction error at the operating point, per control step (``alpha_mean`` log).

    At every 120 Hz plant sample k the learned model at the estimate in force,
    ``Φ(s_k)ᵀμ_α``, is compared with the plant's true force at the same slip and grip (its
    ``tire`` output); the error at control time t is the RMS of those differences over both
    tires and the samples in ``(t − window, t]`` (N).
    """
    tire, t = run["tire"], run["t"]
    t_alpha = run["t_alpha"]
    mu = run["alpha_mean"].reshape(len(t_alpha), model.output_dim, -1)
    # the estimate in force at each plant sample: the latest one logged at or before it
    j = np.clip(np.searchsorted(t_alpha, t, side="right") - 1, 0, len(t_alpha) - 1)
    sq = np.zeros(len(t))
    for i, col in enumerate((0, 1)):
        phi = model.features.batch(tire[:, col:col + 1])  # (K, E)
        pred = np.einsum("ke,ke->k", phi, mu[j, i, :])
        sq += (pred - tire[:, 2 + i]) ** 2
    sq /= 2.0
    csum = np.concatenate([[0.0], np.cumsum(sq)])
    hi = np.searchsorted(t, t_alpha, side="right")
    lo = np.searchsorted(t, t_alpha - window, side="right")
    count = np.maximum(hi - lo, 1)
    return np.sqrt((csum[hi] - csum[lo]) / count)


def grip_change_figures(run: dict, track, grip, error=None, window: float = 1.0,
                        hold: float = 0.2) -> dict:
    """Figures of a grip-change race around each change of the grip factor.

    ``error``: the tire prediction error at the ``t_alpha`` times (:func:`tire_prediction_error`)
    of a learning controller, or None.  For every time ``t_c`` the plant's grip factor changes:
    the pre-change level (median of the error over ``[t_c − window, t_c)``) and the recovery
    time, the time from ``t_c`` until the error is back within 2× that level and stays there
    for ``hold`` s (null if not within the ``observed_s`` seconds the run lasted after the
    change).  Also the RMS contouring error before and after the first change.
    """
    tire = run["tire"]
    change = np.flatnonzero(np.diff(tire[:, 4]) != 0.0) + 1
    out = {"factor": grip.factor, "start": grip.start, "end": grip.end, "changes": []}
    e_c = contouring_error(track, run)
    if change.size:
        k = change[0]
        out["rms_contouring_before_m"] = float(np.sqrt(np.mean(e_c[:k] ** 2)))
        out["rms_contouring_after_m"] = float(np.sqrt(np.mean(e_c[k:] ** 2)))
    if error is None:
        return out
    err = np.asarray(error, dtype=float)
    t_a = run["t_alpha"]
    for k in change:
        t_c = float(run["t"][k])
        pre = err[(t_a >= t_c - window) & (t_a < t_c)]
        event = {"t_s": t_c, "grip_to": float(tire[k, 4]), "pre_error_N": None, "peak_error_N": None,
                 "recovery_s": None, "observed_s": float(t_a[-1] - t_c)}
        if pre.size:
            level = float(np.median(pre))
            post = np.flatnonzero(t_a >= t_c)
            event["pre_error_N"] = level
            event["peak_error_N"] = float(np.max(err[post])) if post.size else None
            ok = err[post] <= 2.0 * level
            need = max(1, int(round(hold / np.median(np.diff(t_a)))))
            for j in range(len(post) - need + 1):
                if ok[j:j + need].all():
                    event["recovery_s"] = float(t_a[post[j]] - t_c)
                    break
        out["changes"].append(event)
    return out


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
        "crashed": bool(run.get("crashed", False)),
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


def reference_race(track, tires: TirePair, *, seed: int = 0, solver: str = "snopt", grip: GripSchedule | None = None,
                   horizon: int | None = None, params=PAPER_PARAMS, time_limit: float | None = None):
    """The reference of the RMSE figures: one lap of the ground-truth MPCC (which knows the grip
    schedule) under the same noise ``seed``.  Returns (logged run, its MPCC)."""
    gt, gt_alpha = make_controller("ground-truth", track, tires, solver=solver, horizon=horizon, params=params)
    run = simulate_race(track, tires, gt, gt_alpha, laps=1, seed=seed, grip=grip, params=params,
                        grip_aware=True, time_limit=time_limit)
    return run, gt


def race(controller: str, track, tires: TirePair, *, laps: int = 2, seed: int = 0, solver: str = "snopt",
         grip: GripSchedule | None = None, horizon: int | None = None, params=PAPER_PARAMS,
         model=None, forgetting: float = 1.0, meshcat=None, rti_qp: str = "auto",
         rti_tightening: float = 0.0) -> tuple[dict, dict]:
    """One ``metampc race``: returns (figures, logged run).  ``rti_qp`` (RTI only): the QP form of
    ``controller`` (``defaults.RTI_QP_FORMS``), ``rti_tightening`` its band's tightening (m); the
    ground-truth reference race keeps its own QP form and no tightening."""
    mpcc, alpha = make_controller(controller, track, tires, solver=solver, horizon=horizon, params=params,
                                  model=model, rti_deviation=rti_deviation_for(controller, rti_qp),
                                  rti_tightening=rti_tightening)
    learned = controller in LEARNED
    run = simulate_race(track, tires, mpcc, alpha, laps=laps, seed=seed, grip=grip, params=params,
                        tire_model=model if learned else None, forgetting=forgetting,
                        grip_aware=controller == "ground-truth", meshcat=meshcat)
    result = figures(run, track, laps, mpcc.margin)
    result["rmse_vs_ground_truth"] = result["rmse_vs_ground_truth_time"] = None
    if controller != "ground-truth":
        reference, _ = reference_race(track, tires, seed=seed, solver=solver, grip=grip, horizon=horizon,
                                      params=params)
        result["rmse_vs_ground_truth"] = rmse_equal_progress(run, reference, track)
        result["rmse_vs_ground_truth_time"] = rmse_equal_time(run, reference, track.length)
        run["reference"] = reference
    if grip is not None:
        if learned:
            run["tire_error"] = tire_prediction_error(run, model)
        result["grip"] = grip_change_figures(run, track, grip, run.get("tire_error"))
    result.update({"controller": controller, "seed": int(seed), "solver": solver, "horizon": int(mpcc.N),
                   "rti_qp": None if solver != "rti" else "deviation" if mpcc.settings.rti.deviation else "plan",
                   "rti_tightening_m": float(mpcc.settings.rti.tightening) if solver == "rti" else None,
                   "control_period_s": float(mpcc.Ts), "plant_period_s": RACE_PLANT_DT,
                   "margin_m": float(mpcc.margin), "track": {"name": track.name, "length_m": float(track.length)},
                   "tires": {"front": tires.front.as_dict(), "rear": tires.rear.as_dict()},
                   "forgetting": float(forgetting) if learned else None,
                   "grip_change": None if grip is None else {"factor": grip.factor, "start": grip.start,
                                                             "end": grip.end}})
    return result, run
