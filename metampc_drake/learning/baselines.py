"""The linear baseline of meta-test (docs/method.md, "Baselines of meta-test"): online BLR on the
linear features φ(x) = [(x − x̄)/s_x, 1] (:class:`~metampc_drake.learning.featuremap.LinearFeatures`),
whose prior comes from the meta-training tasks' own least-squares fits by the same rule as the
meta-learned prior (:mod:`.priors`).

Per task m and output d the least-squares fit β_md = (ΦᵀΦ)⁻¹Φᵀy_d is the posterior mean under a flat
prior, with covariance σ̂²_md(ΦᵀΦ)⁻¹ (σ̂² the residual variance, N − E degrees of freedom); the noise
variance is the residual variance pooled over the tasks. Computed at meta-training and stored in the
checkpoint (``baselines.linear``), so meta-test needs no training data.
"""

from __future__ import annotations

import numpy as np
import torch

from .featuremap import FeatureModel, LinearFeatures
from .priors import choose_prior, rule_text, sufficient_stats, task_moments


def fit_linear_baseline(tasks, spread=None, floor=None) -> dict:
    """The ``baselines.linear`` checkpoint entry from ``[(X (n, d), Y (n, D)), ...]`` (raw units).

    ``spread``/``floor``: the prior rule's (None: chosen by :func:`~.priors.choose_prior`)."""
    data = [(np.asarray(t[0], dtype=float), np.asarray(t[1], dtype=float)) for t in tasks]
    data = [(X[:, None] if X.ndim == 1 else X, Y[:, None] if Y.ndim == 1 else Y) for X, Y in data]
    Xall = np.vstack([X for X, _ in data])
    shift = Xall.mean(0)
    scale = Xall.std(0)
    scale = np.where(scale > 0, scale, 1.0)
    fm = LinearFeatures(shift, scale)
    E = fm.num_features
    means, covs, stats, rss, dof = [], [], [], 0.0, 0
    for X, Y in data:
        Phi = fm.batch(X)
        beta, *_ = np.linalg.lstsq(Phi, Y, rcond=None)  # (E, D)
        r = Y - Phi @ beta
        n_dof = max(Phi.shape[0] - E, 1)
        s2 = (r ** 2).sum(0) / n_dof  # (D,)
        s2 = np.where(s2 > 0, s2, np.finfo(float).tiny)
        P = np.linalg.pinv(Phi.T @ Phi)
        P = 0.5 * (P + P.T)
        means.append(beta.T)
        covs.append(s2[:, None, None] * P[None])
        stats.append(sufficient_stats(Phi, Y))
        rss, dof = rss + (r ** 2).sum(0), dof + n_dof
    noise_var = np.maximum(rss / dof, 1e-12 * np.mean([(Y ** 2).mean(0) for _, Y in data], axis=0) + 1e-300)
    means_t, covs_t = torch.as_tensor(np.stack(means)), torch.as_tensor(np.stack(covs))
    gram = sum(st["A"] for st in stats) / sum(st["n"] for st in stats)
    shape = (np.eye(E), gram)  # the floor: isotropic in the standardized inputs
    chosen = spread is None or floor is None
    if chosen:
        spread, floor, table = choose_prior(means_t, covs_t, stats, noise_var,
                                            **({"spreads": [spread]} if spread is not None else {}),
                                            **({"floors": [floor]} if floor is not None else {}), shape=shape)
    else:
        table = []
    mean, cov = task_moments(means_t, covs_t, spread, floor, shape)
    return {"features": "linear [(x - shift)/scale, 1]", "shift": torch.as_tensor(shift),
            "scale": torch.as_tensor(scale), "prior": {"mean": mean, "cov": cov, "rule": rule_text(spread, floor, chosen)},
            "noise_var": torch.as_tensor(noise_var), "prior_choice": table}


def linear_model(entry: dict) -> FeatureModel:
    """The run-time model of a ``baselines.linear`` checkpoint entry."""
    def a(v):
        return v.detach().cpu().numpy() if torch.is_tensor(v) else np.asarray(v, dtype=float)
    return FeatureModel(LinearFeatures(a(entry["shift"]), a(entry["scale"])), a(entry["prior"]["mean"]),
                        a(entry["prior"]["cov"]), a(entry["noise_var"]), {"baseline": "linear"})
