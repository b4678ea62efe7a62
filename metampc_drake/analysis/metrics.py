"""Figures of a logged race run (paper §4.2): laps, boundary violation, solve times, the RMSE
to the ground truth, the recovery after a grip change.  Plain numpy on the logged arrays of
:func:`metampc_drake.experiments.race.simulate_race` (``state``, ``progress``, ``tire``,
``solve_stats``, ``alpha_mean``, ``plan``, with their times ``t``, ``t_alpha``,
``t_control``); ``track`` is a :class:`~metampc_drake.models.track.Track`.

Figures of one race (``metampc race`` JSON, :func:`figures`):

* ``lap_times``: one per completed lap; lap 1 includes the standing start.  A lap is completed
  when the plant's cumulative progress passes a multiple of the centre-line length.
* ``crashed``: the race stopped early because the car's centre was more than
  ``experiments.race.CRASH_DISTANCE_M`` (0.5 m) beyond a track edge (not completed).
* ``max_boundary_violation_m``: the largest distance of the car's centre beyond the track edge
  pulled in by the MPCC's car margin, ``max(0, e_c − (w_left − margin), −e_c − (w_right −
  margin))`` over the 120 Hz samples of the race's laps (not those logged after the finish, before
  the simulation stopped); 0 if the centre never left the allowed band.
* ``solve_ms``: median, p95, p99, max of the controller's per-step solve time (ms, all tries of a
  step included) over the WARM steps: every solve but the first, each counted once
  (:func:`solve_times`); ``warm_solves``: how many.  ``first_solve_ms``: the first solve apart,
  the cold start at the initialization, before the car moves (no plan to start from; in a new
  process it also loads numba's cached kernels).  ``solver_failures``: steps whose solve failed
  (the fallback plan was applied).
* ``over_budget_share`` (``metampc race`` only, :func:`over_budget`): the share of the warm
  control steps whose solve took longer than the control period (a 30 Hz controller that misses
  its period applies its input late); ``over_budget_steps``: how many.
* ``peak_speed`` (m/s): the largest speed ``|v| = √(v_x² + v_y²)`` of the car's centre of gravity;
  ``peak_v_x`` (m/s): the largest longitudinal velocity v_x, the one the MPCC bounds by
  ``bounds.v_max`` (stages 1..N; the measured state is never bounded), both over the race's laps.
* ``verdict`` (:func:`verdict`): the laps completed, the largest excursion beyond the enforced
  band against :data:`BAND_TOLERANCE_M`, and the warm steps' p99 against the control period.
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
* ``planned_force_error`` (a learning controller, ``metampc race`` with 2 laps or more):
  :func:`planned_force_error` over the plans of laps 2 to the last (from the end of lap 1 to the
  finish); null with 1 lap.
"""

from __future__ import annotations

import numpy as np

LAP_TIME_LIMIT_S = 30.0  #: a lap slower than this counts as not completed
#: a race is within the band when its car's centre never went further than this beyond the
#: enforced band (m): 1 mm, four standard deviations of the lateral drift that the process noise
#: alone causes between two 30 Hz solves (about 0.25 mm at 3 m/s: σ_ω = 0.05 rad/s and
#: σ_vy = 5 mm/s per 120 Hz step, integrated over the 4 steps), which no plan can foresee
BAND_TOLERANCE_M = 1e-3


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


def first_lap_end(run: dict, length: float):
    """Index one past the last lap-1 sample (cumulative progress below ``length``), or None
    if the run did not finish lap 1."""
    idx = np.flatnonzero(run["progress"][:, 1] >= length)
    return None if idx.size == 0 else int(idx[0])


def first_lap_span(run: dict, length: float) -> int:
    """Samples to draw of lap 1: through the first sample at or past ``length`` (all samples if
    the lap is not complete)."""
    idx = np.flatnonzero(run["progress"][:, 1] >= length)
    return int(idx[0]) + 1 if idx.size else len(run["progress"])


