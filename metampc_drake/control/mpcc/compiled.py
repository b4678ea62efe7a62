"""The prediction model's RK4 stage with its sensitivities ∂x⁺/∂[x, u], compiled with numba
(``MpccSettings.model_backend="numba"``; ``pip install numba``; docs/mpcc.md, "Model backends").

The same equations as :func:`metampc_drake.models.race_car.bicycle_dynamics` with the lateral
forces ``F = Φ(s)ᵀα`` of subset-of-regressors, tanh-network or Pacejka features, and the same RK4
sensitivity propagation as :meth:`~.model.FeatureBicycle.discrete`, written as loops over the
stages: the numpy version is bound by its ~100 array operations per evaluation, this one by its
arithmetic.  The answers agree with numpy's to round-off (~1e-13), not to the bit.
"""

from __future__ import annotations

import functools

import numpy as np

from ...learning.featuremap import NeuralFeatures, SoRFeatures
from ...learning.pacejka import PacejkaFeatures

__all__ = ["available", "pack_features", "CompiledStage"]

SOR, NEURAL, PACEJKA = 0, 1, 2  #: feature kinds of pack_features (the kernels in :mod:`.numba_kernels` read them)
_KERNEL = None


def available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


@functools.cache
def kernels():
    """The module :mod:`.numba_kernels` (numba imported there, on first use), or None without numba."""
    if not available():
        return None
    from ...compiled import mpcc as numba_kernels
    return numba_kernels


def pack_features(fm):
    """(kind, floats, ints) of a feature map for the kernel: SoR [c, s², Z...]; Pacejka [B, C];
    tanh network [every layer's W (row-major) then b], ints [layers, then each layer's out, in]."""
    if isinstance(fm, SoRFeatures) and fm.input_dim == 1:
        return SOR, np.r_[fm.exponent, fm.outputscale, fm.Z[:, 0]].astype(float), np.zeros(1, dtype=np.int64)
    if isinstance(fm, PacejkaFeatures):
        return PACEJKA, np.array([fm.B, fm.C], dtype=float), np.zeros(1, dtype=np.int64)
    if isinstance(fm, NeuralFeatures) and fm.input_dim == 1:
        floats = np.concatenate([np.r_[W.ravel(), b] for W, b in zip(fm.weights, fm.biases)]).astype(float)
        ints = np.array([len(fm.weights)] + [d for W in fm.weights for d in W.shape], dtype=np.int64)
        return NEURAL, floats, ints
    raise ValueError(f"model_backend='numba' supports SoR, tanh-network and Pacejka features, not {type(fm).__name__}")


def _build():
    numba_kernels = kernels()
    return (numba_kernels.rk4, numba_kernels.rk4_values, numba_kernels.state_jacobians, numba_kernels.spectral_radii,
            numba_kernels.substep_ratio)


class CompiledStage:
    """``(x⁺, ∂x⁺/∂[x, u])`` of a :class:`~.model.FeatureBicycle`'s RK4 stage, compiled (the first
    call compiles, or loads numba's cache); :meth:`values` the states alone, :meth:`state_jacobians`
    the continuous ∂f/∂x that the substep choice reads; :attr:`spectral_radii` max |λ| of (n, 3, 3)
    matrices in closed form."""

    def __init__(self, model):
        global _KERNEL
        if not available():
            raise RuntimeError("model_backend='numba' needs the numba package: pip install numba")
        self.front = pack_features(model.features_front)
        self.rear = pack_features(model.features_rear)
        p = model.params
        self.P = np.array([p.m, p.Iz, p.lf, p.lr, p.Cm1, p.Cm2, p.Cr0, p.Cr2], dtype=float)
        self.model = model
        if _KERNEL is None:
            _KERNEL = _build()
        self.kernel, self.values_kernel, self.jacobians_kernel, self.spectral_radii, self._ratio = _KERNEL

    def _args(self, X, U, alpha):
        m = self.model
        a_f, a_r = m.split_alpha(alpha)
        vx_min = -np.inf if m.vx_min is None else float(m.vx_min)
        return (np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(U, dtype=float),
                *self.front, np.ascontiguousarray(a_f), *self.rear, np.ascontiguousarray(a_r), self.P, vx_min)

    def __call__(self, X, U, alpha, substeps: int):
        return self.kernel(*self._args(X, U, alpha), float(self.model.Ts), int(substeps))

    def values(self, X, U, alpha, substeps: int) -> np.ndarray:
        """x⁺ (6, n) of X (6, n), U (2, n): the states of :meth:`__call__`, to the bit."""
        return self.values_kernel(*self._args(X, U, alpha), float(self.model.Ts), int(substeps))

    def state_jacobians(self, X, U, alpha) -> np.ndarray:
        """∂f/∂x (n, 6, 6) of the continuous model at X (6, n), U (2, n)."""
        return self.jacobians_kernel(*self._args(X, U, alpha))

    def slip_jacobians(self, X, U, vx_min: float):
        """The slip angles (K, 2) and their gradients (K, 2, 8) at X (K, 6), U (K, 2)
        (:func:`metampc_drake.compiled.plant.slip_jacobians`)."""
        from ...compiled import plant
        p = self.model.params
        return plant.slip_jacobians(np.ascontiguousarray(X), np.ascontiguousarray(U), p.lf, p.lr, vx_min)

    def substep_ratio(self, X, U, alpha):
        """(max ρ(∂f/∂(v_x, v_y, ω))·Ts/2.5 over the finite stages, their number) at X (6, n), U (2, n)."""
        r, m = self._ratio(*self._args(X, U, alpha), float(self.model.Ts))
        return float(r), int(m)
