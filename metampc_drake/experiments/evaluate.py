"""Monte Carlo evaluation of the race-car controllers (paper Fig. "car_lap_rmse", issue 5).

One *realization* is one noise seed: the ground-truth MPCC and every requested method race lap 1
on the same track, tire and process-noise sequence, and each method's first-lap figures are
computed against that ground truth (:func:`metampc_drake.analysis.metrics.rmse_equal_progress`).
Realization ``i`` of a run uses seed ``seed0 + i``.

Output directory
----------------
``DIR/config.json``
    every setting that changes a result (methods, tire, grip change, solver, horizon, track,
    checkpoints with their SHA-256 (a shipped one by name, so that every worker loads its own
    installed copy; a given one by path, which the workers must reach), forgetting, seed0).  A later run in the same directory with
    a different configuration is refused; ``--realizations``, ``--workers`` and
    ``--scheduler`` may differ (they change how many and where, not what).
``DIR/config.toml``
    the same configuration as the user reads and keeps it: :class:`EvaluationConfig` as TOML,
    what ``metampc evaluate --print-config`` prints (:func:`settings_of`), realizations included;
    ``metampc evaluate --config DIR/config.toml --out DIR`` resumes the evaluation (``--out NEW``
    runs it again).  A later run with other settings is refused by ``config.json``, naming them
    by their dotted names; the file is rewritten when the realizations differ.
``DIR/results/seed_SSSSSS.json``
    one file per realization, written atomically (temporary file + ``os.replace``) as soon as
    it finishes, so a killed run loses at most the realizations in flight.  Contents:
    ``{"seed", "methods": {NAME: figures}, "provenance": {"config_sha256", "methods"}}`` with the
    figures of :func:`race_figures` and the lap-1 path (every 4th 120 Hz sample); the provenance
    is the SHA-256 of the canonical ``config.json`` (:func:`config_sha256`) and the method list.
    Everything but ``timing`` (solve times) is reproducible bit for bit per seed.  A restart
    computes only the seeds without a file that proves its realization (:func:`check_result`:
    its seed is the file name's, its methods and configuration hash are this run's, its figures
    well formed); the others are recomputed and counted.  Files of earlier versions, without
    the provenance, are accepted when the rest holds (``config.json`` vouches for them).  A
    directory with results but no ``config.json`` is refused: nothing says what they are.
``DIR/summary.json``
    ``{"methods": {NAME: {"median", "q1", "q3", "n", "n_incomplete", "mean", "whisker_low",
    "whisker_high", "values", ...}}, "paper": ..., "wall_time_s", "workers", ...}`` over seeds
    ``seed0 .. seed0+N−1``; ``DIR/rmse_box.png``, the box plot.

Engines: in-process for one worker, a local process pool (``spawn``; its workers end when the
parent process does, even after a SIGKILL) for several, or a Dask ``distributed.Client`` at a
scheduler address.  Each worker builds its own diagrams (Drake
systems do not pickle) and returns plain JSON-able values, so results are identical per seed
whatever the engine.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import Counter
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..analysis import metrics
from ..control.mpcc import DEFAULT_QP_WARM_START, MpccSettings, default_solver_options
from ..control.mpcc.cold_starts import ColdStartMemo
from ..data import SHIPPED, data_path
from ..files import file_kind, open_regular, write_text_atomic
from ..learning.checkpoint import CheckpointError, feature_model_from_checkpoint, load_checkpoint, read_checkpoint
from . import race as exp
from .race import CONTROLLERS, LEARNED
from ..config.fields import SettingsError
from ..config.toml import dumps, parse
from .evaluation_config import DEFAULT_METHODS, HEADER, EvaluationConfig, changed_paths
from .race_config import RaceConfig

RESULTS = "results"
PATH_STRIDE = 4  #: keep every 4th 120 Hz sample of the lap-1 path (30 Hz)


class EvaluationError(Exception):
    """A problem with an evaluation directory or configuration (printed as one line)."""


def _sha256(path) -> str:
    h = hashlib.sha256()
    try:
        with open_regular(path) as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as e:
        raise EvaluationError(f"cannot read {path}: {e.strerror or e}") from None
    return h.hexdigest()


def _read_json(path: Path):
    """The parsed JSON of the regular file ``path`` (a FIFO or device refused at once, not waited on)."""
    with open_regular(path) as f:
        return json.loads(f.read().decode("utf-8"))


def make_config(methods=DEFAULT_METHODS, *, checkpoints=None, seed0: int = 0, mpcc=None, **race) -> dict:
    """:func:`evaluation_config` of a :class:`RaceConfig` built from ``race`` (its fields; ``mpcc``
    the MPCC's settings, a :class:`MpccSettings` or a dict of changes to the defaults) with laps 1
    and ``seed0`` the first noise seed."""
    settings = mpcc if isinstance(mpcc, MpccSettings) else MpccSettings().replace(**(mpcc or {}))
    return evaluation_config(methods, RaceConfig(laps=1, seed=seed0, mpcc=settings, **race), checkpoints)


#: the format of an evaluation's configuration (a directory of another format is refused)
CONFIG_FORMAT = 2


def evaluation_config(methods, race: RaceConfig, checkpoints=None) -> dict:
    """The JSON-able configuration of an evaluation (everything that changes a result).

    ``race``: the races' set-up (:class:`RaceConfig`, its ``seed`` the first noise seed and
    ``laps`` 1: the RMSE is of lap 1; its ``mpcc`` every method's and the reference's);
    ``checkpoints``: method -> path for the learned methods (default: the shipped ones).  A
    ``time_limit`` (s) stops every race early (quick checks; a lap not finished has no RMSE).  The
    configuration holds the race's settings as :meth:`RaceConfig.to_dict` gives them (the track's
    path resolved), the solver's resolved options and the track's and checkpoints' SHA-256.
    """
    methods = list(dict.fromkeys(methods))
    bad = [m for m in methods if m not in CONTROLLERS]
    if bad or not methods:
        raise EvaluationError(f"unknown method(s) {', '.join(bad) or '(none)'}; choose from {', '.join(CONTROLLERS)}")
    ckpts = {}
    for m in methods:
        if m in LEARNED:
            given = (checkpoints or {}).get(m)
            path = Path(given).resolve() if given else data_path(SHIPPED["race-car"][m])
            if not path.exists():
                raise EvaluationError(f"checkpoint of {m} not found: {path}")
            try:
                ckpt, sha = read_checkpoint(path)
            except CheckpointError as e:
                raise EvaluationError(str(e)) from None
            if (ckpt["method"], ckpt["system"]) != (m, "race-car"):
                raise EvaluationError(f"checkpoint {path} is a {ckpt['system']} checkpoint of method "
                                      f"{ckpt['method']!r}, not a race-car one of {m!r}")
            # a shipped checkpoint by name, so that workers on other machines find their own copy
            ckpts[m] = {"path": str(path)} if given else {"shipped": SHIPPED["race-car"][m]}
            ckpts[m]["sha256"] = sha
    track = race.track
    settings = race.replace(track=None if track is None else str(Path(track).resolve())).to_dict()
    s = race.mpcc
    return {"format": CONFIG_FORMAT, "methods": methods, "race": settings,
            "solver_options": _solver_options(s.solver, s.rti.qp_solver),
            "track_sha256": None if track is None else _sha256(track), "checkpoints": ckpts}


def config_sha256(config: dict) -> str:
    """SHA-256 of the canonical JSON of ``config`` (sorted keys, no spaces): what a result file
    carries to prove which configuration it belongs to."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def settings_of(config: dict, realizations: int) -> EvaluationConfig:
    """The :class:`EvaluationConfig` of an evaluation ``config`` (:func:`evaluation_config`) run
    over ``realizations`` seeds: what ``DIR/config.toml`` holds."""
    given = {m: e["path"] for m, e in config["checkpoints"].items() if "path" in e}
    return EvaluationConfig.from_dict({**config["race"], "methods": config["methods"], "realizations": realizations,
                                       "checkpoints": given})


