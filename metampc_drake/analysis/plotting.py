"""Matplotlib figures from the commands' JSON payloads (Agg backend, files only)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)

from ..files import write_atomic  # noqa: E402
from ..models.tires import GripSchedule  # noqa: E402
from .metrics import contouring_error, path_to_finish  # noqa: E402


def save_figure(fig, path):
    """Write the figure atomically (creating its folder; the format from the extension) and close it."""
    try:
        fig.tight_layout()
        fmt = Path(path).suffix.lstrip(".").lower() or None
        write_atomic(path, lambda f: fig.savefig(f, dpi=120, format=fmt))
    finally:
        plt.close(fig)


def plot_elbo_landscape(payload: dict, path):
    """−ELBO vs the cosine frequency σ (paper Fig. 1c)."""
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(payload["sigma"], payload["neg_elbo"])
    ax.set_xlabel("σ (cosine frequency)")
    ax.set_ylabel("−ELBO")
    ax.set_title("known basis −Ts·cos(σp), 7 training slopes")
    save_figure(fig, path)


def plot_mountain_car(result: dict, path):
    """Residual prediction with ±2σ (paper MC7–9) and the closed-loop positions."""
    pred = result["prediction"]
    k, y, m, s = (np.asarray(pred[key]) for key in ("k", "y", "mean", "std"))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.4))
    a1.fill_between(k, m - 2 * s, m + 2 * s, alpha=0.4, label="±2σ")
    a1.plot(k, y, "k--", label="true residual")
    a1.plot(k, m, lw=2, label="predicted mean")
    a1.set_xlabel("k")
    a1.set_ylabel("y")
    a1.set_title(f"θ1 = {result['theta1']} ({result['method']})")
    a1.legend(fontsize=8)
    cl = result["closed_loop"]
    a2.plot(cl["p_perfect_model"], "k--", label=f"perfect model ({cl['steps_perfect_model']} steps)")
    a2.plot(cl["p"], lw=2, label=f"MMPC adapting online ({cl['steps']} steps)")
    a2.axhline(0.5236, color="gray", lw=0.8)
    a2.set_xlabel("k")
    a2.set_ylabel("p")
    a2.legend(fontsize=8)
    save_figure(fig, path)


def race_plot_data(track, run: dict, result: dict, points: int = 800) -> dict:
    """What :func:`plot_race` draws, as data: the car's ``path`` to the finish of its laps
    (:func:`~metampc_drake.analysis.metrics.path_to_finish`), the ground truth's lap 1 (the RMSE's
    reference; None for the ground truth itself), the track's ``edges``, the ``band`` the MPCC
    enforces (the edges pulled in by the result's ``margin_m``: the band the boundary violation is
    measured from), the ``centre`` line and the ``finish`` line (left and right edge at s = 0)."""
    laps = result["verdict"]["laps"]
    reference = run.get("reference")
    s = np.linspace(0.0, track.length, points + 1)
    left, right = track_edges(track, s)
    c, n = track.position(s), track.normal(s)
    w_left, w_right = (np.asarray(w, dtype=float) for w in track.half_widths(s))
    margin = float(result["margin_m"])
    return {"path": path_to_finish(run, track.length, laps), "laps": laps,
            "reference": None if reference is None else path_to_finish(reference, track.length, 1),
            "edges": (left, right), "band": (c + n * (w_left - margin)[:, None], c - n * (w_right - margin)[:, None]),
            "centre": c, "finish": np.array([left[0], right[0]])}


def plot_race(track, run: dict, result: dict, path):
    """The car's path over the track to the finish, coloured by speed, beside the ground truth's
    lap 1, the band the MPCC enforces, the track's edges and the finish line (:func:`race_plot_data`)."""
    data = race_plot_data(track, run, result)
    fig, ax = plt.subplots(figsize=(8, 6.6))
    for i, edge in enumerate(data["edges"]):
        ax.plot(edge[:, 0], edge[:, 1], "k-", lw=0.9, label="track edges" if i == 0 else None)
    band = f"edges − {result['margin_m']:.3f} m" + (
        f", ±{result['band_m']:g} m where narrowest" if result.get("band_m") is not None else "")
    for i, edge in enumerate(data["band"]):
        ax.plot(edge[:, 0], edge[:, 1], "--", color="tab:orange", lw=0.9,
                label=f"band the MPCC enforces\n({band})" if i == 0 else None)
    ax.plot(data["centre"][:, 0], data["centre"][:, 1], ":", color="0.6", lw=0.6, label="centre line")
    ax.plot(data["finish"][:, 0], data["finish"][:, 1], "-", color="k", lw=3.0, label="start and finish")
    p = data["path"]
    sc = ax.scatter(p["X"], p["Y"], c=p["speed"], s=2, cmap="viridis", zorder=3,
                    label=f"{result['controller']}, {data['laps']} lap{'s' if data['laps'] > 1 else ''} to the finish")
    fig.colorbar(sc, ax=ax, label="speed |v| (m/s)", shrink=0.6)
    if data["reference"] is not None:
        r = data["reference"]
        ax.plot(r["X"], r["Y"], "-", color="tab:red", lw=0.8, zorder=4, label="ground-truth MPCC, lap 1\n(the RMSE's reference)")
    laps = ", ".join(f"{t:.2f}" for t in result["lap_times"]) or "none"
    title = f"{result['controller']}: laps {laps} s; {result['verdict']['band_excursion_mm']:.1f} mm beyond the band"
    if result.get("rmse_vs_ground_truth") is not None:
        title += f"; path RMSE {1e3 * result['rmse_vs_ground_truth']:.1f} mm (lap 1)"
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3, fontsize=7, markerscale=4, frameon=False)
    save_figure(fig, path)


