"""``metampc bench``: the performance figures of the MPCC variants, measured side by side in one process.

Closed loop: the race diagram (:func:`~metampc_drake.builders.build_race_diagram`: plant 120 Hz,
MPCC 30 Hz, process noise, loggers) on the paper track, the ground-truth MPCC (Pacejka features
of the plant's base tire pair, α = [D_f, D_r]), horizon N (default 30) of Ts = 1/30 s, the same
cost, constraints, noise seed and standing start for every solver; one lap (or ``steps`` control
steps).  Solvers:

* ``snopt``, ``ipopt``: the Drake NLP (:class:`~metampc_drake.control.mpcc.Mpcc`) with its
  default options: the lean path, each warm solve started from 2 RTI QPs (SNOPT: passes capped
  at 3 major iterations), see :mod:`metampc_drake.control.mpcc`, "Lean NLP path";
  ``snopt_full``: SNOPT from the shifted plan (``qp_warm_start=0``), the baseline;
* ``rti``: one linearization + one QP per step in stage form (docs/mpcc.md, "RTI"), solved by
  Clarabel through Drake with the numpy model; ``rti_tight``: ``rti`` with the band narrowed by ``bench_variants.RTI_TIGHTENING`` on each side
  (``Mpcc(rti_tightening=...)``; its boundary violation is still measured against the nominal
  ``margin``: see :mod:`metampc_drake.control.mpcc`, "RTI constraint tightening");
* ``casadi_ipopt``: the same NLP in CasADi with IPOPT's exact Hessian and defaults
  (:mod:`metampc_drake.bench.casadi`; skipped when casadi is not installed).  Its
  IPOPT converges to ``tol`` = 1e-8, so its lap is the converged-NLP reference of
  ``lap_time_vs_converged``; ``casadi_ipopt_warm``: the same with IPOPT's warm start
  (``casadi.WARM_START_IPOPT_OPTIONS``: the previous solve's multipliers, shifted, a small
  initial barrier parameter, ``tol`` = 1e-6), the strongest CasADi peer a user would write;
  ``casadi_rti``: an SQP real-time iteration written in CasADi, one QP of the same NLP per step
  (OSQP through CasADi's ``conic``; :mod:`metampc_drake.bench.casadi_rti`);
* ``rti_piqp``: ``rti`` with its QP solved by PIQP (:mod:`metampc_drake.control.qp.piqp`; skipped
  when piqp is not installed); ``rti_fast``: that, and the linearization compiled
  (``model_backend="numba"``); ``rti_riccati``: the QP by the Riccati interior point
  (:mod:`metampc_drake.control.qp.riccati`), the model compiled.

The main job's controller (``mmpc_snopt``, ``mmpc_rti``, ``mmpc_rti_piqp``, ``mmpc_rti_fast``): ``metampc race``'s defaults, i.e. MMPC
from the shipped checkpoint, its tire weights learned online by the BLR, on the unseen tire
(``race_config.UNSEEN_TIRE``) with the MPCC's default horizon (not ``horizon``), solved by SNOPT
(the lean path) or by RTI (``RaceConfig.mpcc``: the races' slip bound, band and speed
bound; ``mmpc_rti``: by Clarabel with the numpy model, the fallback without the
``fast`` extra; ``mmpc_rti_piqp``: solved by PIQP; ``mmpc_rti_fast``: and the model compiled, the
main job where the extra is installed); the same noise seed and standing start.  Their
entries carry the same figures, and ``controller``, ``tire`` and ``N``;
``main_job_lap_time_vs_snopt`` compares their first laps with ``mmpc_snopt``'s.  They race the main
job's laps (2; the ground-truth variants 1) unless ``laps`` is given; every entry records its ``laps``.

Per solver: ``median_ms``, ``p95_ms``, ``p99_ms``, ``max_ms`` of the per-step solve time (the
controller's ``solve_ms``: the whole ``Mpcc.solve`` call, updates included) over the warm steps
(the initialization's cold start is reported apart as ``cold_start_ms``), ``lap_time_s`` (lap 1,
from standstill; null if not completed), ``failures`` (steps that fell back on the shifted plan),
``max_boundary_violation_m``.  ``real_time_factor``: simulated seconds per wall second of the
whole diagram simulation, building and initializing it included (as Drake's
``Simulator.get_actual_realtime_rate``, whose clock also runs through ``Initialize``: here the
controller's cold start); ``real_time_factor_after_initialize``: the same over the
``AdvanceTo`` calls only (the warm closed loop).  ``blr_update_us``:
:func:`time_update_us` (E = 14).
``meta_train_s``: wall seconds of :func:`~metampc_drake.experiments.tires.meta_train_tires`
(E = 14, the shipped 7 × 200-point tire dataset, seed 0) per method.  Each variant first races
:data:`WARM_UP_STEPS` control steps untimed (``warm_up_wall_s``): numba compiles its kernels on their
first call after an install, which would otherwise fall into the first variants' timed steps.

Call :func:`run_bench` after the thread limits are set (``metampc bench`` does:
OMP/OpenBLAS/MKL = 1 before numpy loads, ``torch.set_num_threads(1)``).
"""

