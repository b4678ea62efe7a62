"""The contouring and lag errors and the track band linearized about the guess's progress θ̄
(paper §4.2; Liniger et al. 2015): per stage a quadratic cost in (X, Y, θ) and two band rows in
(X, Y, σ), both affine in the plan, recomputed each solve (docs/mpcc.md, "Cost").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...models.track import Track
from ... import compiled
from .settings import MpccWeights

__all__ = ["TrackLinearization", "linearize_track"]


@dataclass(frozen=True)
class TrackLinearization:
    """The data about ``theta_bar`` (N+1,): stage costs ``½ vᵀQv + bᵀv + c`` of v = (X_k, Y_k, θ_k)
    and band rows ``lb ≤ A (X_k, Y_k, σ_k) ≤ ub``, k = 1..N (arrays with a leading axis of N)."""

    theta_bar: np.ndarray
    Q: np.ndarray
    b: np.ndarray
    c: np.ndarray
    A: np.ndarray
    lb: np.ndarray
    ub: np.ndarray


def linearize_track(track: Track, weights: MpccWeights, band_margin: float, theta_bar) -> TrackLinearization:
    """The stage costs and band rows about θ̄_1..θ̄_N; the band keeps ``band_margin`` (m) from each
    edge.  With the centre line ``c̄``, tangent ``t̄``, left normal ``n̄`` at θ̄:
    ``e_c = n̄ᵀ(p − c̄)``, ``e_l = −t̄ᵀ(p − c̄) + (θ − θ̄)``.  On the numba backend its compiled twin
    (:func:`metampc_drake.compiled.contouring.linearize_track`, the same floats)."""
    w = weights
    theta_bar = np.asarray(theta_bar, dtype=float)
    tb = theta_bar[1:]
    c, t, wl, wr = track.frames(tb)
    kernels = compiled.twin("contouring")
    if kernels is not None:
        margin = np.asarray(band_margin, dtype=float)  # (np.broadcast_to costs ~10x np.full for a scalar)
        margin = np.full(tb.shape, margin) if margin.ndim == 0 else np.broadcast_to(margin, tb.shape).copy()
        arrays = kernels.linearize_track(c, t, wl, wr, np.ascontiguousarray(tb), float(w.q_c), float(w.q_l),
                                         float(w.terminal_factor), margin)
        return TrackLinearization(theta_bar.copy(), *arrays)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    nc = np.sum(n * c, axis=1)
    tc = np.sum(t * c, axis=1)
    N = len(tb)
    qc = np.full(N, w.q_c)
    ql = np.full(N, w.q_l)
    qc[-1] *= w.terminal_factor
    ql[-1] *= w.terminal_factor
    # e_c = a_cᵀ[X, Y, θ] + b_c,  e_l = a_lᵀ[X, Y, θ] + b_l  (all stages at once)
    a_c = np.column_stack([n, np.zeros(N)])
    a_l = np.column_stack([-t, np.ones(N)])
    b_c, b_l = -nc, tc - tb
    Q = 2.0 * (qc[:, None, None] * a_c[:, :, None] * a_c[:, None, :]
               + ql[:, None, None] * a_l[:, :, None] * a_l[:, None, :])
    bvec = 2.0 * ((qc * b_c)[:, None] * a_c + (ql * b_l)[:, None] * a_l)
    const = qc * b_c ** 2 + ql * b_l ** 2
    A = np.empty((N, 2, 3))
    A[:, :, :2] = n[:, None, :]
    A[:, 0, 2], A[:, 1, 2] = -1.0, 1.0
    m = band_margin
    lb = np.column_stack([np.full(N, -np.inf), nc - (wr - m)])
    ub = np.column_stack([nc + (wl - m), np.full(N, np.inf)])
    return TrackLinearization(theta_bar.copy(), Q, bvec, const, A, lb, ub)
