"""Where a learned residual enters a user's model (paper eq. `model` in a state-space structure):

    x⁺ = F(x, u) + B_d r,      r_j = Φ(z)ᵀ α_j  (j = 1..D),      z = g(x, u)

F is the nominal model (:class:`~.dynamics.NominalDynamics`), g the map from state and input to
the features' input z (d entries), B_d (nx × D) where the D learned outputs enter the state, and
Φ the meta-learned basis shared by all outputs (α_j: output j's weights, stacked as α = [α_1, …,
α_D], the layout of the BLR estimator's ``alpha_mean``).  A measurement of the residual from a
transition (x, u, x⁺) is the least-squares r that explains it, y = B_d⁺ (x⁺ − F(x, u)) with
B_d⁺ = (B_dᵀB_d)⁻¹B_dᵀ: for the system's own model (the perfect model) y = 0 up to round-off.
"""

from __future__ import annotations

import numpy as np

from ...learning.featuremap import FeatureMap
from .compile import CompiledExpressions
from .dynamics import NominalDynamics

__all__ = ["ResidualModel"]


class ResidualModel:
    """The nominal model ``dynamics``, the feature input ``feature_input(x, u)`` (a function of
    numpy arrays whose entries may be symbolic, giving d values), ``Bd`` (nx × D) and the basis
    ``features`` (None: the structure only, e.g. to collect data before any basis exists)."""

    def __init__(self, dynamics: NominalDynamics, feature_input, Bd, features: FeatureMap | None = None):
        self.dynamics = dynamics
        self.nx, self.nu = dynamics.nx, dynamics.nu
        Bd = np.asarray(Bd, dtype=float)
        if Bd.ndim == 1:
            Bd = Bd[:, None]
        if Bd.ndim != 2 or Bd.shape[0] != self.nx or not np.isfinite(Bd).all():
            raise ValueError(f"Bd must be a finite ({self.nx}, D) matrix, got shape {Bd.shape}")
        if np.linalg.matrix_rank(Bd) < Bd.shape[1]:
            raise ValueError("Bd must have full column rank (each learned output enters the state its own way)")
        self.Bd, self.output_dim = Bd, Bd.shape[1]
        self.Bd_pinv = np.linalg.solve(Bd.T @ Bd, Bd.T)
        self._feature_input_function = feature_input
        z = self.symbolic_feature_input()
        self.input_dim = len(z)
        self._g = CompiledExpressions(z, np.concatenate([dynamics.x_vars, dynamics.u_vars]))
        self.features = None
        if features is not None:
            self.set_features(features)

    def set_features(self, features: FeatureMap) -> None:
        """Use the basis ``features`` (its input dimension must be d)."""
        if features.input_dim != self.input_dim:
            raise ValueError(f"the features take {features.input_dim} inputs, the feature input gives "
                             f"{self.input_dim}")
        self.features = features

    def with_features(self, features: FeatureMap) -> "ResidualModel":
        """A copy over the same dynamics and structure with the basis ``features``."""
        out = ResidualModel.__new__(ResidualModel)
        out.__dict__.update(self.__dict__)
        out.set_features(features)
        return out

    @property
    def num_features(self) -> int:
        """E, the features per output (0 without a basis)."""
        return 0 if self.features is None else self.features.num_features

    @property
    def alpha_size(self) -> int:
        """D·E, the size of the stacked weights α."""
        return self.output_dim * self.num_features

    def feature_inputs(self, X, U, jacobian: bool = False):
        """z_k = g(x_k, u_k) for X (N, nx), U (N, nu): (N, d), and with ``jacobian`` ∂z/∂x (N, d, nx)
        and ∂z/∂u (N, d, nu)."""
        return self._g.split(np.concatenate([np.atleast_2d(X), np.atleast_2d(U)], axis=1), self.nx, jacobian)

    def residual(self, Z, alpha, jacobian: bool = False):
        """r (N, D) at feature inputs Z (N, d) with stacked weights α (D·E), and with ``jacobian``
        ∂r/∂z (N, D, d)."""
        if self.features is None:
            raise ValueError("this residual model has no basis (set_features)")
        A = np.asarray(alpha, dtype=float).reshape(self.output_dim, self.num_features)
        Phi = self.features.batch(Z)
        if not jacobian:
            return Phi @ A.T
        return Phi @ A.T, np.einsum("je,ned->njd", A, self.features.batch_jacobian(Z))

    def predict(self, X, U, alpha=None):
        """x⁺ = F(x, u) + B_d r at N points (``alpha=None`` or no basis: the nominal model alone)."""
        Xn = self.dynamics.batch(X, U)
        if alpha is None or self.features is None:
            return Xn
        return Xn + self.residual(self.feature_inputs(X, U), alpha) @ self.Bd.T

    def measurements(self, X, U):
        """Features' inputs Z (K, d) and residual measurements Y (K, D) of a logged run: states
        x_0..x_K (K+1, nx), inputs u_0..u_{K-1} (K, nu); y_k = B_d⁺ (x_{k+1} − F(x_k, u_k))."""
        X, U = np.atleast_2d(np.asarray(X, dtype=float)), np.atleast_2d(np.asarray(U, dtype=float))
        if X.shape[0] != U.shape[0] + 1:
            raise ValueError(f"K+1 states for K inputs, got {X.shape[0]} states and {U.shape[0]} inputs")
        Z = self.feature_inputs(X[:-1], U)
        Y = (X[1:] - self.dynamics.batch(X[:-1], U)) @ self.Bd_pinv.T
        return Z, Y

    def observe(self, x_prev, u_prev, x):
        """One measurement ``(z, y)`` of the residual (the BLR estimator's ``observe``)."""
        Z, Y = self.measurements(np.vstack([x_prev, x]), np.reshape(u_prev, (1, -1)))
        return Z[0], Y[0]

    def symbolic_feature_input(self):
        """g(x, u) in the dynamics' symbolic variables (d,)."""
        with np.errstate(invalid="ignore"):  # numpy's object loops warn spuriously on Expressions
            return np.asarray(self._feature_input_function(self.dynamics.x_vars, self.dynamics.u_vars),
                              dtype=object).reshape(-1)