def path_to_finish(run: dict, length: float, laps: int) -> dict:
    """The car's path of a race of ``laps`` laps up to its finish, as a plot draws it: the logged
    samples before the finish (cumulative progress below ``laps · length``) and the point where
    it crosses the finish line, interpolated linearly between the samples either side (none of
    the samples logged after the finish, before the simulation stopped); every sample if the
    race did not finish.  ``X``, ``Y`` (m), ``speed`` ``|v|`` (m/s), ``s`` the cumulative progress (m)."""
    x, s_cum = run["state"], run["progress"][:, 1]
    speed = np.hypot(x[:, 3], x[:, 4])
    cols = np.column_stack([x[:, 0], x[:, 1], speed, s_cum])
    goal = laps * length
    past = np.flatnonzero(s_cum >= goal)
    if past.size:
        i = int(past[0])
        if i == 0:
            cols = cols[:1]
        else:
            frac = (goal - s_cum[i - 1]) / (s_cum[i] - s_cum[i - 1])
            cross = cols[i - 1] + frac * (cols[i] - cols[i - 1])
            cross[3] = goal
            cols = np.vstack([cols[:i], cross])
    return {"X": cols[:, 0], "Y": cols[:, 1], "speed": cols[:, 2], "s": cols[:, 3]}


def contouring_error(track, run: dict) -> np.ndarray:
    """``e_c`` (m, left positive) of every logged sample."""
    e_c, _ = track.errors(run["state"][:, 0], run["state"][:, 1], run["progress"][:, 0])
    return e_c


def rmse_equal_progress(run: dict, reference: dict, track) -> float | None:
    """First-lap RMSE of the contouring-offset difference at equal progress (module docstring)."""
    n, m = first_lap_end(run, track.length), first_lap_end(reference, track.length)
    if n is None or m is None:
        return None
    s, s_ref = run["progress"][:n, 1], reference["progress"][:m, 1]
    e, e_ref = contouring_error(track, run)[:n], contouring_error(track, reference)[:m]
    order = np.argsort(s_ref, kind="stable")  # the progress may dither backwards at standstill
    d = e - np.interp(s, s_ref[order], e_ref[order])
    return float(np.sqrt(np.mean(d**2)))


def rmse_equal_time(run: dict, reference: dict, length: float) -> float | None:
    """First-lap RMSE of the position difference at equal time steps (module docstring)."""
    n, m = first_lap_end(run, length), first_lap_end(reference, length)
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


def planned_force_error(run: dict, mpcc, model, tires, t_from: float, t_to: float = np.inf) -> dict:
    """The learned tire model's force error where the MPCC plans: at the slips of every stage of
    every plan logged from ``t_from`` until before ``t_to`` (``plan`` log; ``mpcc``: the controller, for its plan's
    layout and its model's slip angles), ``Φ(s)ᵀα`` at the weights α the plan was computed with
    (its own α entries) against the true Pacejka ``tires`` (N; no grip change).  RMS and max over
    stages, plans and both tires, and the largest planned slip."""
    t_plan, plans = run["t_control"], run["plan"]
    keep = (t_plan >= t_from) & (t_plan < t_to)
    errors, slips = [], []
    L = mpcc.layout
    for z in plans[keep]:
        m = z[L.ia].reshape(model.output_dim, -1)
        U = L.inputs_of(z)
        s = mpcc.model.slip_angles(L.states_of(z)[:len(U)], U)  # (N, 2)
        for i, true in enumerate((tires.front, tires.rear)):
            pred = model.features.batch(s[:, i:i + 1]) @ m[i]
            errors.append(pred - true(s[:, i]))
        slips.append(np.abs(s))
    if not errors:
        return {"plans": 0, "rms_N": None, "max_N": None, "max_planned_slip_rad": None}
    e = np.concatenate(errors)
    return {"plans": int(keep.sum()), "rms_N": float(np.sqrt(np.mean(e ** 2))), "max_N": float(np.max(np.abs(e))),
            "max_planned_slip_rad": float(np.max(np.concatenate(slips)))}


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