#: colour of each race-car method in every figure
METHOD_COLORS = {"ground-truth": "tab:red", "nominal": "tab:gray", "mmpc": "tab:blue",
                 "mmpc-gp": "tab:green", "alpaca": "tab:purple"}


def plot_rmse_box(summary: dict, path, title: str | None = None):
    """Box plot of the first-lap RMSE per method (paper Fig. car_lap_rmse): each method's box
    (Tukey whiskers) next to the paper's digitized box (grey), from an ``evaluate`` summary
    (its methods' ``paper`` entries)."""
    fig, ax = plt.subplots(figsize=(6.5, 4.0))
    stats, positions, colors, labels, ticks = [], [], [], [], []
    for i, (name, box) in enumerate(summary["methods"].items()):
        values = np.asarray(box.get("values", []), dtype=float)
        if box.get("median") is None:  # e.g. the ground truth: no RMSE against itself
            continue
        iqr = box["q3"] - box["q1"]
        lo, hi = box.get("whisker_low"), box.get("whisker_high")
        if lo is None:
            lo = float(values[values >= box["q1"] - 1.5 * iqr].min()) if values.size else box["q1"]
        if hi is None:
            hi = float(values[values <= box["q3"] + 1.5 * iqr].max()) if values.size else box["q3"]
        fliers = values[(values < lo) | (values > hi)] if values.size else []
        stats.append({"med": box["median"], "q1": box["q1"], "q3": box["q3"], "whislo": lo, "whishi": hi,
                      "fliers": fliers, "label": name})
        positions.append(i)
        colors.append(METHOD_COLORS.get(name, "tab:blue"))
        ref = box.get("paper")
        ticks.append(i if ref is None else i + 0.175)
        labels.append(f"{name}\n(n = {box['n']})" + ("" if ref is None else " | paper"))
        if ref is not None:
            stats.append({"med": ref["median"], "q1": ref["q1"], "q3": ref["q3"], "whislo": ref["whisker_low"],
                          "whishi": ref["whisker_high"], "fliers": [], "label": "paper"})
            positions.append(i + 0.35)
            colors.append("0.75")
    if stats:
        art = ax.bxp(stats, positions=positions, widths=0.28, patch_artist=True, showfliers=True)
        for patch, color in zip(art["boxes"], colors):
            patch.set_facecolor(color)
            patch.set_alpha(0.6)
        ax.set_xticks(ticks, labels, fontsize=8)
        if min(st["whislo"] for st in stats) > 0:  # a log axis only for positive RMSEs
            ax.set_yscale("log")
        ax.plot([], [], "s", color="0.75", label="paper (1000 realizations, digitized)")
        ax.legend(fontsize=8)
    ax.set_ylabel("first-lap RMSE vs ground-truth MPCC (m)")
    ax.set_title(title or f"{summary['realizations']} noise realizations", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    save_figure(fig, path)


def plot_grip_change(track, run: dict, result: dict, path):
    """Grip-change race (paper Fig. adaptation): the lap with the low-grip part of the track in
    orange and the ground truth dashed; contouring error and tire-force prediction error over time."""
    grip = result["grip"]
    fig = plt.figure(figsize=(11, 6))
    ax = fig.add_subplot(1, 2, 1)
    s = np.linspace(0.0, track.length, 600, endpoint=False)
    low = GripSchedule(grip["factor"], grip["start"], grip["end"]).active(s / track.length)
    for edge in (track.inner, track.outer):
        P = np.vstack([edge, edge[:1]])
        ax.plot(P[:, 0], P[:, 1], "k-", lw=0.8)
    c = track.position(s)
    ax.scatter(c[low, 0], c[low, 1], s=4, color="tab:orange", label=f"grip × {grip['factor']:g}")
    x = path_to_finish(run, track.length, result["verdict"]["laps"])
    ax.plot(x["X"], x["Y"], "-", color="tab:blue", lw=1.0, label=result["controller"])
    if "reference" in run:
        r = path_to_finish(run["reference"], track.length, 1)
        ax.plot(r["X"], r["Y"], "--", color="tab:red", lw=1.0, label="ground truth (lap 1)")
    ax.set_aspect("equal")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("grip change: " + ", ".join(f"{t:.2f}" for t in result["lap_times"]) + " s")
    ax = fig.add_subplot(2, 2, 2)
    ax.plot(run["t"], 100 * contouring_error(track, run), color="tab:blue", lw=0.8, label=result["controller"])
    if "reference" in run:
        ref = run["reference"]
        ax.plot(ref["t"], 100 * contouring_error(track, ref), "--", color="tab:red", lw=0.8, label="ground truth")
    ax.set_ylabel("contouring error (cm)")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(2, 2, 4, sharex=ax)
    if "tire_error" in run:
        ax.semilogy(run["t_alpha"], run["tire_error"], color="tab:blue", lw=0.8)
        for ev in grip["changes"]:
            ax.axvline(ev["t_s"], color="tab:orange", lw=0.8)
            if ev["pre_error_N"]:
                t_end = ev["t_s"] + (ev["recovery_s"] or 0.0)
                ax.hlines(2 * ev["pre_error_N"], ev["t_s"], max(t_end, ev["t_s"] + 0.05), color="k", lw=1.5)
    ax.set_ylabel("tire-force prediction error (N)")
    ax.set_xlabel("t (s)")
    save_figure(fig, path)


# ----------------------------------------------------------------------------- shared helpers
# (used by ``figures.py`` and the notebooks)

def track_edges(track, s):
    """Left and right track edges ``(len(s), 2)`` each at arc lengths ``s``: c(s) ± n(s)·w(s)."""
    s = np.asarray(s, dtype=float)
    c, n = track.position(s), track.normal(s)
    left, right = track.half_widths(s)
    return c + n * np.asarray(left)[:, None], c - n * np.asarray(right)[:, None]


def draw_track(ax, track, *, highlight=None, highlight_color="tab:orange", centre=True, lw=0.9,
               points: int = 800):
    """Track edges (black) on ``ax``, equal aspect; ``highlight=(start, end)`` lap fractions drawn
    in ``highlight_color`` (the paper's reduced-grip half is ``(0.5, 1.0)``)."""
    s = np.linspace(0.0, track.length, points + 1)
    left, right = track_edges(track, s)
    frac = s / track.length
    for edge in (left, right):
        ax.plot(edge[:, 0], edge[:, 1], "k-", lw=lw)
        if highlight is not None:
            lo, hi = highlight
            inside = (frac >= lo) & (frac <= hi)
            ax.plot(np.where(inside, edge[:, 0], np.nan), np.where(inside, edge[:, 1], np.nan), "-",
                    color=highlight_color, lw=2.2 * lw)
    if centre:
        c = track.position(s)
        ax.plot(c[:, 0], c[:, 1], ":", color="0.6", lw=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")


def plot_cart_pole(payload: dict, path):
    """Time to swing up and balance per held-out task and controller (``metampc cart-pole``): one
    dot per noise seed, the median as a bar; runs that never balance sit on the top line."""
    runs, tasks = payload["runs"], payload["tasks"]
    names = list(dict.fromkeys(r["controller"] for r in runs))
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.6 * len(tasks), 3.4), squeeze=False)
    finite = [r["time_to_balance"] for r in runs if np.isfinite(r["time_to_balance"])]
    top = 1.1 * max(finite + [1.0])
    for ti, ax in enumerate(axes[0]):
        for j, name in enumerate(names):
            t = np.array([r["time_to_balance"] for r in runs if r["task"] == ti and r["controller"] == name])
            shown = np.where(np.isfinite(t), t, top)
            ax.scatter(np.full(len(t), j) + np.linspace(-0.15, 0.15, len(t)), shown, s=10, alpha=0.7)
            ax.hlines(np.median(shown), j - 0.3, j + 0.3, color="k")
        ax.axhline(top, color="0.6", lw=0.8, ls="--")
        ax.text(-0.4, top, "never balanced", fontsize=7, va="bottom", color="0.4")
        ax.set_xticks(range(len(names)), names, rotation=30)
        task = tasks[ti]
        ax.set_title(f"task {ti}: cart +{task['cart_payload']:g} kg, pole +{task['pole_payload']:g} kg", fontsize=9)
        ax.set_ylabel("time to swing up and balance (s)" if ti == 0 else "")
    save_figure(fig, path)


