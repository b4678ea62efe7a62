"""The paper's figures (§4), regenerated from this project's own runs: ``metampc figures``.

Every figure is made from simulations of the package's Drake diagrams, its shipped checkpoints and
datasets; where it helps the comparison the paper's digitized numbers
(``data/paper_figures.json``) are drawn next to ours, in grey and dashed.

======================================  ===========================================================
file                                    what (paper figure)
======================================  ===========================================================
``fig1_mc_trajectories.png``            positions p_k of the perfect-model MPC on the 7 training
                                        slopes (shipped dataset) and the 3 test slopes (simulated,
                                        seeds ``mc_seed + i``); paper: Fig. 1a, 1b
``fig2_mc_neg_elbo.png``                −ELBO of the known basis −Ts·cos(σp) over σ on the 7
                                        training tasks; paper: Fig. 1c (own axis: its scale differs)
``fig3_mc_residuals.png``               meta-test residual y_k along each test trajectory: truth,
                                        BLR posterior mean of the shipped MMPC features, ±2σ of the
                                        predictive; paper: Fig. 2 (MC7–9)
``fig4_tire_fits.png``                  the 7 rear Pacejka curves and the shipped race checkpoint's
                                        MMPC posterior mean (± 2σ) fitted to each task's data;
                                        paper: Fig. 3
``fig5_race_laps.png``                  first lap of ground-truth, nominal, mmpc, mmpc-gp and alpaca
                                        MPCC on the paper track (unseen tire of ``metampc race``),
                                        ground truth dashed red; paper: Fig. 4
``fig6_rmse_boxplot.png``               first-lap RMSE w.r.t. the ground truth per method, from
                                        ``--evaluate-dir``'s ``summary.json``; paper: Fig. 5a
``fig7_grip_change.png``                MMPC with the grip down 36 % over the (orange) second half of
                                        the lap (``GripSchedule.paper()``), against the ground-truth
                                        MPCC; paper: Fig. 5b
======================================  ===========================================================

``figures.json`` next to the PNGs lists the files, the figures skipped (and why) and the numbers
behind each figure (lap times, RMSEs, −ELBO minima, ...).

The ground-truth MPCC of Fig. 7 knows the plant's tires and the grip change, as the paper's: its
weights are scaled by the grip factor at the car's progress (``GripScaledWeights``).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from . import metrics
from ..builders import perfect_model
from ..data import SHIPPED, SHIPPED_DATASET, data_path
from ..experiments import mountain_car as mc_exp
from ..experiments import race as race_exp
from ..experiments import tires as tire_exp
from ..control.mpcc import MpccSettings
from ..experiments.race_config import RaceConfig
from ..files import NotARegularFile, open_regular, write_text_atomic
from ..learning.checkpoint import feature_model_from_checkpoint, load_checkpoint
from ..learning.objectives import neg_elbo_cosine_landscape
from ..models import mountain_car as mc
from ..models.tires import GripSchedule, rear_task_tires
from .plotting import METHOD_COLORS, draw_track, plot_rmse_box, save_figure

FIGURES = {
    "mc_trajectories": "fig1_mc_trajectories.png",
    "mc_neg_elbo": "fig2_mc_neg_elbo.png",
    "mc_residuals": "fig3_mc_residuals.png",
    "tire_fits": "fig4_tire_fits.png",
    "race_laps": "fig5_race_laps.png",
    "rmse_boxplot": "fig6_rmse_boxplot.png",
    "grip_change": "fig7_grip_change.png",
    "tire_slips": "fig8_tire_slips.png",
}
RACE_METHODS = ("ground-truth", "nominal", "mmpc", "mmpc-gp", "alpaca")
SUMMARY_KEYS = ("median", "q1", "q3", "n")
#: paper_figures.json box names by our method names
PAPER_BOX_NAMES = {"mmpc": "MMPC", "mmpc-gp": "MMPC-GP", "alpaca": "Alpaca"}


class FigureInputError(ValueError):
    """Bad input to the figures (e.g. an evaluation directory without a usable summary.json)."""


@dataclass(frozen=True)
class FigureConfig:
    """How the runs behind the figures are made."""
    solver: str = "snopt"  #: MPCC solver of the race runs (the mountain-car MPC always uses SNOPT)
    laps: int = 1  #: laps per race run (the figures show the first)
    seed: int = 0  #: noise seed of the race runs (every method sees the same realization)
    mc_seed: int = 100  #: noise seed of the first mountain-car test trajectory
    elbo_points: int = 1001  #: σ grid of the −ELBO figure over [−5, 5]
    curve_points: int = 401  #: slip grid of the tire figure over [−1, 1]
    horizon: int | None = None  #: MPCC horizon N of the race runs (None: the MPCC's default, 25)

    @classmethod
    def quick(cls, **overrides) -> "FigureConfig":
        """Fewer points, the real-time-iteration MPCC and a 15-stage horizon (0.5 s): about half a minute
        of computing for the whole set."""
        return cls(**{"solver": "rti", "elbo_points": 101, "curve_points": 101, "horizon": 15, **overrides})

    def race_config(self, grip_change: float | None = None) -> RaceConfig:
        """The race runs' set-up: the paper track, the unseen tire of ``metampc race``."""
        changes = {"solver": self.solver} if self.horizon is None else {"solver": self.solver, "horizon": self.horizon}
        return RaceConfig(laps=self.laps, seed=self.seed, grip_change=grip_change,
                          mpcc=MpccSettings().replace(**changes))