def race_config_of(config: dict, seed: int) -> RaceConfig:
    """The :class:`RaceConfig` of an evaluation ``config``'s races on noise seed ``seed``."""
    return RaceConfig.from_dict({**config["race"], "seed": seed})


def _solver_options(solver: str, qp_solver: str = "clarabel") -> dict:
    """The MPCC's default options for ``solver`` (``qp_solver`` in RTI mode; a changed default
    changes every result)."""
    options = default_solver_options(solver, qp_solver)
    if solver in ("snopt", "ipopt"):  # the lean path's SQP warm start (a change refuses older directories)
        return {**options, "qp_warm_start": DEFAULT_QP_WARM_START}
    return {"qp_solver": qp_solver, **options} if solver == "rti" else options


def race_figures(track, run: dict, reference: dict | None, margin: float) -> dict:
    """Per-method figures of one realization (plain floats; the lap-1 path at 30 Hz)."""
    fig = metrics.figures(run, track, 1, margin)
    n = metrics.first_lap_end(run, track.length)
    end = len(run["t"]) if n is None else n
    e_c = metrics.contouring_error(track, run)[:end:PATH_STRIDE]
    out = {"completed": fig["completed"], "crashed": fig["crashed"], "lap_time_s": fig["lap_times"][0] if fig["lap_times"] else None,
           "max_boundary_violation_m": fig["max_boundary_violation_m"],
           "solver_failures": fig["solver_failures"], "solves": fig["solves"],
           # the only wall-clock figures (not reproducible): the warm steps, the first solve apart
           "timing": {"solve_ms": fig["solve_ms"], "first_solve_ms": fig["first_solve_ms"]},
           "rmse_vs_ground_truth": None, "rmse_vs_ground_truth_time": None,
           "path": {"X": run["state"][:end:PATH_STRIDE, 0].tolist(), "Y": run["state"][:end:PATH_STRIDE, 1].tolist(),
                    "s": run["progress"][:end:PATH_STRIDE, 1].tolist(), "e_c": e_c.tolist()}}
    if reference is not None:
        out["rmse_vs_ground_truth"] = metrics.rmse_equal_progress(run, reference, track)
        out["rmse_vs_ground_truth_time"] = metrics.rmse_equal_time(run, reference, track.length)
    return out