def plot_meta_test(payload: dict, trace: dict, path):
    """``metampc meta-test``: per-task RMSE of the meta-learned model and both baselines, and the
    first task's first output predicted online (±2σ) against the samples."""
    tasks = payload["tasks"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.6))
    idx = np.arange(len(tasks))
    for j, (key, label) in enumerate((("rmse", payload.get("method", "meta-learned")),
                                      ("baseline_linear_rmse", "linear BLR"), ("baseline_zero_rmse", "zero"))):
        vals = [np.nan if t[key] is None else t[key] for t in tasks]
        a1.bar(idx + (j - 1) * 0.27, vals, width=0.27, label=label)
    a1.set_xticks(idx, [str(t["task"]) for t in tasks], rotation=30)
    a1.set_ylabel("online RMSE (outputs pooled)")
    a1.legend(fontsize=8)
    k = np.arange(len(trace["y"]))
    m, s = np.asarray(trace["mean"]), np.sqrt(np.asarray(trace["var"]))
    a2.fill_between(k, m - 2 * s, m + 2 * s, alpha=0.35, label="±2σ")
    a2.plot(k, trace["y"], ".", ms=1.5, color="k", label="sample")
    a2.plot(k, m, lw=0.8, label="prediction before the update")
    a2.set_xlabel(f"sample of {tasks[0]['task']}")
    a2.set_ylabel(trace["output"])
    a2.legend(fontsize=8)
    save_figure(fig, path)
