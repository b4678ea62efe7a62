"""Matplotlib figures from the commands' JSON payloads (Agg backend, files only)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def _save(fig, path):
    """Write the figure (creating its folder) and close it."""
    from pathlib import Path
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_elbo_landscape(payload: dict, path):
    """−ELBO vs the cosine frequency σ (paper Fig. 1c)."""
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(payload["sigma"], payload["neg_elbo"])
    ax.set_xlabel("σ (cosine frequency)")
    ax.set_ylabel("−ELBO")
    ax.set_title("known basis −Ts·cos(σp), 7 training slopes")
    _save(fig, path)


def plot_mountain_car(result: dict, path):
    """Residual prediction with ±2σ (paper MC7–9) and the closed-loop positions."""
    import numpy as np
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
    _save(fig, path)


def plot_race(track, run: dict, result: dict, path):
    """The car's path over the track (boundaries, centre line), coloured by speed."""
    import numpy as np
    fig, ax = plt.subplots(figsize=(7, 6))
    for poly, style in ((track.inner, "k-"), (track.outer, "k-"), (track.centre, "k:")):
        P = np.vstack([poly, poly[:1]])
        ax.plot(P[:, 0], P[:, 1], style, lw=0.8)
    x = run["state"]
    speed = np.hypot(x[:, 3], x[:, 4])
    sc = ax.scatter(x[:, 0], x[:, 1], c=speed, s=2, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="speed (m/s)")
    laps = ", ".join(f"{t:.2f}" for t in result["lap_times"])
    ax.set_title(f"{result['controller']}: laps [{laps}] s, max violation {result['max_boundary_violation_m']:.3f} m")
    ax.set_aspect("equal")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    _save(fig, path)


# ----------------------------------------------------------------------------- shared helpers
# (used by ``figures.py`` and the notebooks)

def track_edges(track, s):
    """Left and right track edges ``(len(s), 2)`` each at arc lengths ``s``: c(s) ± n(s)·w(s)."""
    import numpy as np
    s = np.asarray(s, dtype=float)
    c, n = track.position(s), track.normal(s)
    left, right = track.half_widths(s)
    return c + n * np.asarray(left)[:, None], c - n * np.asarray(right)[:, None]


def draw_track(ax, track, *, highlight=None, highlight_color="tab:orange", centre=True, lw=0.9,
               points: int = 800):
    """Track edges (black) on ``ax``, equal aspect; ``highlight=(start, end)`` lap fractions drawn
    in ``highlight_color`` (the paper's reduced-grip half is ``(0.5, 1.0)``)."""
    import numpy as np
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


def first_lap(run: dict, length: float):
    """Index one past the first-lap end of a race run (all samples if the lap is not complete)."""
    import numpy as np
    idx = np.flatnonzero(run["progress"][:, 1] >= length)
    return int(idx[0]) + 1 if idx.size else len(run["progress"])