def _checkpoint_path(entry: dict) -> Path:
    """The file of a configuration's checkpoint entry, checked against its SHA-256."""
    path = data_path(entry["shipped"]) if "shipped" in entry else Path(entry["path"])
    if _sha256(path) != entry["sha256"]:
        raise EvaluationError(f"checkpoint {path} differs from the one this evaluation was started with")
    return path


#: the first cold starts of this process's controllers (every realization starts from the same
#: state and prior: the same computation, done once per process; exact)
_COLD_STARTS = ColdStartMemo()


def realization(config: dict, seed: int) -> dict:
    """Race the ground truth and every method of ``config`` on noise seed ``seed`` (lap 1).

    Runs in any process (a pool or Dask worker): builds its own track, models and diagrams; the
    controllers' first cold starts come from the process's :class:`ColdStartMemo` after the first
    realization (so the first step's solve time is the memo's, not the NLP's).
    """
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    torch.set_num_threads(1)
    race = race_config_of(config, seed)
    track, tires = race.load_track(), race.plant_tires()
    reference, gt = exp.reference_race(race, track, tires, cold_start_memo=_COLD_STARTS, full_logs=False)
    results = {}
    for method in config["methods"]:
        if method == "ground-truth":
            results[method] = race_figures(track, reference, None, gt.margin)
            continue
        model = None
        if method in exp.LEARNED:
            model = feature_model_from_checkpoint(load_checkpoint(_checkpoint_path(config["checkpoints"][method])))
        run, mpcc = exp.run_controller(method, race, track, tires, model=model, cold_start_memo=_COLD_STARTS,
                                       full_logs=False)
        results[method] = race_figures(track, run, reference, mpcc.margin)
    return {"seed": int(seed), "methods": results}


# ----------------------------------------------------------------------------- the directory

def _result_path(out: Path, seed: int) -> Path:
    return out / RESULTS / f"seed_{seed:06d}.json"


