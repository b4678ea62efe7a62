"""The MPCC's prediction model (paper §4.2; Liniger et al. 2015): the plant's dynamic bicycle
(:func:`metampc_drake.models.race_car.bicycle_dynamics`, the same equations and Jacobian) with the
lateral tire forces ``F = Φ(s)ᵀα`` of learned (or Pacejka) features, vectorized over the stages,
discretized by RK4 with the sensitivities propagated through its stages (docs/mpcc.md,
"Discretization").
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from ...learning.featuremap import FeatureMap
from ...models.race_car import CarParams, bicycle_dynamics, slip_angle_jacobians

__all__ = ["FeatureBicycle"]


def _features_with_derivative(features: FeatureMap, s: np.ndarray):
    """``Φ(s)`` (B, E) and ``dΦ/ds`` (B, E) for a batch of slips ``s`` (B,) (analytic, every map)."""
    return features.batch(s), features.batch_derivative(s)


class FeatureBicycle:
    """``ẋ = f(x, u; α)`` with tire features ``front``, ``rear`` (1-D slip) and its RK4 stage over
    ``Ts`` in a number of substeps that each solve chooses (:meth:`stable_substeps`) in
    ``[min_substeps, max_substeps]`` and passes to :meth:`discrete`."""

    def __init__(self, params: CarParams, front: FeatureMap, rear: FeatureMap, Ts: float,
                 vx_min, min_substeps: int = 1, max_substeps: int = 16, backend: str = "numpy"):
        for name, fm in (("front", front), ("rear", rear)):
            if getattr(fm, "input_dim", None) != 1:
                raise ValueError(f"{name} tire features must take the 1-D slip, got input_dim="
                                 f"{getattr(fm, 'input_dim', None)}")
        self.params = params
        self.features_front, self.features_rear = front, rear
        self.Ts = float(Ts)
        self.vx_min = vx_min
        self.min_substeps = int(min_substeps)
        self.max_substeps = max(int(max_substeps), self.min_substeps)
        self.E_f, self.E_r = front.num_features, rear.num_features
        self.num_features = self.E_f + self.E_r
        self._memo_key, self._memo_value = None, None  #: last continuous(..., jacobian=True)
        #: "numpy", or "numba": the RK4 stage with ∂x⁺/∂[x, u] compiled (:mod:`.compiled`)
        self.backend = backend
        self._compiled = None
        if backend == "numba":
            from .compiled import CompiledStage
            self._compiled = CompiledStage(self)
        elif backend != "numpy":
            raise ValueError(f"unknown model backend {backend!r}; choose numpy or numba")

    def quiet(self):
        """A context for evaluating a guess that may have diverged: numpy's floating-point warnings
        silenced on the numpy backend (the compiled one raises none, and skips the cost)."""
        return contextlib.nullcontext() if self._compiled is not None else np.errstate(all="ignore")

    def clear_memo(self):
        """Forget the memo of :meth:`continuous` (the values are recomputed, the same)."""
        self._memo_key, self._memo_value = None, None

    def split_alpha(self, alpha):
        """``(α_f, α_r)`` of ``alpha`` (E,); a ValueError for the wrong size."""
        alpha = np.asarray(alpha, dtype=float).ravel()
        if alpha.shape != (self.num_features,):
            raise ValueError(f"alpha must have {self.num_features} entries, got {alpha.shape}")
        return alpha[:self.E_f], alpha[self.E_f:]

    def continuous(self, x, u, alpha, jacobian: bool = True):
        """``f(x, u)`` (6, B) of the feature model for x (6, B), u (2, B); with ``jacobian``
        also ``∂f/∂x`` (B, 6, 6), ``∂f/∂u`` (B, 6, 2), ``∂f/∂α`` (B, 6, E)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if jacobian:  # one-entry memo: stable_substeps and RK4's first stage share the points
            key = (x.shape, x.tobytes(), u.tobytes(), np.asarray(alpha, dtype=float).tobytes())
            if key == self._memo_key:
                return self._memo_value
            value = self._continuous(x, u, alpha, True)
            for a in value:
                a.flags.writeable = False
            self._memo_key, self._memo_value = key, value
            return value
        return self._continuous(x, u, alpha, False)

    def _continuous(self, x, u, alpha, jacobian):
        a_f, a_r = self.split_alpha(alpha)
        front, rear = self.features_front, self.features_rear
        if not jacobian:
            return bicycle_dynamics(x, u, lambda s_f, s_r: (front.batch(s_f) @ a_f, rear.batch(s_r) @ a_r),
                                    self.params, self.vx_min)
        Phi = []

        def lateral(s_f, s_r):  # F = Φ(s)ᵀα and dF/ds = Φ'(s)ᵀα; Φ kept for ∂f/∂α
            Pf, dPf = _features_with_derivative(front, s_f)
            Pr, dPr = _features_with_derivative(rear, s_r)
            Phi.extend((Pf, Pr))
            return Pf @ a_f, Pr @ a_r, dPf @ a_f, dPr @ a_r

        f, A, Bu, D = bicycle_dynamics(x, u, lateral, self.params, self.vx_min, jacobian=True)
        Pf, Pr = Phi
        # ∂f/∂α = ∂f/∂(F_f, F_r) ⊗ Φ; ∂v̇_y/∂F_r = 1/m is applied as a division, like f itself
        G = np.zeros((x.shape[1], 6, self.num_features))
        G[:, 3:, :self.E_f] = D[:, 3:, 0, None] * Pf[:, None, :]
        G[:, 4, self.E_f:] = Pr / self.params.m
        G[:, 5, self.E_f:] = D[:, 5, 1, None] * Pr
        return f, A, Bu, G

    def discrete(self, x, u, alpha, substeps: int, jacobian: bool = False, wrt_alpha: bool = True):
        """One stage ``x⁺ = RK4(x, u)`` over ``Ts`` (``substeps`` RK4 steps) for x (6, B),
        u (2, B).  With ``jacobian`` also ``∂x⁺/∂[x, u, α]`` (B, 6, 8 + E), or only ``∂x⁺/∂[x, u]``
        (B, 6, 8) without ``wrt_alpha`` (the same values: each column is propagated alone).  The
        ``numba`` backend compiles the states and ∂x⁺/∂[x, u] (equal to numpy's to round-off);
        ∂/∂α stays numpy's."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        substeps = int(substeps)
        if self._compiled is not None and not (jacobian and wrt_alpha):
            if jacobian:
                return self._compiled(x, u, alpha, substeps)
            return self._compiled.values(x, u, alpha, substeps)
        h = self.Ts / substeps
        if not jacobian:
            for _ in range(substeps):
                k1 = self.continuous(x, u, alpha, False)
                k2 = self.continuous(x + 0.5 * h * k1, u, alpha, False)
                k3 = self.continuous(x + 0.5 * h * k2, u, alpha, False)
                k4 = self.continuous(x + h * k3, u, alpha, False)
                x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            return x
        nb = x.shape[1]
        nz = 8 + self.num_features if wrt_alpha else 8
        S = np.zeros((nb, 6, nz))
        S[:, :, :6] = np.eye(6)

        def stage(xs, dxs):
            f, A, Bu, G = self.continuous(xs, u, alpha, True)
            dk = np.matmul(A, dxs)
            dk[:, :, 6:8] += Bu
            if wrt_alpha:
                dk[:, :, 8:] += G
            return f, dk

        for _ in range(substeps):
            k1, d1 = stage(x, S)
            k2, d2 = stage(x + 0.5 * h * k1, S + 0.5 * h * d1)
            k3, d3 = stage(x + 0.5 * h * k2, S + 0.5 * h * d2)
            k4, d4 = stage(x + h * k3, S + h * d3)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            S = S + (h / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
        return x, S

    def stable_substeps(self, X, U, alpha) -> int:
        """RK4 substeps per stage for stability along the states X (K, 6), inputs U (K, 2).

        The lateral/yaw modes of the bicycle are stiff at low speed and explicit RK4 is stable for
        |λ| h ≤ 2.78: the smallest M in [min_substeps, max_substeps] with
        ρ(∂f/∂(v_x, v_y, ω)) · Ts / M ≤ 2.5 over the given stages (1 at racing speed)."""
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        if self._compiled is not None:  # ρ in closed form: the same M unless ρ Ts / 2.5 is near an integer
            r, finite = self._compiled.substep_ratio(X.T, U.T, alpha)
            if not finite:  # a diverged guess must not raise here
                return self.max_substeps
            if np.isfinite(r) and abs(r - round(r)) > 1e-3 * max(r, 1.0):
                return min(max(math.ceil(r), self.min_substeps), self.max_substeps)
        with np.errstate(all="ignore"):
            if self._compiled is not None:
                A = self._compiled.state_jacobians(X.T, U.T, alpha)
            else:
                _, A, _, _ = self.continuous(X.T, U.T, alpha, True)
        A = A[:, 3:, 3:]
        finite = np.all(np.isfinite(A), axis=(1, 2))  # a diverged guess must not raise here
        if not finite.any():
            return self.max_substeps
        A = A[finite]
        # ρ(A_k) ≤ min(‖A_k‖_∞, ‖A_k‖_1): a stage whose bound allows min_substeps cannot raise M,
        # so only the others need their eigenvalues (the same M as from every stage's)
        absA = np.abs(A)
        bound = np.minimum(absA.sum(axis=2).max(axis=1), absA.sum(axis=1).max(axis=1))
        open_ = bound * self.Ts / 2.5 > self.min_substeps * (1.0 - 1e-9)
        if not open_.any():
            return self.min_substeps
        rho = float(np.abs(np.linalg.eigvals(A[open_])).max())
        M = math.ceil(rho * self.Ts / 2.5) if np.isfinite(rho) else self.max_substeps
        return min(max(M, self.min_substeps), self.max_substeps)

    def step(self, x, u, alpha, substeps: int) -> np.ndarray:
        """The discretized prediction model for one state (6,) and input (2,)."""
        return self.discrete(np.asarray(x, float).reshape(6, 1),
                             np.asarray(u, float).reshape(2, 1), alpha, substeps)[:, 0]

    def slip_angles(self, X, U, jacobian: bool = False):
        """The front and rear slip angles (K, 2) at states X (K, 6) and inputs U (K, 2) and, with
        ``jacobian``, their gradients over [x, u] (K, 2, 8) (:func:`~metampc_drake.models.race_car.
        slip_angle_jacobians`; compiled on the numba backend, the same floats)."""
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        if self._compiled is not None and self.vx_min is not None:
            s, J = self._compiled.slip_jacobians(X, U, float(self.vx_min))
            return (s, J) if jacobian else s
        sf, sr, Jf, Jr = slip_angle_jacobians(X.T, U.T, self.params, self.vx_min)
        s = np.stack([sf, sr], axis=1)
        return (s, np.stack([Jf, Jr], axis=1)) if jacobian else s
