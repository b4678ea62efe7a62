"""Race-car experiments (paper §4.2): a closed-loop race of the MPCC diagram.

The figures of a race (lap times, boundary violation, RMSE to the ground truth, grip-change
recovery) are computed by :mod:`metampc_drake.analysis.metrics` from the logged run.

The ground truth of a grip-change race knows the changing grip: its Pacejka weights
``[D_f, D_r]`` are scaled by the grip factor at the car's current progress
(:class:`~metampc_drake.systems.race_car.GripScaledWeights`).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from .. import compiled
from ..builders import RACE_PLANT_DT, build_race_diagram, make_simulator
from ..control.mpcc import Mpcc, MpccSettings
from ..learning.pacejka import PacejkaFeatures, pacejka_alpha
from ..models.race_car import PAPER_PARAMS
from ..models.tires import GripSchedule, TirePair, base_tire_pair
from ..analysis.metrics import (LAP_TIME_LIMIT_S, boundary_violation, first_lap_end, figures, grip_change_figures,
                            over_budget, planned_force_error, rmse_equal_progress, rmse_equal_time,
                            tire_prediction_error, verdict)
from .race_config import RaceConfig

CONTROLLERS = ("ground-truth", "nominal", "mmpc", "mmpc-gp", "alpaca")
LEARNED = ("mmpc", "mmpc-gp", "alpaca")
#: a car whose centre is this far (m) beyond a track edge has crashed: the race stops there
CRASH_DISTANCE_M = 0.5
#: simulated seconds of the warm-up race (:func:`warm_up`): the initialization's cold start and
#: three control steps, which call every kernel a race calls
WARM_UP_S = 0.1
#: wall seconds numba took to compile every kernel of the main job (all of
#: :func:`kernel_modules`' for MMPC, RTI, the Riccati QP) with its cache empty, on the 2-core
#: machine of 2026-12-25 (load about 3): the announcement's estimate scales it by the share of
#: kernels to compile
COMPILE_ALL_S = 40.0


def make_controller(name: str, track, tires: TirePair, *, settings: MpccSettings | None = None,
                    params=PAPER_PARAMS, model=None, **changes):
    """The MPCC problem and its tire weights α (for a learned controller: the initial α).

    ``settings``: the MPCC's (default: :class:`MpccSettings`, the product's), with ``changes`` as
    :meth:`MpccSettings.replace` takes them (``solver="snopt"``, ``rti={"iterations": 1}``);
    every controller takes the same settings, only the tire model differs.

    ``ground-truth`` knows the plant's tires exactly (Pacejka features of the true B, C and
    α = [D_f, D_r]); ``nominal`` uses the base tire of the meta-training set, no learning;
    ``mmpc``/``mmpc-gp``/``alpaca`` use the meta-trained features of ``model`` (a 2-output
    FeatureModel: front, rear) with α = [μ_f, μ_r] from the online BLR, starting at the prior.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    settings = (settings if settings is not None else MpccSettings()).replace(**changes)
    kwargs = {"params": params, "settings": settings}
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
                  forgetting: float = 1.0, change_test=None, grip_aware: bool = False, meshcat=None,
                  full_logs: bool = True) -> dict:
    """Simulate the race diagram until ``laps`` laps are done, the time limit, or a crash (the
    car's centre more than :data:`CRASH_DISTANCE_M` beyond an edge, checked every ``chunk``
    seconds; ``run["crashed"]``); logged arrays, and the wall seconds of the simulator's
    initialization (``run["initialize_wall_s"]``: the controller's cold start) and of the
    ``AdvanceTo`` calls (``run["advance_wall_s"]``).  Every kernel of the race (plant, estimator,
    track, MPCC) runs on the MPCC's ``model_backend`` (:func:`metampc_drake.compiled.using`)."""
    settings = getattr(mpcc, "settings", None)
    with compiled.using(getattr(settings, "model_backend", None)):  # the plant and estimator on the MPCC's backend
        bundle = build_race_diagram(track, tires, mpcc, alpha, grip=grip, params=params, noise=noise,
                                    tire_model=tire_model, forgetting=forgetting, change_test=change_test,
                                    grip_aware=grip_aware, meshcat=meshcat, full_logs=full_logs)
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