from __future__ import annotations

import os
import platform
import time
from importlib.metadata import PackageNotFoundError, version

import numpy as np
import torch

from .variants import (CASADI_SOLVERS, MAIN_JOB_SOLVERS, NUMBA_SOLVERS, PIQP_SOLVERS, RICCATI_SOLVERS, RTI_TIGHTENING,
                             SOLVERS)
from ..learning.blr import RecursiveBLR
from ..control.mpcc import MpccSettings, ground_truth_mpcc
from ..data import SHIPPED, data_path
from ..experiments import tires
from ..experiments.race import simulate_race
from ..learning.pacejka import PacejkaFeatures, pacejka_alpha
from ..models.tires import base_tire_pair
from ..models.track import Track
from ..analysis.metrics import figures

META_METHODS = ("mmpc", "mmpc-gp", "alpaca")
#: control steps of the untimed race before each variant's timed one
WARM_UP_STEPS = 2


class _Timed:
    """A controller problem that records every ``solve`` (solve_ms, success); delegates the rest."""

    def __init__(self, problem):
        self._problem = problem
        self.records = []

    def __getattr__(self, name):
        return getattr(self._problem, name)

    def solve(self, x0, alpha, guess=None):
        sol, z = self._problem.solve(x0, alpha, guess)
        self.records.append((float(sol.solve_ms), bool(sol.success), guess is None))
        return sol, z


#: the ground-truth variants' MPCC: the set-up the bench has always compared the solvers in (the
#: whole track less 0.03 m, 5 m/s, no slip bound, one QP a step with numpy and Clarabel for the RTI)
BENCH_SETTINGS = MpccSettings().replace(band=None, model_backend="numpy", bounds={"v_max": 5.0, "slip_max": None},
                                        rti={"iterations": 1, "extra_iterations": 0, "qp_solver": "clarabel"})


def make_mpcc(solver: str, track, tires, horizon: int):
    """The ground-truth MPCC of ``tires`` with ``solver`` (one of :data:`SOLVERS`) and its α
    (:data:`BENCH_SETTINGS`)."""
    s = BENCH_SETTINGS.replace(horizon=horizon)
    if solver == "casadi_rti":
        from .casadi_rti import CasadiRtiMpcc
        mpcc = CasadiRtiMpcc(track, PacejkaFeatures.of(tires.front), PacejkaFeatures.of(tires.rear),
                             settings=s.replace(solver="snopt", nlp={"qp_warm_start": 0}))
        return mpcc, pacejka_alpha(tires)
    if solver in CASADI_SOLVERS:
        from .casadi import WARM_START_IPOPT_OPTIONS, CasadiMpcc
        mpcc = CasadiMpcc(track, PacejkaFeatures.of(tires.front), PacejkaFeatures.of(tires.rear),
                          settings=s.replace(solver="snopt", nlp={"qp_warm_start": 0}),
                          casadi_options=WARM_START_IPOPT_OPTIONS if solver == "casadi_ipopt_warm" else None)
        return mpcc, pacejka_alpha(tires)
    changes = {
        "rti": {"solver": "rti"},
        "rti_tight": {"solver": "rti", "rti": {"band_tightening": RTI_TIGHTENING}},  # the band narrowed each side
        "rti_piqp": {"solver": "rti", "rti": {"qp_solver": "piqp"}},  # the QP by PIQP
        "rti_fast": {"solver": "rti", "rti": {"qp_solver": "piqp"}, "model_backend": "numba"},  # and the model compiled
        "rti_riccati": {"solver": "rti", "rti": {"qp_solver": "riccati"}, "model_backend": "numba"},
        "snopt_full": {"solver": "snopt", "nlp": {"qp_warm_start": 0}},  # SNOPT from the shifted plan
    }.get(solver, {"solver": solver})
    return ground_truth_mpcc(track, tires, settings=s, **changes)


