"""The MPCC's prediction model (paper §4.2; Liniger et al. 2015): the dynamic bicycle of
:mod:`metampc_drake.models.race_car` with the lateral tire forces ``F = Φ(s)ᵀα`` of learned (or
Pacejka) features, vectorized over the stages with its analytic Jacobians, discretized by RK4 with
the sensitivities propagated through its stages (docs/mpcc.md, "Discretization").
"""

from __future__ import annotations

import numpy as np

from ...features.featuremap import FeatureMap
from ...models.race_car import CarParams

__all__ = ["FeatureBicycle"]


def _features_with_derivative(features: FeatureMap, s: np.ndarray):
    """``Φ(s)`` (B, E) and ``dΦ/ds`` (B, E) for a batch of slips ``s`` (B,) (analytic, every map)."""
    return features.batch(s), features.batch_derivative(s)


class FeatureBicycle:
    """``ẋ = f(x, u; α)`` with tire features ``front``, ``rear`` (1-D slip) and its RK4 stage over
    ``Ts`` with ``substeps`` steps; ``substeps`` is chosen per solve (:meth:`stable_substeps`) in
    ``[min_substeps, max_substeps]``."""

    def __init__(self, params: CarParams, front: FeatureMap, rear: FeatureMap, Ts: float,
                 vx_min, substeps: int = 1, max_substeps: int = 16):
        for name, fm in (("front", front), ("rear", rear)):
            if getattr(fm, "input_dim", None) != 1:
                raise ValueError(f"{name} tire features must take the 1-D slip, got input_dim="
                                 f"{getattr(fm, 'input_dim', None)}")
        self.params = params
        self.features_front, self.features_rear = front, rear
        self.Ts = float(Ts)
        self.vx_min = vx_min
        self.min_substeps = self.substeps = int(substeps)
        self.max_substeps = max(int(max_substeps), self.min_substeps)
        self.E_f, self.E_r = front.num_features, rear.num_features
        self.num_features = self.E_f + self.E_r
        self._memo_key, self._memo_value = None, None  #: last continuous(..., jacobian=True)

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
        p = self.params
        a_f, a_r = self.split_alpha(alpha)
        psi, vx, vy, om = x[2], x[3], x[4], x[5]
        T, d = u[0], u[1]
        nb = x.shape[1]
        lf, lr, m, Iz = p.lf, p.lr, p.m, p.Iz
        if self.vx_min is None:
            vxs, dvxs = vx, np.ones(nb)
        else:
            vxs, dvxs = np.maximum(vx, self.vx_min), (vx > self.vx_min).astype(float)
        yf, yr = vy + om * lf, vy - om * lr
        s_f = d - np.arctan2(yf, vxs)
        s_r = -np.arctan2(yr, vxs)
        if jacobian:
            Pf, dPf = _features_with_derivative(self.features_front, s_f)
            Pr, dPr = _features_with_derivative(self.features_rear, s_r)
        else:
            Pf, Pr = self.features_front.batch(s_f), self.features_rear.batch(s_r)
        Ff, Fr = Pf @ a_f, Pr @ a_r
        Fx = (p.Cm1 - p.Cm2 * vx) * T - p.Cr0 - p.Cr2 * vx * vx
        c, s = np.cos(psi), np.sin(psi)
        cd, sd = np.cos(d), np.sin(d)
        f = np.stack([vx * c - vy * s, vx * s + vy * c, om,
                      (Fx - Ff * sd) / m + vy * om,
                      (Fr + Ff * cd) / m - vx * om,
                      (Ff * lf * cd - Fr * lr) / Iz])
        if not jacobian:
            return f
        Ffp, Frp = dPf @ a_f, dPr @ a_r
        rf, rr = 1.0 / (yf * yf + vxs * vxs), 1.0 / (yr * yr + vxs * vxs)
        sf_vx, sf_vy = yf * rf * dvxs, -vxs * rf
        sf_om = lf * sf_vy
        sr_vx, sr_vy = yr * rr * dvxs, -vxs * rr
        sr_om = -lr * sr_vy
        A = np.zeros((nb, 6, 6))
        A[:, 0, 2] = -vx * s - vy * c
        A[:, 0, 3] = c
        A[:, 0, 4] = -s
        A[:, 1, 2] = vx * c - vy * s
        A[:, 1, 3] = s
        A[:, 1, 4] = c
        A[:, 2, 5] = 1.0
        g = Ffp * sd / m
        A[:, 3, 3] = (-p.Cm2 * T - 2.0 * p.Cr2 * vx) / m - g * sf_vx
        A[:, 3, 4] = -g * sf_vy + om
        A[:, 3, 5] = -g * sf_om + vy
        h = Ffp * cd
        A[:, 4, 3] = (Frp * sr_vx + h * sf_vx) / m - om
        A[:, 4, 4] = (Frp * sr_vy + h * sf_vy) / m
        A[:, 4, 5] = (Frp * sr_om + h * sf_om) / m - vx
        A[:, 5, 3] = (lf * h * sf_vx - lr * Frp * sr_vx) / Iz
        A[:, 5, 4] = (lf * h * sf_vy - lr * Frp * sr_vy) / Iz
        A[:, 5, 5] = (lf * h * sf_om - lr * Frp * sr_om) / Iz
        Bu = np.zeros((nb, 6, 2))
        Bu[:, 3, 0] = (p.Cm1 - p.Cm2 * vx) / m
        Bu[:, 3, 1] = -(Ffp * sd + Ff * cd) / m
        dd = Ffp * cd - Ff * sd
        Bu[:, 4, 1] = dd / m
        Bu[:, 5, 1] = lf * dd / Iz
        G = np.zeros((nb, 6, self.num_features))
        G[:, 3, :self.E_f] = -(sd / m)[:, None] * Pf
        G[:, 4, :self.E_f] = (cd / m)[:, None] * Pf
        G[:, 4, self.E_f:] = Pr / m
        G[:, 5, :self.E_f] = (lf * cd / Iz)[:, None] * Pf
        G[:, 5, self.E_f:] = -(lr / Iz) * Pr
        return f, A, Bu, G

    def discrete(self, x, u, alpha, jacobian: bool = False):
        """One stage ``x⁺ = RK4(x, u)`` over ``Ts`` (``substeps`` RK4 steps) for x (6, B),
        u (2, B).  With ``jacobian`` also ``∂x⁺/∂[x, u, α]`` (B, 6, 8 + E)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        h = self.Ts / self.substeps
        if not jacobian:
            for _ in range(self.substeps):
                k1 = self.continuous(x, u, alpha, False)
                k2 = self.continuous(x + 0.5 * h * k1, u, alpha, False)
                k3 = self.continuous(x + 0.5 * h * k2, u, alpha, False)
                k4 = self.continuous(x + h * k3, u, alpha, False)
                x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            return x
        nb = x.shape[1]
        nz = 8 + self.num_features
        S = np.zeros((nb, 6, nz))
        S[:, :, :6] = np.eye(6)

        def stage(xs, dxs):
            f, A, Bu, G = self.continuous(xs, u, alpha, True)
            dk = np.matmul(A, dxs)
            dk[:, :, 6:8] += Bu
            dk[:, :, 8:] += G
            return f, dk

        for _ in range(self.substeps):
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
        with np.errstate(all="ignore"):
            _, A, _, _ = self.continuous(X.T, U.T, alpha, True)
        A = A[:, 3:, 3:]
        finite = np.all(np.isfinite(A), axis=(1, 2))  # a diverged guess must not raise here
        rho = float(np.abs(np.linalg.eigvals(A[finite])).max()) if finite.any() else np.inf
        M = int(np.ceil(rho * self.Ts / 2.5)) if np.isfinite(rho) else self.max_substeps
        return int(np.clip(M, self.min_substeps, self.max_substeps))

    def step(self, x, u, alpha) -> np.ndarray:
        """The discretized prediction model for one state (6,) and input (2,)."""
        return self.discrete(np.asarray(x, float).reshape(6, 1),
                             np.asarray(u, float).reshape(2, 1), alpha)[:, 0]
