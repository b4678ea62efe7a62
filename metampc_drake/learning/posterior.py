"""Bayesian linear regression (BLR) over the weights α of f(x) = Φ(x)ᵀα, in torch (paper eq. model_qm).

Notation: Φ (N, E) stacks the feature rows φ_iᵀ = Φ(x_i)ᵀ; the prior is α ~ N(μ_p, Σ_p); σ² is the
noise variance.  The task posterior (paper eq. model_qm; docs/method.md) is

    Σ_m = (Σ_p⁻¹ + ΦᵀΦ/σ²)⁻¹,   μ_m = Σ_m(Σ_p⁻¹μ_p + Φᵀy/σ²).

Gaussians over α are kept in *information form*: a mean and the lower Cholesky factor L of the
precision Λ = Σ⁻¹ = L Lᵀ.  Every product with Σ is a triangular or Cholesky solve; no inverse of an
ill-conditioned matrix (e.g. the SoR prior precision K_ZZ + jitter·I) is ever formed.

All functions batch over leading dimensions: one BLR per output dimension d = 1..D_out shares Φ and
has its own σ²_d, so means are (D, E), precision factors (D, E, E) and noise variances (D,).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

Tensor = torch.Tensor


@dataclass
class Gaussian:
    """Weight-space Gaussian N(mean, Λ⁻¹) with Λ = prec_chol·prec_cholᵀ; mean (..., E), prec_chol (..., E, E)."""

    mean: Tensor
    prec_chol: Tensor

    @classmethod
    def from_precision(cls, mean: Tensor, precision: Tensor) -> "Gaussian":
        return cls(mean, torch.linalg.cholesky(precision))

    @classmethod
    def from_cov(cls, mean: Tensor, cov: Tensor) -> "Gaussian":
        """Convenience constructor (tests, exports): Λ = Σ⁻¹ through the Cholesky factor of Σ."""
        C = torch.linalg.cholesky(cov)
        return cls(mean, torch.linalg.cholesky(torch.cholesky_inverse(C)))

    @property
    def dim(self) -> int:
        return self.mean.shape[-1]

    def precision(self) -> Tensor:
        return self.prec_chol @ self.prec_chol.transpose(-1, -2)

    def cov(self) -> Tensor:
        """Σ = Λ⁻¹ (only for reporting / the online prior; objectives use solves)."""
        return torch.cholesky_inverse(self.prec_chol)

    def solve(self, B: Tensor) -> Tensor:
        """Σ B for B (..., E, K)."""
        return torch.cholesky_solve(B, self.prec_chol)

    def whiten(self, Phi: Tensor) -> Tensor:
        """A = L⁻¹Φᵀ, so that Φ Σ Φᵀ = AᵀA.

        Phi ``(*B, N, E)``.  If this Gaussian has a per-output axis (factor ``(*B', D, E, E)``), a D
        axis is inserted into Phi, giving ``(*B, D, E, N)``; otherwise ``(*B, E, N)``.
        """
        PhiT = Phi.transpose(-1, -2)
        if self.prec_chol.dim() >= 3:
            PhiT = PhiT.unsqueeze(-3)
        return torch.linalg.solve_triangular(self.prec_chol, PhiT, upper=False)

    def quad(self, Phi: Tensor) -> Tensor:
        """φ_iᵀ Σ φ_i for each row of Phi ``(*B, N, E)`` -> ``(*B, [D,] N)``."""
        return self.whiten(Phi).pow(2).sum(-2)

    def logdet_cov(self) -> Tensor:
        """``log|Σ|`` = −2 Σ log diag L."""
        return -2.0 * torch.log(torch.diagonal(self.prec_chol, dim1=-2, dim2=-1)).sum(-1)

    def sample(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """Reparameterized draws α = μ + L⁻ᵀε, ε ~ N(0, I): shape (S, ..., E)."""
        shape = (num_samples, *self.mean.shape)
        eps = torch.randn(shape, dtype=self.mean.dtype, device=self.mean.device, generator=generator)
        L = self.prec_chol.expand(*self.mean.shape[:-1], self.dim, self.dim)
        z = torch.linalg.solve_triangular(L.transpose(-1, -2), eps.unsqueeze(-1), upper=True)
        return self.mean + z.squeeze(-1)


def blr_posterior(Phi: Tensor, Y: Tensor, prior: Gaussian, noise_var: Tensor) -> Gaussian:
    """Task posterior q_m(α) = N(μ_m, Σ_m) (paper eq. model_qm), one per output dim.

    Phi ``(*B, N, E)``, Y ``(*B, N)`` or ``(*B, N, D)``, prior mean (E,) or (D, E) with factor (E, E) or
    (D, E, E), noise_var (D,); ``*B`` are optional task axes (rows of zeros in Phi and Y are inert,
    which is how padded tasks are handled).  Information form:
    Λ_m = Λ_p + ΦᵀΦ/σ², Λ_m μ_m = Λ_p μ_p + Φᵀy/σ².  Returns mean ``(*B, D, E)``, factor ``(*B, D, E, E)``.
    """
    if Y.dim() == Phi.dim() - 1:
        Y = Y.unsqueeze(-1)
    D = Y.shape[-1]
    s2 = noise_var.reshape(D, 1)
    Lp = prior.prec_chol
    lam_p = Lp @ Lp.transpose(-1, -2)
    PhiT = Phi.transpose(-1, -2)
    lam = lam_p + (PhiT @ Phi).unsqueeze(-3) / s2.unsqueeze(-1)
    Lm = torch.linalg.cholesky(lam)
    h = (lam_p @ prior.mean.unsqueeze(-1)).squeeze(-1) + (PhiT @ Y).transpose(-1, -2) / s2
    mean = torch.cholesky_solve(h.unsqueeze(-1), Lm).squeeze(-1)
    return Gaussian(mean, Lm)


def predict_f(post: Gaussian, Phi_star: Tensor, full_cov: bool = False):
    """Predictive of f = Φ₊α at new inputs Phi_star (N₊, E): mean Φ₊μ (D, N₊) and variance
    diag(Φ₊ΣΦ₊ᵀ) (D, N₊), or the full covariance (D, N₊, N₊) (Φ₊: the features at the new inputs)."""
    mean = post.mean @ Phi_star.transpose(-1, -2)
    A = post.whiten(Phi_star)
    if full_cov:
        return mean, A.transpose(-1, -2) @ A
    return mean, A.pow(2).sum(-2)


def predict_y(post: Gaussian, Phi_star: Tensor, noise_var: Tensor, full_cov: bool = False):
    """Predictive of y = f + w at new inputs: the f predictive plus σ²_d (on the diagonal)."""
    mean, var = predict_f(post, Phi_star, full_cov=full_cov)
    s2 = noise_var.reshape(-1, 1)
    if full_cov:
        n = var.shape[-1]
        return mean, var + s2.unsqueeze(-1) * torch.eye(n, dtype=var.dtype, device=var.device)
    return mean, var + s2


def gaussian_kl(q: Gaussian, p: Gaussian) -> Tensor:
    """Closed-form KL(q ‖ p) of two weight-space Gaussians (batched), Cholesky based:

    ½[tr(Λ_p Σ_q) + (μ_q − μ_p)ᵀΛ_p(μ_q − μ_p) − E + log|Σ_p| − log|Σ_q|],
    with tr(Λ_p Σ_q) = ‖L_q⁻¹ L_p‖²_F.
    """
    E = q.dim
    batch = torch.broadcast_shapes(q.mean.shape[:-1], p.mean.shape[:-1])
    Lq = q.prec_chol.expand(*batch, E, E)
    Lp = p.prec_chol.expand(*batch, E, E)
    tr = torch.linalg.solve_triangular(Lq, Lp, upper=False).pow(2).sum((-2, -1))
    diff = (q.mean - p.mean).expand(*batch, E)
    maha = (Lp.transpose(-1, -2) @ diff.unsqueeze(-1)).squeeze(-1).pow(2).sum(-1)
    logdet_q = q.logdet_cov().expand(batch)
    logdet_p = p.logdet_cov().expand(batch)
    return 0.5 * (tr + maha - E + logdet_p - logdet_q)


LOG_2PI = math.log(2.0 * math.pi)