def run_controller(controller: str, config: RaceConfig, track, tires: TirePair, *, model=None,
                   params=PAPER_PARAMS, meshcat=None, cold_start_memo=None, full_logs: bool = True):
    """Build ``controller``'s MPCC (:func:`make_controller`, ``config.mpcc``) and race
    it under ``config``.  ``model``: the tire FeatureModel of a learning controller;
    ``cold_start_memo``: a :class:`~metampc_drake.control.mpcc.cold_starts.ColdStartMemo` for the
    MPCC's first cold start; ``full_logs``: as :func:`~metampc_drake.builders.build_race_diagram`
    takes it.  Returns (logged run, the MPCC)."""
    learned = controller in LEARNED
    mpcc, alpha = make_controller(controller, track, tires, settings=config.mpcc, params=params, model=model)
    mpcc.cold_start_memo = cold_start_memo
    run = simulate_race(track, tires, mpcc, alpha, laps=config.laps, seed=config.seed, grip=config.grip_schedule(),
                        params=params, tire_model=model if learned else None, forgetting=config.forgetting,
                        change_test=config.blr_change_test(),
                        grip_aware=controller == "ground-truth", time_limit=config.time_limit, meshcat=meshcat,
                        full_logs=full_logs)
    return run, mpcc


def kernel_modules(settings: MpccSettings, learned: bool) -> tuple:
    """The compiled twin modules (:data:`metampc_drake.compiled.TWINS`) a race of ``settings``
    calls: none on the numpy backend; else the plant's, the track's and the MPCC's, the Riccati
    QP's when it is the QP solver (the NLP solvers' cold starts use it too), and the BLR's for a
    learning controller (tested against the kernels a race leaves in numba's cache)."""
    if settings.model_backend != "numba":
        return ()
    modules = ("race_car", "track", "model", "contouring", "guesses", "rti_qp")
    if settings.rti.qp_solver == "riccati":
        modules += ("riccati_ip",)
    return modules + (("blr",) if learned else ())


def warm_up(controller: str, config: RaceConfig, track, tires: TirePair, *, model=None, params=PAPER_PARAMS,
            announce=None, only_if_cold: bool = False) -> dict:
    """Call every kernel of ``controller``'s race once before it is timed: a race of
    :data:`WARM_UP_S` simulated seconds (the same controller, configuration and noise seed; a
    race leaves no state behind, so the timed race's floats are unchanged: tested).  When numba's
    cache lacks kernels of the race (:func:`metampc_drake.compiled.cache.cold_kernels`) numba
    compiles them here, and ``announce(message)`` is called first with how many and about how long
    (:data:`COMPILE_ALL_S`), and again after it with the seconds it took.  ``only_if_cold``: no
    warm-up race when every kernel is cached.  Returns what a result records: the backend, the
    kernels of the race and how many were not cached (None: cannot tell), the warm-up's wall
    seconds (None: not run) and numba's cache directory; nothing is run on the numpy backend."""
    modules = kernel_modules(config.mpcc, controller in LEARNED)
    record = {"backend": config.mpcc.model_backend, "kernels": 0, "cold_kernels": 0, "warm_up_s": None,
              "cache_directory": None}
    if not modules:
        return record
    from ..compiled import cache
    everything = cache.kernels(modules)
    cold = cache.cold_kernels(modules)
    record.update(kernels=len(everything), cold_kernels=None if cold is None else len(cold),
                  cache_directory=cache.cache_directory(modules))
    if cold and announce is not None:
        share = len(cold) / max(1, len(cache.kernels(kernel_modules(config.mpcc, True))))
        estimate = max(5, int(round(COMPILE_ALL_S * share / 5.0)) * 5)
        announce(f"compiling {len(cold)} numba kernels once, about {estimate} s (not in numba's cache "
                 f"{record['cache_directory']}; later runs load them from there)")
    if only_if_cold and cold is not None and not cold:
        return record
    start = time.perf_counter()
    run_controller(controller, replace(config, laps=1, time_limit=WARM_UP_S), track, tires, model=model,
                   params=params, full_logs=False)
    record["warm_up_s"] = time.perf_counter() - start
    if cold and announce is not None:
        announce(f"compiled in {record['warm_up_s']:.0f} s")
    return record


