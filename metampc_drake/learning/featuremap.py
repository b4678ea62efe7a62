"""Numpy-side feature maps Φ(x) ∈ R^E, used at run time (estimator and MPC).

Each map evaluates one input ``x`` (shape ``(d,)``) whose entries may be floats, pydrake
``AutoDiffXd`` or ``pydrake.symbolic.Expression``: only numpy operations that dispatch to the
element type are used (``np.exp``, ``np.cos``, ``np.tanh`` on object arrays), so this module
imports nothing from Drake.  ``batch`` is the vectorized float version for (N, d) inputs.

Notation (docs/method.md): f(x) = Φ(x)ᵀα, E = number of features.
"""

from __future__ import annotations

import numpy as np


def _as_input(x, d):
    x = np.asarray(x)
    if x.ndim == 0:
        x = x.reshape(1)
    if x.shape != (d,):
        raise ValueError(f"feature input must have shape ({d},), got {x.shape}")
    return x


class FeatureMap:
    """Base class: ``__call__(x)`` -> (E,), ``batch(X)`` -> (N, E)."""

    kind = "abstract"
    input_dim: int
    num_features: int

    def __call__(self, x):
        return self._eval(_as_input(x, self.input_dim))

    def batch(self, X):
        X = np.asarray(X, dtype=float)
        if X.ndim == 1 and self.input_dim == 1:
            X = X[:, None]
        if X.ndim != 2 or X.shape[1] != self.input_dim:
            raise ValueError(f"batch input must have shape (N, {self.input_dim}), got {X.shape}")
        return self._batch(X)

    def batch_derivative(self, x) -> np.ndarray:
        """dΦ/dx (N, E) at N scalar inputs x (1-D maps only): analytic, for numeric solvers."""
        if self.input_dim != 1:
            raise ValueError("batch_derivative is defined for 1-D inputs only")
        return self._batch_derivative(np.asarray(x, dtype=float).reshape(-1, 1))

    def batch_jacobian(self, X) -> np.ndarray:
        """∂Φ/∂x (N, E, d) at N inputs X (N, d): analytic, for an MPC's constraint Jacobians."""
        X = np.asarray(X, dtype=float)
        if X.ndim == 1 and self.input_dim == 1:
            X = X[:, None]
        if X.ndim != 2 or X.shape[1] != self.input_dim:
            raise ValueError(f"batch input must have shape (N, {self.input_dim}), got {X.shape}")
        return self._batch_jacobian(X)

    def _batch_jacobian(self, X):  # pragma: no cover - abstract
        raise NotImplementedError

    def _eval(self, x):  # pragma: no cover - abstract
        raise NotImplementedError

    def _batch(self, X):  # pragma: no cover - abstract
        raise NotImplementedError

    def _batch_derivative(self, X):  # pragma: no cover - abstract
        raise NotImplementedError


class CosineFeatures(FeatureMap):
    """Known mountain-car basis φ(p) = −Ts·cos(ω p), E = 1 (the paper's σ is ω here)."""

    kind = "cosine"

    def __init__(self, omega: float, Ts: float):
        self.omega = float(omega)
        self.Ts = float(Ts)
        self.input_dim = 1
        self.num_features = 1

    def _eval(self, x):
        return np.array([-self.Ts * np.cos(self.omega * x[0])])

    def _batch(self, X):
        return -self.Ts * np.cos(self.omega * X)

    def _batch_derivative(self, X):
        return self.Ts * self.omega * np.sin(self.omega * X)

    def _batch_jacobian(self, X):
        return self._batch_derivative(X)[:, :, None]


class SoRFeatures(FeatureMap):
    """Subset of regressors φ_i(x) = s²·exp(−½ Σ_j (x_j − z_ij)²/ℓ_j²), i = 1..E (paper §4; docs/method.md).

    ``lengthscale``: one ℓ (isotropic, ``exponent`` c = −1/(2ℓ²)) or one per input dimension
    (ℓ_j = the trained lengthscale times input j's scale: the per-dimension input scaling folded
    into the basis, docs/method.md "Scaling"); the isotropic case computes exactly as before.
    """

    kind = "sor"

    def __init__(self, Z, lengthscale, outputscale: float):
        self.Z = np.atleast_2d(np.asarray(Z, dtype=float))
        self.outputscale = float(outputscale)
        self.num_features, self.input_dim = self.Z.shape
        ell = np.asarray(lengthscale, dtype=float)
        self.ard = ell.ndim > 0 and ell.size > 1
        if self.ard:
            if ell.shape != (self.input_dim,):
                raise ValueError(f"lengthscale must be a number or have shape ({self.input_dim},), got {ell.shape}")
            self.lengthscale = ell.copy()
            self._inv = 1.0 / ell
            self._Zs = self.Z * self._inv
            self._c = -0.5
        else:
            self.lengthscale = float(ell.reshape(()))
            self._c = -0.5 / self.lengthscale**2

    @property
    def exponent(self) -> float:
        """c = −1/(2ℓ²) of φ_i(x) = s²·exp(c‖x − z_i‖²), the value the isotropic features use."""
        if self.ard:
            raise ValueError("a per-dimension lengthscale has no single exponent")
        return self._c

    def _eval(self, x):
        # sum over input dims of (x_j - z_ij)^2 (/ℓ_j^2), written elementwise so object dtypes work
        if self.ard:
            sq = sum((x[j] * self._inv[j] - self._Zs[:, j]) ** 2 for j in range(self.input_dim))
        else:
            sq = sum((x[j] - self.Z[:, j]) ** 2 for j in range(self.input_dim))
        return self.outputscale * np.exp(self._c * sq)

    def _batch(self, X):
        if self.ard:
            sq = ((X[:, None, :] * self._inv - self._Zs[None, :, :]) ** 2).sum(-1)
        else:
            sq = ((X[:, None, :] - self.Z[None, :, :]) ** 2).sum(-1)
        return self.outputscale * np.exp(self._c * sq)

    def _batch_derivative(self, X):
        diff = X - self.Z[:, 0][None, :]  # (N, E)
        c = self._c * self._inv[0] ** 2 if self.ard else self._c
        return self._batch(X) * (2.0 * c) * diff

    def _batch_jacobian(self, X):
        diff = X[:, None, :] - self.Z[None, :, :]  # (N, E, d)
        if self.ard:  # ∂/∂x_j exp(−½ Σ (x_j − z_ij)²/ℓ_j²) = −(x_j − z_ij)/ℓ_j² · φ_i
            diff = diff * self._inv**2
        return (self._batch(X) * (2.0 * self._c))[:, :, None] * diff


