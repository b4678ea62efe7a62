"""Torch bases Φ(x) ∈ R^E for meta-training (paper eq. E-dim KL; docs/method.md, "Bases").

Every basis is an ``nn.Module`` with

- ``phi(X)``: (N, d) -> (N, E), the feature rows φ(x_i)ᵀ;
- ``prior_gaussian(noise_var)`` / ``prior(noise_var)``: the *basis prior* p(α) used in the ELBO, as a
  :class:`~metampc_drake.learning.posterior.Gaussian` in information form, or as (mean, cov);
- ``kernel(X1, X2)``: the GP kernel k whose E-dimensional approximation the basis is (trace term);
- ``trace_gap(X)``: tr(K_XX − Φ Σ_p Φᵀ) of the Titsias bound (0 when the kernel *is* φᵀΣ_pφ);
- ``spec()``: the checkpoint ``basis`` entry, in the original input units.

Inputs: the bases take X in *original* units and apply their own fixed normalization
u = (x − input_shift)/input_scale (buffers, not trained); learnable hyperparameters live in the
normalized units.  ``spec()`` folds the normalization back in, so the numpy featuremap evaluated on
original inputs reproduces ``phi`` exactly.

Noise variance σ²: one learnable positive scalar per output dimension, owned by :class:`MetaModel`
(the basis plus σ²), not by the basis; the neural prior depends on σ² and receives it as an argument.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .posterior import Gaussian

Tensor = torch.Tensor
DTYPE = torch.float64


def _t(x, shape=None) -> Tensor:
    t = torch.as_tensor(x, dtype=DTYPE).clone()
    return t if shape is None else t.reshape(shape)


class Basis(nn.Module):
    """Common interface; see the module docstring."""

    kind = "abstract"
    #: True when k(x, x') = φ(x)ᵀΣ_pφ(x') exactly, so the ELBO trace term vanishes.
    degenerate = True

    input_dim: int
    num_features: int

    def normalize(self, X: Tensor) -> Tensor:
        X = torch.as_tensor(X, dtype=DTYPE)
        if X.dim() == 1:
            X = X.unsqueeze(-1)
        return (X - self.input_shift) / self.input_scale

    def phi(self, X: Tensor) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def prior_gaussian(self, noise_var: Tensor | None = None) -> Gaussian:  # pragma: no cover
        raise NotImplementedError

    def prior(self, noise_var: Tensor | None = None):
        """(mean, cov) of the basis prior p(α): (E,), (E, E), or with a leading D for per-output priors."""
        g = self.prior_gaussian(noise_var)
        return g.mean, g.cov()

    def kernel(self, X1: Tensor, X2: Tensor, noise_var: Tensor | None = None) -> Tensor:
        """Degenerate kernel φ(x)ᵀΣ_pφ(x') (overridden by SoR, whose kernel is the SE kernel)."""
        g = self.prior_gaussian(noise_var)
        A1, A2 = g.whiten(self.phi(X1)), g.whiten(self.phi(X2))
        return A1.transpose(-1, -2) @ A2

    def kernel_diag(self, X: Tensor, noise_var: Tensor | None = None) -> Tensor:
        return self.prior_gaussian(noise_var).quad(self.phi(X))

    def trace_gap(self, X: Tensor, Phi: Tensor | None = None, prior: Gaussian | None = None,
                  mask: Tensor | None = None) -> Tensor:
        """tr(K_XX − Φ Σ_p Φᵀ) (the ELBO's trace term, docs/method.md) per task; exactly 0 for degenerate bases.

        X (*B, N, d); ``mask`` (*B, N) marks real (1) vs padded (0) points, whose Phi rows are 0.
        """
        return torch.zeros((), dtype=DTYPE)

    def param_count(self) -> int:
        """Number of trainable scalars of the basis."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def spec(self) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError


class CosineBasis(Basis):
    """Known mountain-car basis φ(p) = −Ts·cos(ω p), E = 1, prior α ~ N(0, λ) (paper §4.1).

    ω is the paper's frequency σ of the −ELBO-vs-σ figure (renamed to keep σ² for the noise);
    λ is the prior variance.  Learnable ω and λ (λ via its log).  Kernel φ(x)λφ(x'), trace term 0.
    """

    kind = "cosine"
    degenerate = True

    def __init__(self, omega: float = 2.0, prior_var: float = 1.0, Ts: float = 0.2,
                 learn_omega: bool = True, learn_prior_var: bool = True):
        super().__init__()
        self.input_dim = 1
        self.num_features = 1
        self.Ts = float(Ts)
        self.omega = nn.Parameter(_t(omega), requires_grad=learn_omega)
        self.log_prior_var = nn.Parameter(_t(math.log(prior_var)), requires_grad=learn_prior_var)
        self.register_buffer("input_shift", torch.zeros(1, dtype=DTYPE))
        self.register_buffer("input_scale", torch.ones(1, dtype=DTYPE))

    @property
    def prior_var(self) -> Tensor:
        return self.log_prior_var.exp()

    def phi(self, X):
        u = self.normalize(X)
        return -self.Ts * torch.cos(self.omega * u[..., :1])

    def prior_gaussian(self, noise_var=None):
        return Gaussian(torch.zeros(1, dtype=DTYPE), (self.prior_var.rsqrt()).reshape(1, 1))

    def spec(self):
        return {"kind": "cosine", "omega": float(self.omega.detach()), "Ts": self.Ts}


class SoRBasis(Basis):
    """Subset of regressors φ_i(x) = k(z_i, x), k = s²·exp(−|x − x'|²/2ℓ²), prior α ~ N(0, K_ZZ⁻¹).

    Z (E, d) are the inducing inputs, ℓ the lengthscale, s² the outputscale (both positive through
    their logs).  The prior precision is K_ZZ + jitter·I (``jitter`` absolute, stored in the
    checkpoint), used only through its Cholesky factor.  Parameters live in normalized input units
    u = (x − shift)/scale: ``input_scale`` a scalar (the kernel stays isotropic in original units,
    the shipped checkpoints) or one per input dimension (docs/method.md "Scaling": inputs whose
    spreads differ 200-fold count alike); ``ard`` learns one lengthscale per input dimension.
    """

    kind = "sor"
    degenerate = False

    def __init__(self, Z, lengthscale: float = 1.0, outputscale: float = 1.0, jitter: float = 1e-8,
                 learn_inducing: bool = True, learn_kernel: bool = True,
                 input_shift=None, input_scale=1.0, ard: bool = False):
        super().__init__()
        Z = _t(Z)
        if Z.dim() == 1:
            Z = Z.unsqueeze(-1)
        self.num_features, self.input_dim = Z.shape
        self.jitter = float(jitter)
        self.ard = bool(ard)
        self.Z = nn.Parameter(Z, requires_grad=learn_inducing)
        ell = _t(math.log(lengthscale))
        self.log_lengthscale = nn.Parameter(ell.expand(self.input_dim).clone() if self.ard else ell,
                                            requires_grad=learn_kernel)
        self.log_outputscale = nn.Parameter(_t(math.log(outputscale)), requires_grad=learn_kernel)
        shift = torch.zeros(self.input_dim, dtype=DTYPE) if input_shift is None else _t(input_shift, (self.input_dim,))
        self.register_buffer("input_shift", shift)
        scale = torch.as_tensor(input_scale, dtype=DTYPE)
        self.register_buffer("input_scale", _t(float(scale)) if scale.numel() == 1 and scale.dim() == 0
                             else _t(scale, (self.input_dim,)))

    @property
    def lengthscale(self) -> Tensor:
        return self.log_lengthscale.exp()

    @property
    def outputscale(self) -> Tensor:
        return self.log_outputscale.exp()

    def _k(self, U1: Tensor, U2: Tensor) -> Tensor:
        if self.ard:
            ell = self.lengthscale
            return self.outputscale * torch.exp(-0.5 * self._sqdist(U1 / ell, U2 / ell))
        return self.outputscale * torch.exp(-0.5 * self._sqdist(U1, U2) / self.lengthscale**2)

    @staticmethod
    def _sqdist(U1: Tensor, U2: Tensor) -> Tensor:
        """‖u1 − u2‖²: by differences (small or 1-D inputs, the shipped checkpoints' floats), else by
        |u1|² − 2u1ᵀu2 + |u2|² clamped at 0 (no (N, E, d) array for large inputs)."""
        if U1.shape[-1] == 1 or U1.shape[-2] * U2.shape[-2] * U1.shape[-1] <= 4_000_000:
            return (U1.unsqueeze(-2) - U2.unsqueeze(-3)).pow(2).sum(-1)
        sq = U1.pow(2).sum(-1, keepdim=True) - 2.0 * U1 @ U2.transpose(-1, -2) + U2.pow(2).sum(-1).unsqueeze(-2)
        return sq.clamp_min(0.0)

    def kernel(self, X1, X2, noise_var=None):
        """Squared-exponential k(X1, X2) (N1, N2)."""
        return self._k(self.normalize(X1), self.normalize(X2))

    def kernel_diag(self, X, noise_var=None):
        return self.outputscale.expand(self.normalize(X).shape[:-1])

    def phi(self, X):
        return self._k(self.normalize(X), self.Z)

    def prior_gaussian(self, noise_var=None):
        E = self.num_features
        Kzz = self._k(self.Z, self.Z) + self.jitter * torch.eye(E, dtype=DTYPE)
        return Gaussian(torch.zeros(E, dtype=DTYPE), torch.linalg.cholesky(Kzz))

    def trace_gap(self, X, Phi=None, prior=None, mask=None):
        Phi = self.phi(X) if Phi is None else Phi
        prior = self.prior_gaussian() if prior is None else prior
        kd = self.kernel_diag(X)
        if mask is not None:
            kd = kd * mask
        return kd.sum(-1) - prior.quad(Phi).sum(-1)

    def spec(self):
        """Original units: Z·scale + shift, ℓ·scale (one number, or (d,) per input dimension)."""
        s = self.input_scale.detach()
        Z = self.Z.detach() * s + self.input_shift
        ell = self.lengthscale.detach() * s
        ell = float(ell) if ell.numel() == 1 else ell.expand(self.input_dim).clone()
        return {"kind": "sor", "Z": Z.clone(), "lengthscale": ell,
                "outputscale": float(self.outputscale.detach()), "jitter": self.jitter}


class NeuralBasis(Basis):
    """ALPaCA basis Φ = NN(x) (tanh MLP, linear last layer), prior α ~ N(ᾱ₀, σ²Λ₀⁻¹) per output.

    ᾱ₀ (D, E) and Λ₀ (E, E, shared by the outputs as in ALPaCA) are learnable; Λ₀ = L₀L₀ᵀ with L₀
    lower triangular, positive diagonal (its log is the parameter): E(E+1)/2 scalars.
    """

    kind = "neural"
    degenerate = True

    def __init__(self, input_dim: int, num_features: int, output_dim: int = 1, hidden=(32, 32),
                 input_shift=None, input_scale=None):
        super().__init__()
        self.input_dim = int(input_dim)
        self.num_features = int(num_features)
        self.output_dim = int(output_dim)
        sizes = [self.input_dim, *[int(h) for h in hidden], self.num_features]
        self.layers = nn.ModuleList(nn.Linear(a, b, dtype=DTYPE) for a, b in zip(sizes[:-1], sizes[1:]))
        E = self.num_features
        self.alpha0 = nn.Parameter(torch.zeros(self.output_dim, E, dtype=DTYPE))
        self.lam_logdiag = nn.Parameter(torch.zeros(E, dtype=DTYPE))
        self.register_buffer("_tril", torch.tril_indices(E, E, offset=-1))
        self.lam_offdiag = nn.Parameter(torch.zeros(self._tril.shape[1], dtype=DTYPE))
        d = self.input_dim
        self.register_buffer("input_shift", torch.zeros(d, dtype=DTYPE) if input_shift is None else _t(input_shift, (d,)))
        self.register_buffer("input_scale", torch.ones(d, dtype=DTYPE) if input_scale is None else _t(input_scale, (d,)))

    @property
    def hidden(self):
        return [layer.out_features for layer in self.layers[:-1]]

    def lam_chol(self) -> Tensor:
        """L₀ with Λ₀ = L₀L₀ᵀ."""
        E = self.num_features
        L = torch.diag_embed(self.lam_logdiag.exp())
        return L.index_put((self._tril[0], self._tril[1]), self.lam_offdiag) if E > 1 else L

    def lam(self) -> Tensor:
        L = self.lam_chol()
        return L @ L.T

    def phi(self, X):
        h = self.normalize(X)
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < len(self.layers) - 1:
                h = torch.tanh(h)
        return h

    def prior_gaussian(self, noise_var=None):
        """N(ᾱ₀_d, σ²_d Λ₀⁻¹): precision factor L₀/σ_d, shape (D, E, E)."""
        if noise_var is None:
            raise ValueError("the neural prior N(ᾱ₀, σ²Λ₀⁻¹) needs the noise variance")
        sig = torch.as_tensor(noise_var, dtype=DTYPE).reshape(-1, 1, 1).sqrt()
        return Gaussian(self.alpha0, self.lam_chol().unsqueeze(0) / sig)

    def spec(self):
        """Weights with the input normalization folded into the first layer: W₁' = W₁/s, b₁' = b₁ − W₁'m."""
        weights = [layer.weight.detach().clone() for layer in self.layers]
        biases = [layer.bias.detach().clone() for layer in self.layers]
        W1 = weights[0] / self.input_scale
        biases[0] = biases[0] - W1 @ self.input_shift
        weights[0] = W1
        return {"kind": "neural", "weights": weights, "biases": biases}


class MetaModel(nn.Module):
    """A basis plus the noise variances σ²_d (D_out,), learnable and positive through their logs."""

    def __init__(self, basis: Basis, output_dim: int = 1, noise_var=0.1, learn_noise: bool = True):
        super().__init__()
        self.basis = basis
        self.output_dim = int(output_dim)
        nv = torch.as_tensor(noise_var, dtype=DTYPE).expand(self.output_dim).clone()
        self.log_noise_var = nn.Parameter(nv.log(), requires_grad=learn_noise)

    @property
    def noise_var(self) -> Tensor:
        return self.log_noise_var.exp()

    def param_count(self) -> int:
        """Trainable scalars of basis and noise."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)


def neural_param_count(input_dim: int, num_features: int, output_dim: int, hidden) -> int:
    """Trainable scalars of ``MetaModel(NeuralBasis(...))``: MLP, ᾱ₀ (D·E), L₀ (E(E+1)/2), σ² (D)."""
    sizes = [input_dim, *hidden, num_features]
    mlp = sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))
    E = num_features
    return mlp + output_dim * E + E * (E + 1) // 2 + output_dim