def solve_times(solve_stats) -> np.ndarray:
    """Each solve's time (ms) once, in order, from the ``solve_stats`` log (one row per sample:
    solve ms, success, failures, solves, ...): the first sample after the solve counter
    ``solves`` moves.  Element 0 is the first (cold) solve."""
    stats = np.asarray(solve_stats, dtype=float)
    count = stats[:, 3]
    new = (count > 0) & (count != np.r_[0.0, count[:-1]])
    return stats[new, 0]


def over_budget(solve_stats, period_s: float) -> dict:
    """Whether a controller kept its period: of the warm control steps (every solve but the
    first, :func:`solve_times`), the number and share whose solve took longer than ``period_s``;
    no warm solve: share None.  ``first_solve_over_period``: whether the first (cold) solve did,
    which runs at the initialization, before the car moves."""
    ms = solve_times(solve_stats)
    warm = ms[1:]
    over = int(np.count_nonzero(warm > 1e3 * period_s))
    return {"over_budget_steps": over, "over_budget_share": over / warm.size if warm.size else None,
            "first_solve_over_period": bool(ms[0] > 1e3 * period_s) if ms.size else None}


def verdict(result: dict, laps: int, period_s: float, tolerance_m: float | None = None) -> dict:
    """One race's verdict from its figures (:func:`figures`): the laps completed of ``laps``, the
    largest excursion of the car's centre beyond the enforced band (``within_band``: at most
    ``tolerance_m``, default :data:`BAND_TOLERANCE_M`), and the warm steps' p99 solve time
    against the control period ``period_s`` (None: no warm solve).  ``as_asked``: completed and
    within the band (the solve times depend on the machine and its load, the rest is
    reproducible)."""
    tolerance = BAND_TOLERANCE_M if tolerance_m is None else tolerance_m
    excursion = float(result["max_boundary_violation_m"])
    p99 = (result["solve_ms"] or {}).get("p99")
    within_band = excursion <= tolerance
    return {"laps": int(laps), "laps_completed": int(result["laps_completed"]), "completed": bool(result["completed"]),
            "band_excursion_mm": 1e3 * excursion, "band_tolerance_mm": 1e3 * tolerance, "within_band": within_band,
            "p99_ms": p99, "control_period_ms": 1e3 * period_s,
            "within_period_p99": None if p99 is None else bool(p99 <= 1e3 * period_s),
            "as_asked": bool(result["completed"]) and within_band}


def figures(run: dict, track, laps: int, margin: float) -> dict:
    """The race JSON figures of one simulated race (module docstring)."""
    x, progress = run["state"], run["progress"]
    times = lap_times(run["t"], progress[:, 1], track.length, laps)
    ms = solve_times(run["solve_stats"])
    warm = ms[1:]
    final = run["final_solve_stats"]
    racing = progress[:, 1] < laps * track.length  # the samples before the finish
    racing[0] = True
    return {
        "completed": len(times) >= laps and all(dt <= LAP_TIME_LIMIT_S for dt in times),
        "crashed": bool(run.get("crashed", False)),
        "laps_completed": len(times),
        "lap_times": times,
        "max_boundary_violation_m": float(np.max(boundary_violation(track, x[racing], progress[racing, 0], margin))),
        "solve_ms": {"median": float(np.median(warm)), "p95": float(np.percentile(warm, 95)),
                     "p99": float(np.percentile(warm, 99)), "max": float(np.max(warm))} if warm.size else None,
        "warm_solves": int(warm.size),
        "first_solve_ms": float(ms[0]) if ms.size else None,
        "solver_failures": int(final[2]),
        "solves": int(final[3]),
        "peak_speed": float(np.max(np.hypot(x[racing, 3], x[racing, 4]))),
        "peak_v_x": float(np.max(x[racing, 3])),
        "simulated_s": float(run["t"][-1]),
    }