class LinearFeatures(FeatureMap):
    """Linear features φ(x) = [(x − shift)/scale, 1], E = d + 1: the linear-BLR baseline of
    meta-test (docs/method.md "Baselines of meta-test"); the scaling only conditions the numbers."""

    kind = "linear"

    def __init__(self, shift, scale):
        self.shift = np.asarray(shift, dtype=float).reshape(-1)
        self.scale = np.asarray(scale, dtype=float).reshape(-1)
        if self.shift.shape != self.scale.shape or not (self.scale > 0).all():
            raise ValueError("linear features need shift and positive scale of one shape (d,)")
        self.input_dim = self.shift.size
        self.num_features = self.input_dim + 1

    def _eval(self, x):
        return np.concatenate([(x - self.shift) / self.scale, np.ones(1)])

    def _batch(self, X):
        return np.hstack([(X - self.shift) / self.scale, np.ones((X.shape[0], 1))])

    def _batch_derivative(self, X):
        return np.hstack([np.full_like(X, 1.0 / self.scale[0]), np.zeros_like(X)])

    def _batch_jacobian(self, X):
        J = np.zeros((X.shape[0], self.num_features, self.input_dim))
        J[:, np.arange(self.input_dim), np.arange(self.input_dim)] = 1.0 / self.scale
        return J


class NeuralFeatures(FeatureMap):
    """tanh MLP Φ(x) = W_L tanh(… tanh(W_1 x + b_1) …) + b_L (ALPaCA's basis)."""

    kind = "neural"

    def __init__(self, weights, biases):
        self.weights = [np.asarray(W, dtype=float) for W in weights]
        self.biases = [np.asarray(b, dtype=float) for b in biases]
        if len(self.weights) != len(self.biases) or not self.weights:
            raise ValueError("neural features need as many bias vectors as weight matrices")
        self.input_dim = self.weights[0].shape[1]
        self.num_features = self.weights[-1].shape[0]

    def _eval(self, x):
        h = x
        last = len(self.weights) - 1
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            h = W @ h + b
            if i < last:
                h = np.tanh(h)
        return h

    def _batch(self, X):
        h = X
        last = len(self.weights) - 1
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ W.T + b
            if i < last:
                h = np.tanh(h)
        return h

    def _batch_derivative(self, X):
        h, dh = X, np.ones_like(X)  # forward mode: dh = dh/dx, (N, width)
        last = len(self.weights) - 1
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            h, dh = h @ W.T + b, dh @ W.T
            if i < last:
                h = np.tanh(h)
                dh = dh * (1.0 - h * h)
        return dh

    def _batch_jacobian(self, X):
        h = X  # forward mode: J = ∂h/∂x, (N, width, d)
        J = np.broadcast_to(np.eye(X.shape[1]), (X.shape[0], X.shape[1], X.shape[1]))
        last = len(self.weights) - 1
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            h, J = h @ W.T + b, W @ J
            if i < last:
                h = np.tanh(h)
                J = (1.0 - h * h)[:, :, None] * J
        return J


class FeatureModel:
    """A feature map with its online prior and noise, one row per learned output.

    ``prior_mean`` (D_out, E), ``prior_cov`` (D_out, E, E) and ``noise_var`` (D_out,) are the
    α prior and σ² of each output dimension (e.g. front and rear tire share Φ but have their own
    BLR).  ``meta`` carries the checkpoint's provenance (method, training info); read-only.
    """

    def __init__(self, features: FeatureMap, prior_mean, prior_cov, noise_var, meta=None):
        E = features.num_features
        self.features = features
        self.prior_mean = np.atleast_2d(np.asarray(prior_mean, dtype=float))
        self.prior_cov = np.asarray(prior_cov, dtype=float).reshape(-1, E, E)
        self.noise_var = np.atleast_1d(np.asarray(noise_var, dtype=float))
        D = self.prior_mean.shape[0]
        if self.prior_mean.shape != (D, E) or self.prior_cov.shape[0] != D or self.noise_var.shape != (D,):
            raise ValueError(
                f"prior/noise shapes disagree with E={E}: mean {self.prior_mean.shape}, "
                f"cov {self.prior_cov.shape}, noise {self.noise_var.shape}"
            )
        self.meta = dict(meta or {})

    @property
    def output_dim(self) -> int:
        return self.prior_mean.shape[0]

    @property
    def num_features(self) -> int:
        return self.features.num_features