def _write_atomic(path: Path, payload: dict):
    write_text_atomic(path, json.dumps(payload) + "\n")


def _number(value, *, none=False) -> bool:
    return (value is None and none) or (isinstance(value, (int, float)) and not isinstance(value, bool))


def _count(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _figures_problem(fig) -> str | None:
    """What is wrong with one method's figures of a result file (None: well formed)."""
    if not isinstance(fig, dict):
        return "figures are not an object"
    if not isinstance(fig.get("completed"), bool) or not isinstance(fig.get("crashed", False), bool):
        return "'completed'/'crashed' are not true/false"
    for key in ("lap_time_s", "rmse_vs_ground_truth", "rmse_vs_ground_truth_time"):
        if not _number(fig.get(key), none=True) or (fig.get(key) is not None and not math.isfinite(fig[key])):
            return f"{key!r} is not a finite number or null"
    if not _number(fig.get("max_boundary_violation_m"), none=True):
        return "'max_boundary_violation_m' is not a number"
    if not (_count(fig.get("solver_failures")) and _count(fig.get("solves"))):
        return "'solver_failures'/'solves' are not counts"
    if not isinstance(fig.get("path"), dict):
        return "'path' is not an object"
    return None


def check_result(payload, config: dict, seed: int, digest: str | None = None) -> str | None:
    """Why ``payload`` (a parsed result file) does not prove that it is realization ``seed`` of
    ``config``, or None if it does (``digest``: :func:`config_sha256` of ``config``)."""
    if not isinstance(payload, dict):
        return "not an object"
    if not _count(payload.get("seed")) or payload["seed"] != seed:
        return f"its seed {payload.get('seed')!r} is not the file's {seed}"
    methods = payload.get("methods")
    if not isinstance(methods, dict) or set(methods) != set(config["methods"]):
        return "its methods are not this evaluation's"
    provenance = payload.get("provenance")
    if provenance is not None:  # absent in files of earlier versions: config.json vouches for them
        if not isinstance(provenance, dict):
            return "its provenance is not an object"
        if provenance.get("config_sha256") != (digest or config_sha256(config)):
            return "its configuration hash is not this evaluation's"
        if provenance.get("methods") != list(config["methods"]):
            return "its method list is not this evaluation's"
    for name, fig in methods.items():
        problem = _figures_problem(fig)
        if problem is not None:
            return f"method {name!r}: {problem}"
    return None


def _read_result(path: Path, config: dict, seed: int, digest: str | None = None) -> tuple[dict | None, str | None]:
    """(payload, None) for a file that proves realization ``seed``; (None, None) when there is no
    file; (None, why) when there is one that does not."""
    if not path.exists():
        return None, None
    if not path.is_file():
        raise EvaluationError(f"{path}: not a regular file; remove it")
    try:
        payload = _read_json(path)
    except (OSError, ValueError, RecursionError):
        return None, "not readable JSON"
    problem = check_result(payload, config, seed, digest)
    return (None, problem) if problem else (payload, None)


#: the files an evaluation only writes in its directory (``config.toml`` rewritten from
#: ``config.json``), and all its files there (``config.json`` is read too, when resuming), beside the
#: ``results`` folder
OUTPUT_FILES = ("config.toml", "summary.json", "rmse_box.png")
CONFIG_TOML = OUTPUT_FILES[0]
DIRECTORY_FILES = ("config.json", *OUTPUT_FILES)


def check_directory(out) -> None:
    """Refuse (:class:`EvaluationError`) a directory whose own files are not regular files or whose
    ``results`` is not a folder: before any race, not after the run."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise EvaluationError(f"{out}: exists and is not a directory")
    for name in DIRECTORY_FILES:
        path = out / name
        if path.exists() and not path.is_file():
            raise EvaluationError(f"{path} is {file_kind(path.stat().st_mode)}, not a regular file: remove it or use another "
                                  "--out")
    results = out / RESULTS
    if results.exists() and not results.is_dir():
        raise EvaluationError(f"{results} is {file_kind(results.stat().st_mode)}, not a directory")


def _difference(earlier: dict, config: dict, realizations: int) -> str:
    """What differs between an evaluation directory's ``config.json`` and this run's ``config``:
    the dotted names of the settings (as ``--set`` takes them), else the configuration's keys."""
    keys = sorted(k for k in set(earlier) | set(config) if earlier.get(k) != config.get(k))
    try:
        names = changed_paths(settings_of(earlier, realizations).to_dict(), settings_of(config, realizations).to_dict())
    except (SettingsError, KeyError, TypeError, AttributeError):  # a configuration of another format
        return ", ".join(keys)
    return ", ".join(names + [k for k in keys if k not in ("race", "methods", "checkpoints")] or keys)


def prepare_directory(out, config: dict, realizations: int | None = None) -> Path:
    """Create ``out`` or check that its earlier run used the same configuration (its
    ``config.json``); write ``config.toml``, the same configuration as TOML, for ``realizations``
    (None: not)."""
    out = Path(out)
    cfg_path = out / "config.json"
    check_directory(out)
    try:
        settings = None if realizations is None else settings_of(config, realizations)
    except SettingsError as e:
        raise EvaluationError(f"the evaluation's configuration: {e}") from None
    if not cfg_path.exists() and (out / RESULTS).is_dir() and any((out / RESULTS).glob("seed_*.json")):
        raise EvaluationError(f"{out} has results but no config.json: nothing says which configuration they "
                              "belong to; use another --out or remove the directory")
    try:
        (out / RESULTS).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise EvaluationError(f"cannot create {out / RESULTS}: {e.strerror or e}") from None
    if cfg_path.exists():
        try:
            earlier = _read_json(cfg_path)
        except OSError as e:
            raise EvaluationError(f"cannot read {cfg_path}: {e.strerror or e}") from None
        except (ValueError, RecursionError) as e:
            raise EvaluationError(f"{cfg_path}: not valid JSON ({e})") from None
        if earlier != config:
            diff = _difference(earlier, config, realizations or 1) if isinstance(earlier, dict) else "all"
            raise EvaluationError(f"{out} holds an evaluation with other settings ({diff}); use another --out, or "
                                  f"its configuration (--config {out / CONFIG_TOML}) to resume it")
    else:
        _write_atomic(cfg_path, config)
    if settings is not None:
        text = dumps(settings, HEADER)
        toml_path = out / CONFIG_TOML
        if not toml_path.exists() or toml_path.read_text(encoding="utf-8") != text:
            write_text_atomic(toml_path, text, what=str(toml_path))
    for stale in (out / RESULTS).glob(".*.tmp"):  # files of realizations killed in flight
        stale.unlink()
    return out


def audit_results(out: Path, config: dict, realizations: int) -> tuple[list, dict]:
    """(seeds to compute, {seed: why its file was refused}) of seeds ``seed0`` to ``seed0+N−1``."""
    digest = config_sha256(config)
    todo, refused = [], {}
    for seed in range(config["race"]["seed"], config["race"]["seed"] + realizations):
        payload, problem = _read_result(_result_path(out, seed), config, seed, digest)
        if payload is None:
            todo.append(seed)
        if problem is not None:
            refused[seed] = problem
    return todo, refused


def _die_with_parent(parent: int):
    """Pool worker initializer: exit as soon as the parent process is gone (a SIGKILLed parent
    cannot shut its pool down; the orphaned worker is re-parented, which this thread notices);
    Ctrl-C is the parent's to handle."""
    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)
    if os.getppid() != parent:
        os._exit(1)
    # a Ctrl-C at a terminal reaches the whole process group: the parent reports it (one line, 130)
    # and shuts the pool down; a worker's own KeyboardInterrupt would only add a traceback
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