def main_job(solver: str):
    """The main job's race (``metampc race`` defaults) with ``solver`` (a key of
    :data:`MAIN_JOB_SOLVERS`): (config, track, plant tires, MMPC, its initial α, tire model)."""
    from ..experiments.race import make_controller
    from ..experiments.race_config import RaceConfig
    from ..learning.checkpoint import feature_model_from_checkpoint
    qp_solver = "riccati" if solver in RICCATI_SOLVERS else "piqp" if solver in PIQP_SOLVERS else "clarabel"
    config = RaceConfig(mpcc=MpccSettings().replace(solver=MAIN_JOB_SOLVERS[solver], rti={"qp_solver": qp_solver},
                                                    model_backend="numba" if solver in NUMBA_SOLVERS else "numpy"))
    track, tires = config.load_track(), config.plant_tires()
    model = feature_model_from_checkpoint(str(data_path(SHIPPED["race-car"]["mmpc"])))
    mpcc, alpha = make_controller("mmpc", track, tires, settings=config.mpcc, model=model)
    return config, track, tires, mpcc, alpha, model


def closed_loop(solver: str, *, horizon: int = 30, laps: int | None = None, steps: int | None = None,
                seed: int = 0) -> dict:
    """One closed-loop run of the race diagram with ``solver``; the per-solver figures.  ``laps``:
    None races the variant's own (the ground truth's 1, the main job's ``RaceConfig.laps``)."""
    limit = None if steps is None else steps / 30.0
    if solver in MAIN_JOB_SOLVERS:
        config, track, tires, mpcc, alpha, model = main_job(solver)
        laps = config.laps if laps is None else laps
        timed = _Timed(mpcc)
        t0 = time.perf_counter()
        run = simulate_race(track, tires, timed, alpha, laps=laps, seed=seed, time_limit=limit,
                            tire_model=model, forgetting=config.forgetting)
    else:
        laps = 1 if laps is None else laps
        track, tires = Track.paper(), base_tire_pair()
        mpcc, alpha = make_mpcc(solver, track, tires, horizon)
        timed = _Timed(mpcc)
        t0 = time.perf_counter()
        run = simulate_race(track, tires, timed, alpha, laps=laps, seed=seed, time_limit=limit)
    wall = time.perf_counter() - t0
    fig = figures(run, track, laps, mpcc.margin)
    rec = timed.records
    warm = np.array([r[0] for r in rec[1:]]) if len(rec) > 1 else np.array([r[0] for r in rec])
    out = {
        "median_ms": float(np.median(warm)), "p95_ms": float(np.percentile(warm, 95)),
        "p99_ms": float(np.percentile(warm, 99)), "max_ms": float(np.max(warm)),
        "lap_time_s": float(fig["lap_times"][0]) if fig["lap_times"] else None,
        "lap_times_s": [float(v) for v in fig["lap_times"]],
        "laps": int(laps),
        "completed": bool(fig["completed"]),
        "failures": int(fig["solver_failures"]),
        "max_boundary_violation_m": fig["max_boundary_violation_m"],
        "cold_start_ms": float(rec[0][0]) if rec else None,
        "control_steps": len(rec),
        "simulated_s": fig["simulated_s"],
        "wall_s": wall,
        "initialize_wall_s": run["initialize_wall_s"],
        "advance_wall_s": run["advance_wall_s"],
    }
    if solver in CASADI_SOLVERS:
        from .casadi import casadi_version
        out["casadi"] = casadi_version()
        out["solver_build_s"] = float(mpcc.strategy.build_s)  # excluded from the solve times
    if solver in MAIN_JOB_SOLVERS:
        out.update({"controller": "mmpc", "tire": {"front": tires.front.as_dict(), "rear": tires.rear.as_dict()},
                    "N": int(mpcc.N)})
    return out


def meta_train_seconds(methods=META_METHODS, seed: int = 0) -> dict:
    """Wall seconds of the race-car meta-training (E = 14, shipped tire dataset) per method."""
    data = tires.load_tire_data(data_path("race_car_tire_tasks.npz"))
    out = {}
    for m in methods:
        t0 = time.perf_counter()
        tires.meta_train_tires(data, m, num_features=14, seed=seed, progress=False)
        out[m] = time.perf_counter() - t0
    return out


def _dist_version(name: str):
    try:
        return version(name)
    except PackageNotFoundError:
        return None


def machine() -> dict:
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "numpy": np.__version__,
            "drake": _dist_version("drake"),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "threads": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                        "MKL_NUM_THREADS")}}
    info["torch"] = torch.__version__
    info["torch_threads"] = torch.get_num_threads()
    try:
        from .casadi import casadi_version
        info["casadi"] = casadi_version()
    except ImportError:
        info["casadi"] = None
    return info


