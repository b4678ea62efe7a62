"""The online prior of α from the meta-training tasks' posteriors (docs/method.md, "The online prior").

Task moments (paper Algorithm 1 line 7, made precise): with the M task posteriors N(μ_m, Σ_m) of one
output,

    μ_p = (1/M) Σ_m μ_m,
    Σ_p = spread²·S + Σ̄ + κ·F + 1e-9·(tr/E)·I,      F = (tr(S G) / tr(B G))·B,

S the sample covariance of the μ_m (ddof 1; 0 for one task), Σ̄ the average Σ_m. With few tasks S
has rank M − 1 (2 at M = 3): online BLR could then move the weights only within the span of the
training tasks' differences. The floor κ·F (κ = 0: the rule of the shipped checkpoints) lets it
leave that span: B is the basis' own prior covariance (SoR: K_ZZ⁻¹, the GP prior of its kernel, so
φ(x)ᵀBφ(x) ≤ s² at every x; linear features: I), scaled so that its prior variance averaged over the
training inputs (G = the pooled ΦᵀΦ/N) equals that of the between-task part S. Without B and G the
floor is (tr S / E)·I.

:func:`choose_prior` picks spread and κ on a grid by the leave-one-task-out criterion: for each task
m, the prior built from the other tasks' posteriors, scored by the log evidence of task m's data,
log N(y_m | Φμ_p, ΦΣ_pΦᵀ + σ²I). The evidence is the product of the one-step predictive densities
(chain rule), so this is the log score of the meta-test replay (predict, then update) on a task the
prior has not seen. Everything is computed from per-task sufficient statistics (ΦᵀΦ, Φᵀy, yᵀy, N).
"""

from __future__ import annotations

import math

import numpy as np
import torch

DTYPE = torch.float64
#: the grid of :func:`choose_prior`
SPREADS = (0.25, 0.5, 1.0, 2.0, 4.0)
FLOORS = (0.0, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)
RULE = ("task-moments: mean = average of the meta-training task posterior means mu_m; cov = spread^2 * sample "
        "covariance S (ddof=1; 0 for one task) of the mu_m + average task posterior covariance Sigma_m "
        "+ floor * F + 1e-9*(trace/E)*I, F = (tr(S G)/tr(B G)) B with B the basis prior covariance and G the pooled "
        "Phi^T Phi / N (priors.py), with spread = {spread:g}, floor = {floor:g}{how}; per output "
        "dim, in original units")


def floor_shape(ref: torch.Tensor, shape=None) -> torch.Tensor:
    """F = (tr(R G)/tr(B G))·B per output for the reference covariance R (D, E, E) (module
    docstring); ``shape`` = (B (E, E) or (D, E, E), G (E, E)), or None for B = G = I."""
    D, E = ref.shape[0], ref.shape[-1]
    if shape is None:
        B, G = torch.eye(E, dtype=DTYPE), torch.eye(E, dtype=DTYPE)
    else:
        B, G = (torch.as_tensor(a, dtype=DTYPE) for a in shape)
    B = B.expand(D, E, E)
    num = torch.einsum("dij,ji->d", ref, G)
    den = torch.einsum("dij,ji->d", B, G).clamp_min(1e-300)
    return (num / den).reshape(D, 1, 1) * B


def task_moments(means: torch.Tensor, covs: torch.Tensor, spread: float = 1.0, floor: float = 0.0, shape=None):
    """The task-moments prior (module docstring) from means (M, D, E) and covs (M, D, E, E):
    (mean (D, E), cov (D, E, E)). ``floor`` = 0 is the rule of the shipped checkpoints; ``shape``
    the (B, G) of the floor (:func:`floor_shape`). With one task S = 0 and the floor scales with Σ̄."""
    M, D, E = means.shape
    mean = means.mean(0)
    dev = means - mean
    scov = torch.einsum("mdi,mdj->dij", dev, dev) / (M - 1) if M > 1 else torch.zeros(D, E, E, dtype=DTYPE)
    cov = spread**2 * scov + covs.mean(0)
    if floor:
        cov = cov + floor * floor_shape(scov if M > 1 else covs.mean(0), shape)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    tr = torch.diagonal(cov, dim1=-2, dim2=-1).mean(-1).clamp_min(1e-300)
    cov = cov + 1e-9 * tr.reshape(D, 1, 1) * torch.eye(E, dtype=DTYPE)
    return mean, cov