# ----------------------------------------------------------------------------- inputs

def paper_reference() -> dict:
    return json.loads(data_path("paper_figures.json").read_text())


def load_evaluation_summary(directory) -> dict:
    """``DIR/summary.json`` of ``metampc evaluate``, validated; FigureInputError names the problem."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FigureInputError(f"--evaluate-dir {directory}: no such directory")
    path = directory / "summary.json"
    if not path.exists():
        raise FigureInputError(f"--evaluate-dir {directory}: no summary.json in it "
                               "(write one with `metampc evaluate --out DIR`)")
    try:
        with open_regular(path) as f:
            text = f.read().decode("utf-8")
    except NotARegularFile as e:
        raise FigureInputError(f"--evaluate-dir {directory}: its summary.json is {e.strerror}") from None
    except OSError as e:
        raise FigureInputError(f"cannot read {path}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise FigureInputError(f"{path}: not valid JSON ({e})") from None
    try:
        summary = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise FigureInputError(f"{path}: not valid JSON ({e})") from None
    methods = summary.get("methods") if isinstance(summary, dict) else None
    if not isinstance(methods, dict) or not methods:
        raise FigureInputError(f"{path}: expected an object {{\"methods\": {{NAME: {{...}}}}}} with at least "
                               "one method")
    for name in [n for n, b in methods.items() if isinstance(b, dict) and b.get("values") == []
                 and b.get("median") is None]:
        del methods[name]  # no RMSE (the ground truth itself, or no finished lap): not in the box plot
    if not methods:
        raise FigureInputError(f"{path}: no method has RMSE values")
    for name, box in methods.items():
        if not isinstance(box, dict):
            raise FigureInputError(f"{path}: method {name!r} is not an object")
        for key in SUMMARY_KEYS:
            if key not in box:
                raise FigureInputError(f"{path}: method {name!r} has no {key!r}")
        for key in (*SUMMARY_KEYS, "whisker_low", "whisker_high"):
            if key in box and not _finite(box[key]):
                raise FigureInputError(f"{path}: method {name!r}: {key!r} is not a finite number "
                                       f"({box[key]!r})")
        if "values" in box and (not isinstance(box["values"], list)
                                or not all(_finite(v) for v in box["values"])):
            raise FigureInputError(f"{path}: method {name!r}: 'values' is not a list of finite numbers")
        if not box["q1"] <= box["median"] <= box["q3"]:
            raise FigureInputError(f"{path}: method {name!r}: expected q1 <= median <= q3, got "
                                   f"{box['q1']}, {box['median']}, {box['q3']}")
    return summary


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# ----------------------------------------------------------------------------- mountain car

def mountain_car_runs(cfg: FigureConfig) -> dict:
    """Training trajectories (shipped dataset) and test trajectories (perfect-model MPC, simulated)."""
    train = mc_exp.load_dataset(data_path(SHIPPED_DATASET))
    test = []
    for i, theta1 in enumerate(mc.TEST_THETA1):
        run = mc_exp.simulate(theta1, perfect_model(theta1), learn=False, seed=cfg.mc_seed + i, solver="snopt")
        X, y = mc_exp.transitions(run)
        test.append({"theta1": float(theta1), "seed": cfg.mc_seed + i, "x": run["x"], "X": X, "y": y,
                     "steps": run["steps"]})
    return {"train": train["tasks"], "test": test}


def fig_mc_trajectories(runs: dict, paper: dict, path) -> dict:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    cmap = plt.get_cmap("viridis")
    ref_train = paper["mountain_car_train_trajectories"]["data"]
    ref_test = paper["mountain_car_test_trajectories"]
    for j, curve in enumerate(ref_train):
        c = np.asarray(curve)
        axes[0].plot(c[:, 0], c[:, 1], "--", color="0.6", lw=0.8, label="paper (digitized)" if j == 0 else None)
    for i, task in enumerate(runs["train"]):
        p = task["x"][:, 0]
        axes[0].plot(np.arange(len(p)), p, color=cmap(i / max(1, len(runs["train"]) - 1)), lw=1.6,
                     label=f"θ1 = {task['theta1']:g}")
    colors = ("tab:blue", "tab:orange", "tab:green")
    for i, task in enumerate(runs["test"]):
        p = task["x"][:, 0]
        axes[1].plot(np.arange(len(p)), p, color=colors[i], lw=1.8, label=f"θ1 = {task['theta1']:g}")
    for i, (theta1, curve) in enumerate(zip(ref_test["theta1"], ref_test["data"])):
        c = np.asarray(curve)
        axes[1].plot(c[:, 0], c[:, 1], "--", color=colors[i % 3], lw=0.9, alpha=0.7,
                     label=f"paper θ1 = {theta1:g}")
    for ax, title in zip(axes, ("meta-training trajectories (7 slopes)", "meta-testing trajectories (3 slopes)")):
        ax.axhline(mc.P_GOAL, color="k", lw=0.6, ls=":")
        ax.set_xlabel("k (steps of Ts = 0.2 s)")
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=7, ncol=2)
    axes[0].set_ylabel("position p")
    save_figure(fig, path)
    return {"train_steps": [t["steps"] for t in runs["train"]],
            "test_steps": {f"{t['theta1']:g}": t["steps"] for t in runs["test"]},
            "paper_test_steps": {f"{th:g}": int(np.asarray(c)[-1, 0]) for th, c in
                                 zip(ref_test["theta1"], ref_test["data"])}}


def fig_mc_neg_elbo(runs: dict, paper: dict, path, points: int) -> dict:
    tasks = [(t["X"], t["y"]) for t in runs["train"]]
    sigma = np.linspace(-5.0, 5.0, points)
    # the defaults of `metampc elbo-landscape`: prior variance 1, noise std 0.001
    neg = neg_elbo_cosine_landscape(tasks, sigma, mc.TS, prior_var=1.0, noise_var=mc.NOISE_STD**2)
    neg_min = float(sigma[sigma < 0][np.argmin(neg[sigma < 0])])
    pos_min = float(sigma[sigma > 0][np.argmin(neg[sigma > 0])])
    ref = np.asarray(paper["mountain_car_neg_elbo_vs_sigma"]["data"])
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.plot(sigma, neg, lw=1.8, label="this project (left axis)")
    for m in (neg_min, pos_min):
        ax.axvline(m, color="tab:blue", lw=0.6, ls=":")
    ax.set_xlabel("σ (cosine frequency)")
    ax.set_ylabel("−ELBO (7 training tasks)")
    ax2 = ax.twinx()
    ax2.plot(ref[:, 0], ref[:, 1], "--", color="0.5", lw=1.2, label="paper, digitized (right axis)")
    ax2.set_ylabel("paper's −ELBO", color="0.4")
    lines = ax.get_lines()[:1] + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], fontsize=8, loc="upper center")
    ax.set_title(f"known basis −Ts·cos(σp): minima at σ = {neg_min:.2f}, {pos_min:.2f}", fontsize=10)
    save_figure(fig, path)
    paper_min = ref[np.argsort(ref[:, 1])[:2], 0]
    return {"argmin_negative": neg_min, "argmin_positive": pos_min, "points": points,
            "paper_argmins": sorted(float(v) for v in paper_min)}


def fig_mc_residuals(runs: dict, paper: dict, path) -> dict:
    model = feature_model_from_checkpoint(load_checkpoint(data_path(SHIPPED["mountain-car"]["mmpc"])))
    ref = paper["mountain_car_meta_test_residual"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    out = {}
    for ax, task, ref_curves in zip(axes, runs["test"], ref["data"]):
        pred = mc_exp.residual_prediction(model, task, noise="evidence")
        k, y, m, s = (np.asarray(pred[key]) for key in ("k", "y", "mean", "std"))
        ax.fill_between(k, m - 2 * s, m + 2 * s, color="tab:blue", alpha=0.3, label="±2σ")
        ax.plot(k, m, color="tab:blue", lw=2.6, label="predicted mean")
        ax.plot(k, y, "k--", lw=1.0, label="ground truth y_k")
        truth, mean = (np.asarray(c) for c in ref_curves)
        ax.plot(truth[:, 0], truth[:, 1], "--", color="0.55", lw=0.9, label="paper: truth")
        ax.plot(mean[:, 0], mean[:, 1], ":", color="0.35", lw=1.4, label="paper: mean")
        ax.set_title(f"θ1 = {task['theta1']:g}: RMSE {pred['residual_rmse']:.2e}, "
                     f"coverage {100 * pred['coverage_2sigma']:.0f} %", fontsize=9)
        ax.set_xlabel("k")
        out[f"{task['theta1']:g}"] = {"residual_rmse": pred["residual_rmse"],
                                      "residual_rmse_noise_free": pred["residual_rmse_noise_free"],
                                      "coverage_2sigma": pred["coverage_2sigma"], "points": len(y)}
    axes[0].set_ylabel("residual y = v⁺ − v − Ts·θ2·u")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"meta-test residuals, shipped MMPC features (SoR, E = {model.num_features}), batch BLR",
                 fontsize=10)
    save_figure(fig, path)
    return out


# ----------------------------------------------------------------------------- tires

def fig_tire_fits(paper: dict, path, points: int) -> dict:
    model = feature_model_from_checkpoint(load_checkpoint(data_path(SHIPPED["race-car"]["mmpc"])))
    data = tire_exp.load_tire_data(data_path("race_car_tire_tasks.npz"))
    means, covs = tire_exp.task_posteriors(model, data, output=1)
    s = np.linspace(-1.0, 1.0, points)
    Phi = model.features.batch(s[:, None])
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    cmap = plt.get_cmap("tab10")
    rows, ref_gap = [], 0.0
    for i, (tire, task, mu, S) in enumerate(zip(rear_task_tires(), data["tasks"], means, covs)):
        color = cmap(i)
        true = tire(s)
        fit = Phi @ mu
        std = np.sqrt(np.einsum("ni,ij,nj->n", Phi, S, Phi))
        s_data = task["s"][:, 1]
        inside = (s >= s_data.min()) & (s <= s_data.max())
        ax.plot(s, true, color=color, lw=1.3)
        ax.plot(s, np.where(inside, fit, np.nan), "--", color=color, lw=1.7)
        ax.plot(s, np.where(inside, np.nan, fit), ":", color=color, lw=0.8)
        ax.fill_between(s, fit - 2 * std, fit + 2 * std, where=inside, color=color, alpha=0.12)
        ref = np.asarray(paper["pacejka_rear_tire_tasks"]["data"][i])
        ref_gap = max(ref_gap, float(np.max(np.abs(tire(ref[:, 0]) - ref[:, 1]))))
        rows.append({"B": tire.B, "C": tire.C, "D": tire.D,
                     "fit_rmse_on_data_range": float(np.sqrt(np.mean((fit[inside] - true[inside]) ** 2))),
                     "slip_range": [float(s_data.min()), float(s_data.max())]})
    ax.plot([], [], "k-", label="true Pacejka curve (= paper's)")
    ax.plot([], [], "k--", label="MMPC posterior mean ± 2σ (task's slip range)")
    ax.plot([], [], "k:", label="MMPC posterior mean (extrapolated)")
    ax.set_xlabel("rear slip angle s_r (rad)")
    ax.set_ylabel("rear lateral force F_r (N)")
    ax.set_title(f"7 meta-training tires, shipped MMPC features (E = {model.num_features}), "
                 f"200 points each", fontsize=9)
    ax.set_ylim(-0.45, 0.45)
    ax.legend(fontsize=7, loc="lower right")
    save_figure(fig, path)
    return {"tasks": rows, "max_gap_to_paper_curves_N": ref_gap}


def fig_tire_slips(path, slip_max: float) -> dict:
    """Histogram of the shipped tire dataset's slips per task (front and rear), with the races' slip
    bound: the range the learned curves are trained on against the range the MPCC may plan in."""
    data = tire_exp.load_tire_data(data_path("race_car_tire_tasks.npz"))
    tasks = data["tasks"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(2.0 * len(tasks), 2.4), sharey=True)
    bins = np.linspace(-0.8, 0.8, 33)
    rows = []
    for i, (ax, task) in enumerate(zip(axes, tasks)):
        s = np.asarray(task["s"])
        ax.hist(s[:, 0], bins, alpha=0.6, label="front")
        ax.hist(s[:, 1], bins, alpha=0.6, label="rear")
        for x in (-slip_max, slip_max):
            ax.axvline(x, color="k", lw=0.8, ls="--")
        ax.set_title(f"task {i}", fontsize=8)
        ax.set_xlabel("slip (rad)", fontsize=7)
        ax.tick_params(labelsize=6)
        a = np.abs(s)
        rows.append({"max_abs_slip": float(a.max()), "share_beyond_0.3": float((a > 0.3).mean()),
                     "share_beyond_slip_max": float((a > slip_max).mean())})
    axes[0].legend(fontsize=6)
    axes[0].set_ylabel("samples", fontsize=7)
    fig.suptitle(f"tire data per task ({data['info'].get('controller', '')}); dashed: the races' slip bound "
                 f"{slip_max:g} rad", fontsize=8)
    save_figure(fig, path)
    return {"tasks": rows, "slip_max": slip_max}


# ----------------------------------------------------------------------------- race

def race_run(method: str, config: RaceConfig, track, tires) -> tuple[dict, dict]:
    """One race of ``method`` (the shipped checkpoint for a learning one); (logged run, figures)."""
    model = None
    if method in race_exp.LEARNED:
        model = feature_model_from_checkpoint(load_checkpoint(data_path(SHIPPED["race-car"][method])))
    run, mpcc = race_exp.run_controller(method, config, track, tires, model=model)
    result = metrics.figures(run, track, config.laps, mpcc.margin)
    return run, result


def _lap_summary(run, result, reference, track) -> dict:
    return {"lap_times": result["lap_times"], "completed": result["completed"],
            "max_boundary_violation_m": result["max_boundary_violation_m"],
            "solver_failures": result["solver_failures"], "solve_ms": result["solve_ms"],
            "rmse_vs_ground_truth": None if reference is None else metrics.rmse_equal_progress(run, reference, track)}


def fig_race_laps(runs: dict, track, paper: dict, path) -> dict:
    gt = runs["ground-truth"][0]
    n_gt = metrics.first_lap_span(gt, track.length)
    fig, axes = plt.subplots(1, len(RACE_METHODS), figsize=(4.0 * len(RACE_METHODS), 4.2))
    ref = paper["race_track"]
    out = {}
    for ax, method in zip(axes, RACE_METHODS):
        run, result = runs[method]
        draw_track(ax, track, centre=False, lw=0.7)
        summary = _lap_summary(run, result, None if method == "ground-truth" else gt, track)
        out[method] = summary
        n = metrics.first_lap_span(run, track.length)
        if method == "ground-truth":
            lap = np.asarray(ref["ground_truth_lap"])
            ax.plot(lap[:, 0], lap[:, 1], "-", color="0.6", lw=0.9, label="paper's ground truth")
        if method == "alpaca":
            lap = np.asarray(ref["alpaca_lap"])
            ax.plot(lap[:, 0], lap[:, 1], "-", color="0.6", lw=0.9, label="paper's Alpaca lap")
        if method != "ground-truth":
            ax.plot(run["state"][:n, 0], run["state"][:n, 1], color=METHOD_COLORS[method], lw=1.4, label=method)
        ax.plot(gt["state"][:n_gt, 0], gt["state"][:n_gt, 1], "--", color="tab:red", lw=1.1,
                label="ground-truth MPCC")
        lap_time = f"{result['lap_times'][0]:.2f} s" if result["lap_times"] else "lap not completed"
        rmse = summary["rmse_vs_ground_truth"]
        ax.set_title(f"{method}: {lap_time}" + ("" if rmse is None else f", RMSE {1000 * rmse:.1f} mm"),
                     fontsize=9)
        ax.legend(fontsize=6, loc="center")
    save_figure(fig, path)
    return out


def fig_rmse_boxplot(summary: dict, paper: dict, path, source) -> dict:
    boxes = paper["race_car_first_lap_cumulative_rmse"]["boxes"]
    methods = {name: {**box, "paper": box.get("paper") or boxes.get(PAPER_BOX_NAMES.get(name, name))}
               for name, box in summary["methods"].items()}
    plot_rmse_box({**summary, "methods": methods}, path,
                  title=f"cumulative RMSE over noise realizations ({Path(source).name}/summary.json)")
    return {name: {k: box[k] for k in SUMMARY_KEYS} for name, box in summary["methods"].items()}


def fig_grip_change(mmpc, gt, track, grip, path) -> dict:
    (run, result), (gt_run, gt_result) = mmpc, gt
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.4), gridspec_kw={"width_ratios": [1.1, 1]})
    draw_track(a1, track, highlight=(grip.start, grip.end), centre=False, lw=0.8)
    n, n_gt = metrics.first_lap_span(run, track.length), metrics.first_lap_span(gt_run, track.length)
    a1.plot(gt_run["state"][:n_gt, 0], gt_run["state"][:n_gt, 1], "--", color="tab:red", lw=1.2,
            label="ground-truth MPCC")
    a1.plot(run["state"][:n, 0], run["state"][:n, 1], "-", color="tab:blue", lw=1.4, label="MMPC")
    a1.plot([], [], "-", color="tab:orange", lw=2, label=f"grip × {grip.factor:g}")
    a1.legend(fontsize=7, loc="center")
    lap = lambda r: f"{r['lap_times'][0]:.2f} s" if r["lap_times"] else "not completed"  # noqa: E731
    a1.set_title(f"first lap: MMPC {lap(result)}, ground truth {lap(gt_result)}\nmax boundary violation "
                 f"{100 * result['max_boundary_violation_m']:.1f} / {100 * gt_result['max_boundary_violation_m']:.1f} cm"
                 " (the ground truth knows the grip change)", fontsize=8)
    for r, m, style, label in ((gt_run, n_gt, "--", "ground-truth MPCC"), (run, n, "-", "MMPC")):
        s = r["progress"][:m, 1]
        e_c, _ = track.errors(r["state"][:m, 0], r["state"][:m, 1], r["progress"][:m, 0])
        a2.plot(s / track.length, 100 * e_c, style, color="tab:red" if label != "MMPC" else "tab:blue",
                lw=1.2, label=label)
    a2.axvspan(grip.start, grip.end, color="tab:orange", alpha=0.15, label="reduced grip")
    a2.set_xlabel("lap fraction")
    a2.set_ylabel("contouring error e_c (cm)")
    a2.legend(fontsize=8)
    save_figure(fig, path)
    summary = _lap_summary(run, result, gt_run, track)
    summary["ground_truth_lap_times"] = gt_result["lap_times"]
    summary["grip"] = {"factor": grip.factor, "start": grip.start, "end": grip.end}
    return summary


# ----------------------------------------------------------------------------- all of them

def make_figures(out_dir, *, quick: bool = False, evaluate_dir=None, config: FigureConfig | None = None,
                 only=None, log=print) -> dict:
    """Write the figures into ``out_dir`` (all, or the names in ``only``; see ``FIGURES``).

    Returns the manifest, also written as ``out_dir/figures.json``.  A bad ``evaluate_dir`` or an
    unknown name in ``only`` raises FigureInputError before anything is simulated.
    """
    wanted = list(FIGURES) if only is None else list(only)
    unknown = [name for name in wanted if name not in FIGURES]
    if unknown or not wanted:
        raise FigureInputError(f"unknown figure {', '.join(map(repr, unknown)) or '(none given)'}; "
                               f"choose from {', '.join(FIGURES)}")
    cfg = config or (FigureConfig.quick() if quick else FigureConfig())
    summary = None if evaluate_dir is None else load_evaluation_summary(evaluate_dir)  # fail before the runs
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise FigureInputError(f"--out {out_dir}: exists and is not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    paper = paper_reference()
    manifest = {"config": {**asdict(cfg), "quick": bool(quick)}, "figures": {}, "skipped": {}, "numbers": {}}
    t0 = time.perf_counter()

    def done(name, numbers):
        manifest["figures"][name] = str(out_dir / FIGURES[name])
        manifest["numbers"][name] = numbers
        log(f"[{time.perf_counter() - t0:6.1f} s] wrote {out_dir / FIGURES[name]}")

    if {"mc_trajectories", "mc_neg_elbo", "mc_residuals"} & set(wanted):
        mc_runs = mountain_car_runs(cfg)
        if "mc_trajectories" in wanted:
            done("mc_trajectories", fig_mc_trajectories(mc_runs, paper, out_dir / FIGURES["mc_trajectories"]))
        if "mc_neg_elbo" in wanted:
            done("mc_neg_elbo", fig_mc_neg_elbo(mc_runs, paper, out_dir / FIGURES["mc_neg_elbo"], cfg.elbo_points))
        if "mc_residuals" in wanted:
            done("mc_residuals", fig_mc_residuals(mc_runs, paper, out_dir / FIGURES["mc_residuals"]))
    if "tire_fits" in wanted:
        done("tire_fits", fig_tire_fits(paper, out_dir / FIGURES["tire_fits"], cfg.curve_points))
    if "tire_slips" in wanted:
        done("tire_slips", fig_tire_slips(out_dir / FIGURES["tire_slips"], MpccSettings().bounds.slip_max))

    race = cfg.race_config()
    track, tires = race.load_track(), race.plant_tires()
    if "race_laps" in wanted:
        runs = {}
        for method in RACE_METHODS:
            runs[method] = race_run(method, race, track, tires)
            log(f"[{time.perf_counter() - t0:6.1f} s] raced {method}: lap times {runs[method][1]['lap_times']}")
        done("race_laps", fig_race_laps(runs, track, paper, out_dir / FIGURES["race_laps"]))

    if "rmse_boxplot" in wanted:
        if summary is None:
            reason = "no --evaluate-dir given (it needs the summary.json of `metampc evaluate`)"
            manifest["skipped"]["rmse_boxplot"] = reason
            log(f"skipped {FIGURES['rmse_boxplot']}: {reason}")
        else:
            done("rmse_boxplot", fig_rmse_boxplot(summary, paper, out_dir / FIGURES["rmse_boxplot"], evaluate_dir))

    if "grip_change" in wanted:
        gripped = cfg.race_config(grip_change=GripSchedule.paper().factor)
        mmpc = race_run("mmpc", gripped, track, tires)
        gt = race_run("ground-truth", gripped, track, tires)
        done("grip_change", fig_grip_change(mmpc, gt, track, gripped.grip_schedule(), out_dir / FIGURES["grip_change"]))

    manifest["seconds"] = time.perf_counter() - t0
    write_text_atomic(out_dir / "figures.json", json.dumps(manifest, indent=2, default=_json_default) + "\n")
    return manifest


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")
