"""Race-car tire data and meta-training (paper §4.2, Algorithm 1 lines 1–2; issue "Learn the tires online").

Data collection (:func:`collect_tire_data`)
--------------------------------------------
For each of the 7 meta-training tasks (:func:`~metampc_drake.models.tires.all_task_tire_pairs`, front
rule ``D_f = D_r l_r / l_f``) that task's own GROUND-TRUTH MPCC (it knows the task's tires; RTI in
deviation variables, no slip bound, the races' band and speed bound) races one lap of the paper track (``Track.paper()``) in the
race diagram (``experiments.race.simulate_race``) with the plant's tires set to that task, process
noise on (the plant's default level), noise seed ``seed0 + i`` for task ``i``: the slips of a
racing line (``controller="nominal"``, the base tire's MPCC on every task, gives the slips of a
controller whose model is wrong, spins included).  From the LOGGED 120 Hz signals only (never from the true tire
function) each step ``k → k+1`` gives one sample per tire:

* logged alignment: ``state[k+1] = plant(state[k], u[k])`` (checked in the tests);
* force ``(F_f, F_r) = lateral_forces_from_states(x_k, x_{k+1}, u_k, 1/120)`` — the finite-difference
  inversion of the lateral dynamics, evaluated at the step MIDPOINT ``x̄ = (x_k + x_{k+1})/2``;
* slip ``(s_f, s_r) = slip_angles(x̄, u_k)`` at the SAME midpoint, so slip and force refer to the same
  instant (the convention ``lateral_forces_from_states`` documents).  Noise-free, the observed force
  then equals the true Pacejka force at the midpoint slip up to the O(dt²) finite-difference error
  (bounded in ``tests/test_tire_data.py``); the plant's process noise adds to it;
* samples with ``min(v_x,k, v_x,k+1) < 0.3 m/s`` are rejected (standing start);
* ``points_per_task`` samples are picked evenly spaced over the remaining steps of the lap, with a
  seeded random phase (``numpy.random.default_rng(seed)``, stride = n_valid / points).

The lateral tire curve is odd, ``F(−s) = −F(s)``, and a counter-clockwise track visits one sign of
slip far more than the other: meta-training (:func:`meta_train_tires`, ``mirror=True``) adds every
sample's mirror image ``(−s, −F)`` (:func:`mirrored`), so that the basis and the prior see both.

Dataset file (:func:`save_tire_data`, format ``metampc_drake.tire_tasks``): per task ``i``
``task{i}_s`` (P, 2) slips [front, rear] (rad), ``task{i}_F`` (P, 2) forces [front, rear] (N),
``task{i}_index`` (P,) step indices k, ``task{i}_tires`` (6,) ``[B_f, C_f, D_f, B_r, C_r, D_r]``,
``task{i}_seed``, plus the logged ``task{i}_state`` (K, 6), ``task{i}_u`` (K, 2), ``task{i}_t`` (K,)
and a JSON ``info`` string describing the collection.

Meta-training (:func:`meta_train_tires`)
-----------------------------------------
The basis input is the slip (d = 1), the outputs are the front and rear force.  Front and rear slips
differ, so one task with ``D_out = 2`` (which needs shared inputs) does not apply.  Instead
``features.training.meta_train`` is run on 14 SINGLE-OUTPUT tasks over one shared basis — the 7 front
tasks ``(s_f, F_f)`` and the 7 rear tasks ``(s_r, F_r)`` — which yields one basis, one noise variance
σ² and the basis prior (D = 1).  The 2-output checkpoint (output 0 = front, 1 = rear) is then
assembled here:

* basis: the meta-trained one, unchanged;  noise_var: ``[σ², σ²]`` (one σ² was learned for all 14 tasks);
* MMPC / MMPC-GP prior, per output: recompute each task's BLR posterior in original units
  (:func:`metampc_drake.learning.blr.batch_posterior` with the meta-trained basis prior and σ² — identical to
  the posteriors inside ``meta_train``, BLR being scale-equivariant), then the task-moments rule
  (:func:`~metampc_drake.learning.training.task_moments`, spread = ``prior_spread``, default
  :data:`PRIOR_SPREAD` = 1: a wider prior lets the curve beyond the slips seen so far swing by
  about the force itself, docs/history.md, "The tire model")
  over the 7 FRONT posteriors for output 0 and over the 7 REAR posteriors for output 1;
* ALPaCA prior: the learned ALPaCA prior ``N(ᾱ₀, σ²Λ₀⁻¹)`` (shared by all 14 tasks) for both outputs.

``checkpoint['prior']['rule']`` states which rule was applied; ``checkpoint['training']`` keeps
meta_train's record (objective, 14 task labels, steps, seconds, final loss, parameter counts) plus
``tire_assembly`` (what was done) and the per-output task posterior means.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..files import write_atomic
from ..learning import blr
from ..builders import RACE_PLANT_DT
from ..control.mpcc import MpccSettings
from ..learning.checkpoint import features_from_spec, make_checkpoint
from ..learning.training import TASK_MOMENTS_RULE, meta_train, task_moments
from ..models.race_car import PAPER_PARAMS, lateral_forces_from_states, slip_angles
from ..models.tires import all_task_tire_pairs
from ..models.track import Track
from . import race
from .dataset_file import MAX_TASKS, DatasetError, NpzReader

DATASET_FORMAT = "metampc_drake.tire_tasks"
DATASET_VERSION = 1
VX_REJECT = 0.3  #: samples with v_x below this (m/s) at either end of the step are rejected
OUTPUTS = ("front", "rear")
METHODS = ("mmpc", "mmpc-gp", "alpaca")
#: default between-task spread factor of the tire prior (``task_moments``)
PRIOR_SPREAD = 1.0
#: rad: no slip of racing data lies beyond this (the tire peaks near 0.7 rad; a spin slides past 1)
RACING_SLIP_RANGE = 0.8
#: meta-training data collection controllers: each task's own ground truth, or the base tire's MPCC
COLLECTORS = ("ground-truth", "nominal")


def _pair_vector(tires) -> np.ndarray:
    f, r = tires.front, tires.rear
    return np.array([f.B, f.C, f.D, r.B, r.C, r.D], dtype=float)


def tire_samples(state, u, dt, params=None, vx_min: float = VX_REJECT):
    """(slips (K-1, 2), forces (K-1, 2), valid (K-1,) bool) of every logged step ``k → k+1``.

    Slips at the step midpoint (the point ``lateral_forces_from_states`` evaluates), see module doc.
    """
    params = PAPER_PARAMS if params is None else params
    x = np.asarray(state, dtype=float)
    uu = np.asarray(u, dtype=float)
    x0, x1, uk = x[:-1].T, x[1:].T, uu[:-1].T
    F_f, F_r = lateral_forces_from_states(x0, x1, uk, dt, params)
    s_f, s_r = slip_angles(0.5 * (x0 + x1), uk, params)
    valid = (np.minimum(x0[3], x1[3]) >= vx_min) & np.isfinite(F_f) & np.isfinite(F_r)
    return np.stack([s_f, s_r], 1), np.stack([F_f, F_r], 1), valid


def pick_evenly(valid_idx: np.ndarray, points: int, seed: int) -> np.ndarray:
    """``points`` indices evenly spaced over ``valid_idx`` with a seeded random phase."""
    n = len(valid_idx)
    if n < points:
        raise ValueError(f"only {n} valid samples, {points} requested")
    stride = n / points
    phase = np.random.default_rng(seed).uniform(0.0, stride)
    pos = np.minimum((phase + stride * np.arange(points)).astype(int), n - 1)
    return valid_idx[pos]


def collect_tire_data(seed0: int = 0, points_per_task: int = 200, solver: str = "rti", *, laps: int = 1,
                      noise: bool = True, progress: bool = False, controller: str = "ground-truth",
                      settings: MpccSettings | None = None) -> dict:
    """Race ``controller`` (each task's ground truth, or the nominal MPCC) on each of the 7 tasks
    and form (slip, force) samples (module doc); ``settings``: the MPCC's (default: the races', with
    ``solver`` and no slip bound)."""
    if controller not in COLLECTORS:
        raise ValueError(f"unknown collecting controller {controller!r}; choose one of {', '.join(COLLECTORS)}")
    track = Track.paper()
    if settings is None:
        settings = MpccSettings().replace(solver=solver, bounds={"slip_max": None})
    tasks = []
    for i, tires in enumerate(all_task_tire_pairs(PAPER_PARAMS)):
        seed = seed0 + i
        mpcc, alpha = race.make_controller(controller, track, tires, settings=settings)
        run = race.simulate_race(track, tires, mpcc, alpha, laps=laps, seed=seed, noise=noise)
        s, F, valid = tire_samples(run["state"], run["u"], RACE_PLANT_DT, PAPER_PARAMS)
        idx = pick_evenly(np.flatnonzero(valid), points_per_task, seed)
        tasks.append({"tires": _pair_vector(tires), "seed": seed, "index": idx, "s": s[idx], "F": F[idx],
                      "state": run["state"], "u": run["u"], "t": run["t"],
                      "lap_progress_m": float(run["progress"][-1, 1]), "valid": int(valid.sum())})
        if progress:
            print(f"task {i}: {len(run['t'])} steps, {int(valid.sum())} valid, progress "
                  f"{run['progress'][-1, 1]:.2f} m", flush=True)
    info = {"controller": ("each task's own ground-truth MPCC (it knows the task's tires), no slip bound"
                           if controller == "ground-truth" else "nominal (base tire model, no learning)"),
            "track": "Track.paper()",
            "laps": laps, "solver": settings.solver, "band_m": settings.band, "margin_m": settings.edge_distance(track),
            "v_max": float(settings.bounds.v_max),
            "process_noise": bool(noise), "dt": RACE_PLANT_DT,
            "seed0": seed0, "points_per_task": points_per_task, "vx_reject_mps": VX_REJECT,
            "max_abs_slip_rad": float(max(np.max(np.abs(t["s"])) for t in tasks)),
            "slip": "slip_angles((x_k + x_{k+1})/2, u_k) (step midpoint)",
            "force": "lateral_forces_from_states(x_k, x_{k+1}, u_k, 1/120) from the logged states",
            "selection": "evenly spaced over the valid steps, seeded random phase (default_rng(seed))",
            "tires_order": "B_f, C_f, D_f, B_r, C_r, D_r; front rule D_f = D_r l_r / l_f"}
    return {"format": DATASET_FORMAT, "version": DATASET_VERSION, "info": info, "tasks": tasks}


def save_tire_data(data: dict, path) -> Path:
    """Write the dataset of :func:`collect_tire_data` as an ``.npz`` archive, atomically."""
    path = Path(path)
    arrays = {}
    for i, t in enumerate(data["tasks"]):
        for key in ("tires", "index", "s", "F", "state", "u", "t"):
            arrays[f"task{i}_{key}"] = np.asarray(t[key])
        arrays[f"task{i}_seed"] = np.array(int(t["seed"]))
    write_atomic(path, lambda f: np.savez(f, format=np.array(DATASET_FORMAT), version=np.array(DATASET_VERSION),
                                          num_tasks=np.array(len(data["tasks"])), info=np.array(json.dumps(data["info"])),
                                          **arrays))
    return path


def load_tire_data(path) -> dict:
    """The tire dataset file ``path``, every array checked (:mod:`.dataset_file`): per task ``tires``
    (6,) positive, ``index`` (P,) integers ≥ 0, ``s`` and ``F`` (P, 2), P ≥ 1, ``state`` (K, 6),
    ``u`` (K, 2), ``t`` (K,), all finite, an integer ``seed``; ``info`` a JSON object.  A
    :class:`DatasetError` names what is wrong."""
    with NpzReader(path, DATASET_FORMAT, "tire dataset") as z:
        version = z.integer("version")
        if version != DATASET_VERSION:
            raise DatasetError(f"{path}: unsupported tire dataset version {version} (expected {DATASET_VERSION})")
        tasks = []
        for i in range(z.integer("num_tasks", 1, MAX_TASKS)):
            t = {"tires": z.numbers(f"task{i}_tires", (6,)), "index": z.numbers(f"task{i}_index", (None,), integer=True),
                 "s": z.numbers(f"task{i}_s", (None, 2)), "F": z.numbers(f"task{i}_F", (None, 2)),
                 "state": z.numbers(f"task{i}_state", (None, 6)), "u": z.numbers(f"task{i}_u", (None, 2)),
                 "t": z.numbers(f"task{i}_t", (None,))}
            z.same_length(i, {k: t[k] for k in ("index", "s", "F")})
            z.same_length(i, {k: t[k] for k in ("state", "u", "t")})
            if not (t["tires"] > 0).all() or (t["index"] < 0).any():
                raise DatasetError(f"{path}: task {i}: tires must be positive and step indices >= 0")
            t["seed"] = z.integer(f"task{i}_seed", 0, 2 ** 32 - 1)
            tasks.append(t)
        try:
            info = json.loads(z.text("info"))
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: 'info' is not JSON ({e})") from None
        if not isinstance(info, dict):
            raise DatasetError(f"{path}: 'info' is not a JSON object")
    return {"format": DATASET_FORMAT, "version": int(DATASET_VERSION), "info": info, "tasks": tasks}


def training_tasks(data: dict):
    """The 14 single-output tasks (X (P, 1), Y (P, 1), label): 7 front, then 7 rear."""
    out = []
    for j, name in enumerate(OUTPUTS):
        for i, t in enumerate(data["tasks"]):
            out.append((t["s"][:, j:j + 1], t["F"][:, j:j + 1], f"task{i}-{name}"))
    return out


def task_posteriors(model_or_ckpt, data: dict, output: int | None = None):
    """BLR posteriors (means (7, E), covs (7, E, E)) of each task's tire ``output`` (0 front, 1 rear).

    ``model_or_ckpt``: a 1-output meta_train checkpoint (its basis prior is used) or a 2-output
    FeatureModel (its online prior for ``output`` is used).
    """
    if isinstance(model_or_ckpt, dict):
        feats = features_from_spec(model_or_ckpt["basis"])
        bp = model_or_ckpt["training"]["basis_prior"]
        mu_p, cov_p = np.asarray(bp["mean"])[0], np.asarray(bp["cov"])[0]
        nv = float(model_or_ckpt["noise_var"][0])
    else:
        feats = model_or_ckpt.features
        mu_p, cov_p = model_or_ckpt.prior_mean[output], model_or_ckpt.prior_cov[output]
        nv = float(model_or_ckpt.noise_var[output])
    means, covs = [], []
    for t in data["tasks"]:
        Phi = feats.batch(t["s"][:, output:output + 1])
        m, c = blr.batch_posterior(mu_p, cov_p, nv, Phi, t["F"][:, output])
        means.append(m)
        covs.append(c)
    return np.stack(means), np.stack(covs)


def mirrored(data: dict) -> dict:
    """The dataset with every sample also as its mirror image ``(−s, −F)`` (front and rear): the
    lateral tire curve is odd, ``F(−s) = −F(s)``."""
    out = {k: v for k, v in data.items() if k != "tasks"}
    out["info"] = dict(data.get("info", {}), augmentation="each (s, F) also as (-s, -F): the tire curve is odd")
    out["tasks"] = []
    for t in data["tasks"]:
        u = dict(t)
        u["s"] = np.concatenate([t["s"], -np.asarray(t["s"])])
        u["F"] = np.concatenate([t["F"], -np.asarray(t["F"])])
        u["index"] = np.concatenate([t["index"], t["index"]])
        out["tasks"].append(u)
    return out


def meta_train_tires(data: dict, method: str, num_features: int = 14, seed: int = 0, *,
                     prior_spread: float = PRIOR_SPREAD, mirror: bool = True, progress: bool = False,
                     **kwargs) -> dict:
    """Meta-train on the 14 single-output tasks (with ``mirror``: of :func:`mirrored` data) and
    assemble the 2-output checkpoint (module doc)."""
    if method not in METHODS:
        raise ValueError(f"race-car meta-training supports {', '.join(METHODS)}, not {method!r}")
    if mirror:
        data = mirrored(data)
    ck1 = meta_train(training_tasks(data), method, num_features=num_features, seed=seed, system="race-car",
                     progress=progress, prior_spread=prior_spread, **kwargs)
    E = int(ck1["num_features"])
    nv = float(ck1["noise_var"][0])
    posts = [task_posteriors(ck1, data, j) for j in range(2)]
    means_out = [m for m, _ in posts]
    if method == "alpaca":
        mean = ck1["prior"]["mean"].expand(2, E).clone()
        cov = ck1["prior"]["cov"].expand(2, E, E).clone()
        rule = ("ALPaCA learned prior N(alpha0, sigma^2 Lambda0^-1), meta-trained on 14 single-output tasks "
                "(7 front (s_f, F_f) + 7 rear (s_r, F_r)) over one basis; the same learned prior for output 0 "
                "(front) and output 1 (rear); original units")
    else:
        means, covs = [], []
        for m, c in posts:
            mj, cj = task_moments(torch.as_tensor(m)[:, None, :], torch.as_tensor(c)[:, None, :, :], prior_spread)
            means.append(mj[0])
            covs.append(cj[0])
        mean, cov = torch.stack(means), torch.stack(covs)
        rule = (TASK_MOMENTS_RULE.format(spread=prior_spread) + ". Race car: basis meta-trained on 14 "
                "single-output tasks (7 front (s_f, F_f) + 7 rear (s_r, F_r)); task posteriors recomputed with "
                "metampc_drake.learning.blr.batch_posterior from the meta-trained basis prior and sigma^2; output 0 "
                "(front) from the 7 front-task posteriors, output 1 (rear) from the 7 rear-task posteriors")
    training = dict(ck1["training"])
    training["tire_assembly"] = {
        "outputs": list(OUTPUTS),
        "tasks": "14 single-output tasks: task0..6-front (s_f, F_f), task0..6-rear (s_r, F_r)",
        "noise_var": "the one meta-trained sigma^2, used for both outputs",
        "dataset": json.dumps(data.get("info", {})),
    }
    training["task_posterior_means_by_output"] = torch.as_tensor(np.stack(means_out))  # (2, 7, E)
    return make_checkpoint(method=method, system="race-car", basis=ck1["basis"], prior_mean=mean, prior_cov=cov,
                           noise_var=torch.tensor([nv, nv], dtype=torch.float64), prior_rule=rule,
                           training=training)