def sufficient_stats(Phi: np.ndarray, Y: np.ndarray) -> dict:
    """ΦᵀΦ (E, E), Φᵀy (E, D), yᵀy (D,), N of one task."""
    Phi = np.asarray(Phi, dtype=float)
    Y = np.asarray(Y, dtype=float).reshape(Phi.shape[0], -1)
    return {"A": Phi.T @ Phi, "c": Phi.T @ Y, "yy": np.einsum("nd,nd->d", Y, Y), "n": Phi.shape[0]}


def log_evidence(stats: dict, mean: np.ndarray, cov: np.ndarray, noise_var: np.ndarray) -> float:
    """Σ_d log N(y_d | Φμ_d, ΦΣ_dΦᵀ + σ²_d I) from sufficient statistics: with Σ_d = LLᵀ,
    G = I + LᵀAL/σ², u = Lᵀ(c − Aμ), rᵀr = yᵀy − 2μᵀc + μᵀAμ,
    log p = −½[N log 2πσ² + log|G| + rᵀr/σ² − uᵀG⁻¹u/σ⁴] (Woodbury; G ⪰ I keeps it stable)."""
    A, c, yy, n = stats["A"], stats["c"], stats["yy"], stats["n"]
    total = 0.0
    for d in range(mean.shape[0]):
        s2 = float(noise_var[d])
        L = np.linalg.cholesky(cov[d])
        mu = mean[d]
        G = np.eye(len(mu)) + L.T @ A @ L / s2
        Lg = np.linalg.cholesky(G)
        u = L.T @ (c[:, d] - A @ mu)
        w = np.linalg.solve(Lg, u)
        rr = yy[d] - 2.0 * mu @ c[:, d] + mu @ A @ mu
        total += -0.5 * (n * math.log(2 * math.pi * s2) + 2.0 * np.log(np.diag(Lg)).sum() + rr / s2 - w @ w / s2**2)
    return float(total)


def choose_prior(means, covs, stats, noise_var, spreads=SPREADS, floors=FLOORS, shape=None):
    """(spread, floor, table) maximizing the leave-one-task-out log evidence (module docstring).

    ``means`` (M, D, E), ``covs`` (M, D, E, E) the task posteriors, ``stats`` M
    :func:`sufficient_stats`, ``noise_var`` (D,). ``spreads``/``floors``: the candidates (a
    one-element list fixes that one); ``shape`` the floor's (B, G). Ties keep the first candidate."""
    means = torch.as_tensor(means, dtype=DTYPE)
    covs = torch.as_tensor(covs, dtype=DTYPE)
    M = means.shape[0]
    nv = np.asarray(noise_var, dtype=float).reshape(-1)
    table, best = [], None
    for spread in spreads:
        for floor in floors:
            score = 0.0
            try:
                for m in range(M):
                    keep = [i for i in range(M) if i != m]
                    mean, cov = task_moments(means[keep], covs[keep], spread, floor, shape)
                    score += log_evidence(stats[m], mean.numpy(), cov.numpy(), nv)
            except np.linalg.LinAlgError:
                score = -math.inf
            table.append({"spread": float(spread), "floor": float(floor), "loto_log_evidence": float(score)})
            if best is None or score > best[2]:
                best = (float(spread), float(floor), score)
    return best[0], best[1], table


def rule_text(spread: float, floor: float, chosen: bool) -> str:
    how = " (chosen by the leave-one-task-out log evidence)" if chosen else ""
    return RULE.format(spread=spread, floor=floor, how=how)
