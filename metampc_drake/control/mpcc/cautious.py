"""The cautious MPCC: slip and track constraints tightened by the tire model's predicted force
uncertainty (docs/mpcc.md, "Cautious mode").  The online BLR's posterior ``α ~ N(μ, Σ)`` gives the
force at slip s a standard deviation ``σ_F(s) = sqrt(φ(s)ᵀ Σ φ(s))`` (paper eq. 5 with the weight
posterior of §3); ``κ`` standard deviations of it are turned into

* a smaller slip bound per tire: the slip that the force uncertainty at the bound spans on the
  learned curve's initial slope, ``s_max − κ σ_F(±s_max) / F̂'(0)`` (never below ``s_max / 2``);
* a narrower band per stage: the lateral drift of a force error of ``κ σ`` held from stage 0 on,
  ``d_k = (κ Ts² / m) Σ_{j<k} (k − j − ½) σ_j`` (a double integrator: the force error of stage j
  moves the car by ``(k − j − ½) Ts² σ_j / m`` by stage k), capped at ``cap``, with ``σ_j`` the
  RSS of the front and rear force std at stage j's guessed slips.
"""

from __future__ import annotations

import numpy as np

__all__ = ["force_std", "slip_tightening", "band_tightening"]


def force_std(features, cov, s) -> np.ndarray:
    """``σ_F(s) = sqrt(φ(s)ᵀ Σ φ(s))`` (B,) for slips ``s`` (B,) of one tire's features."""
    phi = features.batch(np.asarray(s, dtype=float).reshape(-1, 1))
    return np.sqrt(np.maximum(np.einsum("bi,ij,bj->b", phi, cov, phi), 0.0))


def slip_tightening(features, mean, cov, slip_max: float, kappa: float) -> float:
    """The cautious slip bound of one tire: ``max(s_max − κ σ_F / F̂'(0), s_max / 2)`` with ``σ_F``
    the larger of ``σ_F(±s_max)`` and ``F̂'(0) = φ'(0)ᵀμ`` the learned curve's slope at zero slip
    (the bound is left as it is when the slope is not positive)."""
    sigma = float(np.max(force_std(features, cov, [-slip_max, slip_max])))
    slope = float(features.batch_derivative(np.zeros(1))[0] @ np.asarray(mean, dtype=float))
    if not slope > 0.0:
        return float(slip_max)
    return float(max(slip_max - kappa * sigma / slope, 0.5 * slip_max))


def band_tightening(sigma, Ts: float, mass: float, kappa: float, cap: float) -> np.ndarray:
    """``d_k = min((κ Ts² / m) Σ_{j<k} (k − j − ½) σ_j, cap)`` for k = 1..N from the per-stage
    force std ``σ`` (N,) (module docstring)."""
    sigma = np.asarray(sigma, dtype=float)
    N = sigma.size
    k = np.arange(1, N + 1)[:, None]
    j = np.arange(N)[None, :]
    weights = np.where(j < k, k - j - 0.5, 0.0)
    return np.minimum(kappa * Ts * Ts / mass * (weights @ sigma), cap)