def time_update_us(E: int = 14, n: int = 20000, forgetting: float = 1.0, seed: int = 0,
                   batches: int = 20) -> float:
    """Median over ``batches`` batches of the microseconds per ``RecursiveBLR.update``."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((E, E))
    blr = RecursiveBLR(np.zeros(E), A @ A.T + E * np.eye(E), 0.01, forgetting)
    Phi = rng.standard_normal((n, E))
    Y = rng.standard_normal(n).tolist()
    rows = [Phi[i] for i in range(n)]                 # plain (E,) float arrays, as a caller has
    per = max(1, n // batches)
    times = []
    for k in range(0, n - per + 1, per):
        upd = blr.update
        t0 = time.perf_counter()
        for i in range(k, k + per):
            upd(rows[i], Y[i])
        times.append((time.perf_counter() - t0) / per)
    return float(np.median(times) * 1e6)


def run_bench(*, solvers=SOLVERS, horizon: int = 30, laps: int | None = None, steps: int | None = None,
              seed: int = 0, meta_train: bool = True, progress=print) -> dict:
    """All figures of ``metampc bench`` (see the module docstring)."""
    Ts = 1.0 / 30.0
    out = {"config": {"track": "paper", "controller": "ground-truth (base tire pair)", "N": int(horizon),
                      "Ts_s": Ts, "horizon_s": horizon * Ts, "laps": laps, "steps": steps,
                      "seed": seed, "plant_hz": 120, "control_hz": 30},
           "mpcc": {}, "real_time_factor": {}, "real_time_factor_after_initialize": {}}
    for s in solvers:
        if s in CASADI_SOLVERS:
            try:
                import casadi  # noqa: F401  (optional: the [bench] extra)
            except ImportError:
                out["mpcc"][s] = {"skipped": "casadi is not installed (pip install metampc_drake[bench])"}
                out["real_time_factor"][s] = out["real_time_factor_after_initialize"][s] = None
                continue
        if s in PIQP_SOLVERS or s in NUMBA_SOLVERS:
            from ..compiled import available as numba_available
            from ..control.qp import qp_solver_available
            if (s in PIQP_SOLVERS and not qp_solver_available("piqp")) or (s in NUMBA_SOLVERS and not numba_available()):
                out["mpcc"][s] = {"skipped": "piqp or numba is not installed (pip install metampc_drake[fast])"}
                out["real_time_factor"][s] = out["real_time_factor_after_initialize"][s] = None
                continue
        t0 = time.perf_counter()
        closed_loop(s, horizon=horizon, laps=laps, steps=WARM_UP_STEPS, seed=seed)
        warm_up_wall_s = time.perf_counter() - t0
        r = closed_loop(s, horizon=horizon, laps=laps, steps=steps, seed=seed)
        r["warm_up_wall_s"] = warm_up_wall_s
        out["mpcc"][s] = r
        out["real_time_factor"][s] = r["simulated_s"] / r["wall_s"]
        out["real_time_factor_after_initialize"][s] = r["simulated_s"] / r["advance_wall_s"]
        if progress:
            progress(f"{s}: median {r['median_ms']:.1f} ms, p95 {r['p95_ms']:.1f}, p99 {r['p99_ms']:.1f}, "
                     f"max {r['max_ms']:.1f}; lap {r['lap_time_s']}; failures {r['failures']}; "
                     f"real-time factor {out['real_time_factor'][s]:.2f} "
                     f"({out['real_time_factor_after_initialize'][s]:.2f} after initialization)")
    ref = out["mpcc"].get("casadi_ipopt", {}).get("lap_time_s")
    out["lap_time_vs_converged"] = {s: (r["lap_time_s"] / ref - 1.0 if ref and r.get("lap_time_s") else None)
                                    for s, r in out["mpcc"].items() if s not in MAIN_JOB_SOLVERS}
    if any(s in MAIN_JOB_SOLVERS for s in out["mpcc"]):  # the main job's laps (another tire) against SNOPT's
        ref = out["mpcc"].get("mmpc_snopt", {}).get("lap_time_s")
        out["main_job_lap_time_vs_snopt"] = {s: (r["lap_time_s"] / ref - 1.0 if ref and r.get("lap_time_s")
                                                 else None)
                                             for s, r in out["mpcc"].items() if s in MAIN_JOB_SOLVERS}
    snopt, cas = out["mpcc"].get("snopt", {}), out["mpcc"].get("casadi_ipopt", {})
    out["snopt_speedup_vs_casadi_ipopt"] = (cas["median_ms"] / snopt["median_ms"]
                                            if "median_ms" in snopt and "median_ms" in cas else None)
    out["blr_update_us"] = time_update_us(E=14)
    out["meta_train_s"] = meta_train_seconds() if meta_train else {m: None for m in META_METHODS}
    if meta_train and progress:
        progress(f"meta-train s: {out['meta_train_s']}; BLR update {out['blr_update_us']:.2f} us")
    out["machine"] = machine()
    return out
