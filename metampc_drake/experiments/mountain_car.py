"""Mountain-car experiments (paper §4.1): data collection, residual prediction, closed loop.

Everything here simulates the diagrams of ``builders.build_mountain_car_diagram``; the figures
returned are plain numbers and lists (JSON-ready).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.stats import multivariate_normal

from ..files import write_atomic
from ..learning import blr
from ..builders import build_mountain_car_diagram, make_simulator, perfect_model
from ..learning.featuremap import FeatureModel
from ..learning.objectives import neg_elbo_cosine_landscape
from ..models import mountain_car as mc
from .dataset_file import MAX_TASKS, DatasetError, NpzReader

MAX_STEPS = 100  #: 20 s; every slope here is climbed in < 40 steps
DATASET_FORMAT = "metampc_drake.mountain_car_tasks"


def simulate(theta1: float, model: FeatureModel, *, learn: bool, seed: int, horizon: int = 40,
             solver: str = "snopt", max_steps: int = MAX_STEPS, stop_at_goal: bool = True) -> dict:
    """Simulate one diagram; returns the logged signals as arrays, aligned at t_k = k·Ts.

    ``x`` (K+1, 2) holds x_0..x_K; ``u`` (K, 1), ``alpha_mean``/``alpha_cov`` (K, ·) and
    ``solve_stats`` (K, ·) the values used for step k.  ``steps`` is the first K with p_K ≥ p_goal
    (None if never within ``max_steps``).
    """
    bundle = build_mountain_car_diagram(theta1, model, learn=learn, horizon=horizon, solver=solver)
    simulator, context = make_simulator(bundle.diagram, seed)
    plant_context = bundle.plant.GetMyContextFromRoot(context)
    state_port = bundle.plant.GetOutputPort("state")
    steps = None
    K = max_steps
    for k in range(max_steps):
        simulator.AdvanceTo((k + 1) * mc.TS)
        if steps is None and state_port.Eval(plant_context)[0] >= mc.P_GOAL:
            steps = k + 1
            if stop_at_goal:
                K = k + 1
                break
    logs = {name: logger.FindLog(context) for name, logger in bundle.loggers.items()}
    out = {"t": logs["state"].sample_times()[:K + 1], "x": logs["state"].data().T[:K + 1],
           "steps": steps, "theta1": float(theta1), "seed": int(seed)}
    for name, log in logs.items():
        if name != "state":
            out[name] = log.data().T[:K]
    return out


def transitions(run: dict):
    """Meta-learning data of one run: inputs p_k (K, 1) and residuals y_k (K,) (paper §4.1)."""
    x, u = run["x"], run["u"][:, 0]
    y = mc.residual_from_transition(x[:-1].T, u, x[1:].T)
    return x[:-1, :1].copy(), np.asarray(y)


def collect(theta1s, seed0: int = 0, solver: str = "snopt") -> dict:
    """Algorithm 1, line 1: run the perfect-knowledge MPC on each slope (seed seed0 + i)."""
    tasks = []
    for i, theta1 in enumerate(theta1s):
        run = simulate(theta1, perfect_model(theta1), learn=False, seed=seed0 + i, solver=solver)
        X, y = transitions(run)
        tasks.append({"theta1": float(theta1), "seed": seed0 + i, "x": run["x"], "u": run["u"][:, 0],
                      "X": X, "y": y, "steps": run["steps"]})
    return {"format": DATASET_FORMAT, "tasks": tasks}


def save_dataset(data: dict, path) -> Path:
    """Write the dataset of :func:`collect` as an ``.npz`` archive, atomically."""
    path = Path(path)
    arrays = {}
    for i, task in enumerate(data["tasks"]):
        for key in ("x", "u", "X", "y"):
            arrays[f"task{i}_{key}"] = task[key]
        arrays[f"task{i}_meta"] = np.array([task["theta1"], task["seed"], task["steps"] or -1], dtype=float)
    write_atomic(path, lambda f: np.savez(f, format=np.array(DATASET_FORMAT), num_tasks=np.array(len(data["tasks"])),
                                          **arrays))
    return path


def load_dataset(path) -> dict:
    """The dataset file ``path``, every array checked (:mod:`.dataset_file`): per task ``x`` (K+1, 2),
    ``u`` (K,), ``X`` (K, 1), ``y`` (K,), K ≥ 1, finite; ``meta`` = [θ1, seed, steps] with an integral
    seed in [0, 2**32) and steps ≥ −1 (−1: the goal was not reached).  A :class:`DatasetError`
    names what is wrong."""
    with NpzReader(path, DATASET_FORMAT, "mountain-car dataset") as z:
        tasks = []
        for i in range(z.integer("num_tasks", 1, MAX_TASKS)):
            arrays = {"x": z.numbers(f"task{i}_x", (None, 2)), "u": z.numbers(f"task{i}_u", (None,)),
                      "X": z.numbers(f"task{i}_X", (None, 1)), "y": z.numbers(f"task{i}_y", (None,))}
            z.same_length(i, {k: arrays[k] for k in ("u", "X", "y")})
            if len(arrays["x"]) != len(arrays["u"]) + 1:
                raise DatasetError(f"{path}: task {i}: x holds {len(arrays['x'])} states for {len(arrays['u'])} "
                                   "inputs (expected one more state than inputs)")
            theta1, seed, steps = z.numbers(f"task{i}_meta", (3,))
            if not (seed == int(seed) and 0 <= seed < 2 ** 32 and steps == int(steps) and steps >= -1):
                raise DatasetError(f"{path}: task{i}_meta = [{theta1:g}, {seed:g}, {steps:g}]: expected "
                                   "[theta1, an integer seed in [0, 2**32), an integer step count >= -1]")
            tasks.append({"theta1": float(theta1), "seed": int(seed), "steps": None if steps < 0 else int(steps),
                          **arrays})
    return {"format": DATASET_FORMAT, "tasks": tasks}


def training_tasks(data: dict):
    """(X, y, label) triples for ``features.training.meta_train``."""
    return [(t["X"], t["y"], f"theta1={t['theta1']:g}") for t in data["tasks"]]


def elbo_landscape(data: dict, sigma_min: float, sigma_max: float, num: int, *, prior_var: float,
                   noise_std: float) -> tuple[dict, list]:
    """−ELBO of the known basis −Ts·cos(σp) on the dataset's tasks over ``num`` frequencies σ in
    [sigma_min, sigma_max] (paper Fig. 1c), prior variance and noise fixed; (the ``metampc
    elbo-landscape`` JSON, the two lowest σ)."""
    tasks = [(t["X"], t["y"]) for t in data["tasks"]]
    sigma = np.linspace(sigma_min, sigma_max, num)
    neg = neg_elbo_cosine_landscape(tasks, sigma, mc.TS, prior_var=prior_var, noise_var=noise_std**2)
    order = np.argsort(neg)
    minima = sorted(float(sigma[i]) for i in order[:2])
    payload = {"sigma": sigma.tolist(), "neg_elbo": neg.tolist(),
               "argmin_negative": float(sigma[sigma < 0][np.argmin(neg[sigma < 0])]) if np.any(sigma < 0) else None,
               "argmin_positive": float(sigma[sigma > 0][np.argmin(neg[sigma > 0])]) if np.any(sigma > 0) else None,
               "prior_var": prior_var, "noise_std": noise_std, "tasks": len(tasks)}
    return payload, minima


def evidence_noise_var(model: FeatureModel, Phi, y) -> float:
    """Type-II ML σ² of one task: argmax_σ² log N(y | Φμ_p, ΦΣ_pΦᵀ + σ²I), prior fixed (docs/method.md)."""
    mu = Phi @ model.prior_mean[0]
    S = Phi @ model.prior_cov[0] @ Phi.T
    eye = np.eye(len(y))

    def neg_log_evidence(log_var):
        return -multivariate_normal.logpdf(y, mu, S + np.exp(log_var) * eye)

    center = np.log(model.noise_var[0])
    best = minimize_scalar(neg_log_evidence, bounds=(center - 10, center + 10), method="bounded")
    return float(np.exp(best.x))


def residual_prediction(model: FeatureModel, task: dict, noise: str = "meta") -> dict:
    """Batch BLR on the task's data from the model's prior, predicted along the same trajectory.

    This is the paper's MC7–9 figure.  The band is the predictive of the measured residual y,
    ``mean ± 2·sqrt(φᵀΣφ + σ²)``; ``coverage_2sigma`` counts measured residuals inside it.
    ``noise="meta"`` uses the meta-trained σ²; ``noise="evidence"`` re-estimates σ² on this task
    by type-II maximum likelihood (the basis and prior stay the meta-trained ones).
    """
    Phi = model.features.batch(task["X"])
    if noise not in ("meta", "evidence"):
        raise ValueError(f"noise must be 'meta' or 'evidence', got {noise!r}")
    noise_var = model.noise_var[0] if noise == "meta" else evidence_noise_var(model, Phi, np.asarray(task["y"]))
    mean, cov = blr.batch_posterior(model.prior_mean[0], model.prior_cov[0], noise_var, Phi, task["y"])
    pred = Phi @ mean
    std = np.sqrt(np.einsum("ni,ij,nj->n", Phi, cov, Phi) + noise_var)
    y = np.asarray(task["y"])
    f_true = mc.true_residual(task["X"][:, 0], task["theta1"])
    return {
        "k": list(range(len(y))), "y": y.tolist(), "mean": pred.tolist(), "std": std.tolist(),
        "residual_rmse": float(np.sqrt(np.mean((pred - y) ** 2))),
        "residual_rmse_noise_free": float(np.sqrt(np.mean((pred - f_true) ** 2))),
        "residual_peak": float(np.max(np.abs(y))),
        "coverage_2sigma": float(np.mean(np.abs(y - pred) <= 2 * std)),
        "noise_std": float(np.sqrt(noise_var)),
        "noise": noise,
    }


def evaluate(model: FeatureModel, theta1: float, *, seed: int = 100, realizations: int = 10,
             solver: str = "snopt", horizon: int = 40, noise: str = "evidence") -> dict:
    """The ``metampc mountain-car`` figures for one test slope, over noise seeds seed..seed+R−1.

    Per realization r: the perfect-model MPC drives the test slope (its trajectory is the ground
    truth, as in the paper's MC7–9); the residual is predicted along it after BLR on its data;
    then the MMPC diagram (estimator + MPC, adapting online from the model's prior) drives from
    the start with the same noise seed.  Residual figures pool the R trajectories: on one
    ~23-point trajectory even a calibrated ±2σ band misses two or more points 28 % of the time,
    so a single trajectory cannot tell calibration from luck.  The first realization's curves are
    kept for plotting, every realization's figures are listed.
    """
    if realizations < 1:
        raise ValueError(f"realizations must be ≥ 1, got {realizations}")
    per, errors, inside, peaks, first = [], [], [], [], None
    for r in range(realizations):
        truth = simulate(theta1, perfect_model(theta1), learn=False, seed=seed + r, solver=solver, horizon=horizon)
        X, y = transitions(truth)
        task = {"X": X, "y": y, "theta1": theta1}
        prediction = residual_prediction(model, task, noise=noise)
        fixed = residual_prediction(model, task, noise="meta") if noise != "meta" else prediction
        adaptive = simulate(theta1, model, learn=True, seed=seed + r, solver=solver, horizon=horizon)
        stats = adaptive["solve_stats"]
        row = {"seed": seed + r, "residual_rmse": prediction["residual_rmse"],
               "residual_peak": prediction["residual_peak"], "coverage_2sigma": prediction["coverage_2sigma"],
               "coverage_2sigma_meta_noise": fixed["coverage_2sigma"], "noise_std": prediction["noise_std"],
               "steps": adaptive["steps"], "steps_perfect_model": truth["steps"],
               "solver_failures": int(stats[-1, 2]) if len(stats) else 0}
        per.append(row)
        err = np.asarray(prediction["mean"]) - np.asarray(prediction["y"])
        errors.append(err)
        inside.append(np.abs(err) <= 2 * np.asarray(prediction["std"]))
        peaks.append(prediction["residual_peak"])
        if first is None:
            first = (prediction, truth, adaptive)
    errors, inside = np.concatenate(errors), np.concatenate(inside)
    ratios = [row["steps"] / row["steps_perfect_model"] if row["steps"] and row["steps_perfect_model"] else None
              for row in per]
    prediction, truth, adaptive = first
    return {
        "theta1": float(theta1),
        "method": model.meta.get("method", "unknown"),
        "residual_rmse": float(np.sqrt(np.mean(errors**2))),
        "residual_peak": float(np.max(peaks)),
        "coverage_2sigma": float(np.mean(inside)),
        "coverage_2sigma_meta_noise": float(np.mean([row["coverage_2sigma_meta_noise"] for row in per])),
        "noise": noise,
        "closed_loop": {
            "reached_goal": all(row["steps"] is not None for row in per),
            "steps": per[0]["steps"],
            "steps_perfect_model": per[0]["steps_perfect_model"],
            "max_step_ratio": None if None in ratios else float(max(ratios)),
            "solver_failures": int(sum(row["solver_failures"] for row in per)),
            "solve_ms_median": float(np.median(adaptive["solve_stats"][:, 0])),
            "p": adaptive["x"][:, 0].tolist(),
            "p_perfect_model": truth["x"][:, 0].tolist(),
        },
        "realizations": per,
        "prediction": {k: prediction[k] for k in ("k", "y", "mean", "std")},
        "seed": int(seed),
        "solver": solver,
        "horizon": int(horizon),
    }