def reference_race(config: RaceConfig, track, tires: TirePair, *, params=PAPER_PARAMS, cold_start_memo=None,
                   full_logs: bool = True):
    """The reference of the RMSE figures: one lap of the ground-truth MPCC (which knows the grip
    schedule) in the same MPCC configuration and under the same noise seed.  Returns (logged run,
    its MPCC)."""
    return run_controller("ground-truth", replace(config, laps=1), track, tires, params=params,
                          cold_start_memo=cold_start_memo, full_logs=full_logs)


def race(controller: str, config: RaceConfig, *, model=None, track=None, tires: TirePair | None = None,
         meshcat=None, warm: bool = True, announce=None) -> tuple[dict, dict]:
    """One ``metampc race``: returns (figures (:func:`~metampc_drake.analysis.metrics.figures`,
    :func:`~metampc_drake.analysis.metrics.over_budget` and the
    :func:`~metampc_drake.analysis.metrics.verdict`), logged run).

    ``track``, ``tires``: already built (default: ``config.load_track()``, ``config.plant_tires()``).
    ``warm``: call every kernel first (:func:`warm_up`, which compiles what numba's cache lacks
    after ``announce(message)``), so that no compilation is timed as a solve; ``result["compiled"]``
    records it.  A learning controller's run is compared with the ground-truth reference race
    (:func:`reference_race`); ``run["reference"]`` holds it.
    """
    track = config.load_track() if track is None else track
    tires = config.plant_tires() if tires is None else tires
    grip = config.grip_schedule()
    learned = controller in LEARNED
    compiled_record = warm_up(controller, config, track, tires, model=model, announce=announce) if warm else None
    run, mpcc = run_controller(controller, config, track, tires, model=model, meshcat=meshcat)
    result = figures(run, track, config.laps, mpcc.margin)
    result.update(over_budget(run["solve_stats"], mpcc.Ts))  # whether the controller kept its period
    result["verdict"] = verdict(result, config.laps, mpcc.Ts)
    result["compiled"] = compiled_record
    result["rmse_vs_ground_truth"] = result["rmse_vs_ground_truth_time"] = None
    if controller != "ground-truth":
        reference, _ = reference_race(config, track, tires)
        result["rmse_vs_ground_truth"] = rmse_equal_progress(run, reference, track)
        result["rmse_vs_ground_truth_time"] = rmse_equal_time(run, reference, track.length)
        run["reference"] = reference
    result["planned_force_error"] = None
    end = first_lap_end(run, track.length)
    if learned and grip is None and config.laps >= 2 and end is not None:  # where the plans go in laps 2..
        finish = np.flatnonzero(run["progress"][:, 1] >= config.laps * track.length)
        t_to = float(run["t"][finish[0]]) if finish.size else np.inf
        result["planned_force_error"] = {**planned_force_error(run, mpcc, model, tires, float(run["t"][end]), t_to),
                                         "laps": [2, config.laps]}
    test = config.blr_change_test() if learned else None
    result["change_test"] = None
    if test is not None:  # when the BLR's change test fired (to the 30 Hz log's resolution)
        resets = run["estimator_stats"][:, 2]
        result["change_test"] = {**test.as_dict(), "resets": int(resets[-1]),
                                 "reset_times_s": run["t_alpha"][np.flatnonzero(np.diff(resets) > 0) + 1].tolist()}
    if grip is not None:
        if learned:
            run["tire_error"] = tire_prediction_error(run, model)
        result["grip"] = grip_change_figures(run, track, grip, run.get("tire_error"))
    result.update({"controller": controller, "seed": int(config.seed), **config.describe_mpcc(track),
                   "reference": None if controller == "ground-truth" else
                   "ground-truth MPCC, the same configuration and noise seed, 1 lap",
                   "control_period_s": float(mpcc.Ts), "plant_period_s": RACE_PLANT_DT,
                   "track": {"name": track.name, "length_m": float(track.length)},
                   "tires": {"front": tires.front.as_dict(), "rear": tires.rear.as_dict()},
                   "forgetting": float(config.forgetting) if learned else None,
                   "grip_change": None if grip is None else {"factor": grip.factor, "start": grip.start,
                                                             "end": grip.end}})
    return result, run