#: realizations a pool worker races before a fresh process replaces it.  pydrake 1.51 keeps every
#: diagram with a Python LeafSystem alive until its process ends (RobotLocomotion/drake issues
#: 22515, 23924), about 30 MB per realization: a worker that raced 400 of them held 12 GB.  A
#: new worker pays its imports and first cold starts again (a few seconds).
REALIZATIONS_PER_WORKER = 40


def process_pool(workers: int) -> ProcessPoolExecutor:
    """A ``spawn`` process pool whose workers end with this process."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_die_with_parent, initargs=(os.getpid(),))


def recycled_map(fn, args, workers: int, tasks_per_worker: int):
    """Yield ``fn(*a)`` for every ``a`` of ``args``, in completion order, from ``workers`` processes,
    each replaced by a fresh one after ``tasks_per_worker`` tasks.  Each process is a one-worker
    pool given one task at a time and shut down at its limit.  (Not ``max_tasks_per_child``: with
    tasks queued, Python 3.11–3.14's executor stops replacing the workers that reach it and hangs;
    CPython issue gh-115634.)"""
    todo = iter(args)
    slots = [[None, tasks_per_worker] for _ in range(max(1, workers))]  # [pool, tasks it ran]
    running = {}

    def feed(slot):
        a = next(todo, None)
        if a is None:
            return
        if slot[1] >= tasks_per_worker:  # its process is idle (one task at a time): replace it
            if slot[0] is not None:
                slot[0].shutdown(wait=True)
            slot[0], slot[1] = process_pool(1), 0
        running[slot[0].submit(fn, *a)] = slot
        slot[1] += 1

    try:
        for slot in slots:
            feed(slot)
        while running:
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                slot = running.pop(future)
                result = future.result()
                feed(slot)
                yield result
    finally:
        for pool, _ in slots:
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)


def engine_of(workers: int, scheduler: str | None, realizations: int) -> str:
    """Where :func:`evaluate` races: on a Dask cluster, in this process (one worker and at most
    :data:`REALIZATIONS_PER_WORKER` realizations), or in a process pool (its workers recycled)."""
    if scheduler is not None:
        return "dask"
    return "in-process" if workers <= 1 and realizations <= REALIZATIONS_PER_WORKER else "process-pool"


#: s: how long :func:`check_scheduler` waits for the scheduler's port to answer
SCHEDULER_TIMEOUT_S = 5.0
#: the schemes of a Dask scheduler address that are reached over TCP (a bare HOST:PORT is tcp)
SCHEDULER_SCHEMES = ("tcp", "tls", "ws", "wss")


class SchedulerError(EvaluationError):
    """A ``--scheduler`` address that is malformed or where nothing answers."""


def check_scheduler(address: str, timeout: float = SCHEDULER_TIMEOUT_S) -> None:
    """Refuse (:class:`SchedulerError`) a Dask scheduler address that is not ``SCHEME://HOST:PORT``
    (or ``HOST:PORT``) over TCP, whose port does not accept a connection within ``timeout`` s, or
    when Dask is not installed: before the evaluation directory is made, not after Dask's own
    30 s of retries."""
    import socket
    from urllib.parse import urlsplit
    text = address.strip()
    parts = urlsplit(text if "://" in text else f"tcp://{text}")
    try:
        host, port = parts.hostname, parts.port
    except ValueError:
        host = port = None
    if parts.scheme not in SCHEDULER_SCHEMES or not host or port is None or parts.path not in ("", "/"):
        raise SchedulerError(f"--scheduler {address!r} is not a Dask scheduler address: expected "
                             f"SCHEME://HOST:PORT with SCHEME one of {', '.join(SCHEDULER_SCHEMES)} "
                             "(e.g. tcp://127.0.0.1:8786)")
    try:
        import distributed  # noqa: F401  (the [dask] extra)
    except ImportError:
        raise SchedulerError("--scheduler needs Dask: pip install 'dask[distributed]' (the dask extra)") from None
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError as e:
        why = "no answer" if isinstance(e, TimeoutError) else (e.strerror or str(e))
        raise SchedulerError(f"--scheduler {address}: nothing answers at {host}:{port} within {timeout:g} s "
                             f"({why}); start `dask scheduler` there, or drop --scheduler") from None


def _run_engine(config, seeds, workers, scheduler):
    """Yield finished realizations in completion order."""
    if scheduler is not None:
        from distributed import Client, as_completed as dask_completed  # optional: the [dask] extra
        with Client(scheduler) as client:
            futures = client.map(realization, [config] * len(seeds), seeds, pure=False)
            for future in dask_completed(futures):
                yield future.result()
    elif engine_of(workers, scheduler, len(seeds)) == "in-process":
        for seed in seeds:
            yield realization(config, seed)
    else:
        yield from recycled_map(realization, [(config, seed) for seed in seeds], workers, REALIZATIONS_PER_WORKER)


def compile_kernels(config: dict, log=None) -> dict:
    """Compile what numba's cache lacks of the evaluation's kernels once, in this process, before
    any worker starts (every worker would compile them again, at once): a warm-up race of a
    learning method (its kernels include the ground truth's) when a kernel is not cached,
    announced through ``log`` (:func:`metampc_drake.experiments.race.warm_up`)."""
    race = race_config_of(config, config["race"]["seed"])
    learned = [m for m in config["methods"] if m in LEARNED]
    controller = learned[0] if learned else "ground-truth"
    model = None
    if learned:
        from ..compiled import cache
        cold = cache.cold_kernels(exp.kernel_modules(race.mpcc, True))
        if cold is not None and not cold:  # (before the track, the tires and the checkpoint are read)
            return {"backend": race.mpcc.model_backend, "cold_kernels": 0, "warm_up_s": None}
        model = feature_model_from_checkpoint(load_checkpoint(_checkpoint_path(config["checkpoints"][controller])))
    track, tires = race.load_track(), race.plant_tires()
    return exp.warm_up(controller, race, track, tires, model=model, only_if_cold=True,
                       announce=None if log is None else (lambda message: log(f"evaluate: {message}")))


def _stderr(message: str):
    print(message, file=sys.stderr)


def evaluate(config: dict, realizations: int, out, *, workers: int = 1, scheduler: str | None = None,
             progress: bool = True, plot: bool = True, log=_stderr) -> dict:
    """Run (or resume) an evaluation into ``out``; returns the summary (also ``summary.json``).
    Result files that do not prove their realization are recomputed, and ``log`` says how many."""
    for entry in config["checkpoints"].values():  # before any worker starts
        _checkpoint_path(entry)
    if scheduler is not None:  # before the directory is made
        check_scheduler(scheduler)
    out = prepare_directory(out, config, realizations)
    todo, refused = audit_results(out, config, realizations)
    if refused:
        reasons = Counter(refused.values())
        log(f"evaluate: recomputing {len(refused)} result file(s) that do not prove their realization: "
            + "; ".join(f"{n} × {why}" for why, n in reasons.items()))
    digest = config_sha256(config)
    if todo and scheduler is None:  # (a scheduler's workers have their own caches)
        compile_kernels(config, log)
    start = time.perf_counter()
    bar = tqdm(total=realizations, initial=realizations - len(todo), unit="realization",
               disable=not progress, desc="evaluate")
    for result in _run_engine(config, todo, workers, scheduler):
        result["provenance"] = {"config_sha256": digest, "methods": list(config["methods"])}
        _write_atomic(_result_path(out, result["seed"]), result)
        bar.update(1)
    bar.close()
    wall = time.perf_counter() - start
    summary = summarize(out, config, realizations)
    summary.update({"wall_time_s": wall, "computed": len(todo), "workers": workers, "scheduler": scheduler,
                    "engine": engine_of(workers, scheduler, len(todo))})
    _write_atomic(out / "summary.json", summary)
    if plot:
        from ..analysis.plotting import plot_rmse_box  # here: plotting selects matplotlib's Agg backend
        plot_rmse_box(summary, out / "rmse_box.png")
    return summary


def box_stats(values) -> dict:
    """Median, quartiles and Tukey whiskers (furthest data within 1.5 IQR) of ``values``."""
    v = np.sort(np.asarray(values, dtype=float))
    if v.size == 0:
        return {"median": None, "q1": None, "q3": None, "whisker_low": None, "whisker_high": None,
                "mean": None, "n_outliers": 0}
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    lo, hi = q1 - 1.5 * (q3 - q1), q3 + 1.5 * (q3 - q1)
    inside = v[(v >= lo) & (v <= hi)]
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "whisker_low": float(inside.min()),
            "whisker_high": float(inside.max()), "mean": float(v.mean()),
            "n_outliers": int(v.size - inside.size)}


PAPER_NAMES = {"mmpc": "MMPC", "mmpc-gp": "MMPC-GP", "alpaca": "Alpaca"}


def path_rmse(path: dict, reference: dict) -> float | None:
    """The equal-progress RMSE (``race_metrics.rmse_equal_progress``) of two logged lap-1 paths
    (``race_figures``' ``path``: progress ``s`` and offset ``e_c`` at 30 Hz)."""
    s, e = np.asarray(path["s"], float), np.asarray(path["e_c"], float)
    s_ref, e_ref = np.asarray(reference["s"], float), np.asarray(reference["e_c"], float)
    if s.size == 0 or s_ref.size == 0:
        return None
    order = np.argsort(s_ref, kind="stable")
    return float(np.sqrt(np.mean((e - np.interp(s, s_ref[order], e_ref[order])) ** 2)))


def noise_floor(per_seed: dict) -> list:
    """The ground truth against itself under another noise seed: :func:`path_rmse` of the
    ground-truth lap of seed ``k + 1`` against that of seed ``k``, for consecutive completed seeds."""
    seeds = sorted(per_seed)
    out = []
    for a, b in zip(seeds, seeds[1:]):
        fa, fb = per_seed[a], per_seed[b]
        if b == a + 1 and fa["completed"] and fb["completed"]:
            value = path_rmse(fb["path"], fa["path"])
            if value is not None:
                out.append(value)
    return out


def summarize(out, config: dict, realizations: int) -> dict:
    """``summary.json`` contents from the result files of seeds ``seed0`` to ``seed0+N−1``."""
    out = Path(out)
    seeds = list(range(config["race"]["seed"], config["race"]["seed"] + realizations))
    per = {m: [] for m in config["methods"]}
    gt_by_seed = {}
    digest = config_sha256(config)
    for seed in seeds:
        payload, _ = _read_result(_result_path(out, seed), config, seed, digest)
        if payload is None:  # missing or not proven: never counted
            continue
        for m, fig in payload["methods"].items():
            per[m].append(fig)
        if "ground-truth" in payload["methods"]:
            gt_by_seed[seed] = payload["methods"]["ground-truth"]
    paper = json.loads(data_path("paper_figures.json").read_text())["race_car_first_lap_cumulative_rmse"]["boxes"]
    methods = {}
    for m, figs in per.items():
        rmse = [f["rmse_vs_ground_truth"] for f in figs if f["rmse_vs_ground_truth"] is not None]
        rmse_t = [f["rmse_vs_ground_truth_time"] for f in figs if f["rmse_vs_ground_truth_time"] is not None]
        laps = [f["lap_time_s"] for f in figs if f["lap_time_s"] is not None]
        entry = box_stats(rmse) if m != "ground-truth" else box_stats([])
        entry.update({"n": len(figs), "n_rmse": len(rmse), "n_incomplete": sum(not f["completed"] for f in figs),
                      "n_crashed": sum(bool(f.get("crashed")) for f in figs),
                      "values": rmse, "rmse_time": box_stats(rmse_t),
                      "lap_time_s": box_stats(laps),
                      "solver_failures": int(sum(f["solver_failures"] for f in figs)),
                      "solves": int(sum(f["solves"] for f in figs)),
                      "max_boundary_violation_m": max((f["max_boundary_violation_m"] for f in figs), default=None),
                      "paper": paper.get(PAPER_NAMES.get(m, ""), None)})
        methods[m] = entry
    floors = {"ground_truth_other_noise": dict(box_stats(noise_floor(gt_by_seed)), about=(
        "the ground-truth lap of seed k+1 against that of seed k (30 Hz paths): what noise alone moves"))}
    return {"methods": methods, "floors": floors, "realizations": realizations, "seeds": [seeds[0], seeds[-1]] if seeds else [],
            "metric": "rmse_vs_ground_truth: first-lap RMS of the contouring-offset difference to the "
                      "ground-truth MPCC at equal progress, same noise seed (m)",
            "config": config}
