"""The compiled twins of :mod:`metampc_drake.learning.blr` on the tire estimator's hot path (numba):
one exact BLR step per output (:func:`multi_info_update`, twin of
:func:`metampc_drake.learning.blr.multi_info_update` with λ = 1) on subset-of-regressors features of
a scalar input (:class:`~metampc_drake.learning.featuremap.SoRFeatures`), with the numpy code's
operations in its order (``np.dot`` for its BLAS ``phi @ phi``; numpy's float64 ``exp`` is libm's
here, as numba's), so the estimate is the same to the bit (tested); and the posterior means of the
D information states (:func:`info_to_mean`, twin of :func:`metampc_drake.learning.blr.info_to_mean`
per output), equal to LAPACK's to round-off."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def multi_info_update(info, z, y, Z, c, scale, noise_var, out):
    """``out`` = the D information states ``info`` (each ``[b, vec(Λ)]``, E + E² entries) after one
    sample per output d: ``φ_d = scale·exp(c(z_d − Z)²)``, ``Λ_d += φ_dφ_dᵀ/σ_d²``,
    ``b_d += φ_d y_d/σ_d²``.  False (``out`` meaningless) if a z or y is not finite or ``|φ|²/σ²``
    overflows: the sample is rejected, as the numpy path rejects it."""
    D, E = y.shape[0], Z.shape[0]
    n = E + E * E
    phis = np.empty((D, E))
    inv = np.empty(D)
    for d in range(D):
        if not (np.isfinite(z[d]) and np.isfinite(y[d])):
            return False
    for d in range(D):
        for i in range(E):
            t = z[d] - Z[i]
            phis[d, i] = scale * np.exp(c * (t * t))
            if not np.isfinite(phis[d, i]):
                return False
        inv_sd = 1.0 / np.sqrt(noise_var[d])
        if not np.isfinite(np.dot(phis[d], phis[d]) * inv_sd * inv_sd):
            return False
        inv[d] = inv_sd
    out[:] = info
    w = np.empty(E)
    for d in range(D):
        o = d * n
        for i in range(E):
            w[i] = phis[d, i] * inv[d]
        for i in range(E):
            for j in range(E):
                out[o + E + i * E + j] += w[i] * w[j]
        s = y[d] * inv[d]
        for i in range(E):
            out[o + i] += w[i] * s
    return True


@nb.njit(cache=True)
def info_to_mean(info, D, E, out):
    """``out[d·E:(d+1)·E]`` = the posterior mean ``Λ_d⁻¹ b_d`` of each of the D information states in
    ``info`` (:func:`metampc_drake.learning.blr.info_to_mean`): a Cholesky factor of Λ_d (its lower triangle,
    row by row) and two triangular solves, equal to LAPACK's to round-off (not to the bit).  False
    (``out`` meaningless) if a Λ_d is not positive definite or a mean is not finite: the numpy path
    then raises its error."""
    n = E + E * E
    L = np.empty((E, E))
    w = np.empty(E)
    for d in range(D):
        o = d * n
        for i in range(E):
            for j in range(i + 1):
                s = info[o + E + i * E + j]
                for k in range(j):
                    s -= L[i, k] * L[j, k]
                if i == j:
                    if not s > 0.0:
                        return False
                    L[i, i] = np.sqrt(s)
                else:
                    L[i, j] = s / L[j, j]
        for i in range(E):  # L w = b
            s = info[o + i]
            for k in range(i):
                s -= L[i, k] * w[k]
            w[i] = s / L[i, i]
        for i in range(E - 1, -1, -1):  # Lᵀ μ = w
            s = w[i]
            for k in range(i + 1, E):
                s -= L[k, i] * out[d * E + k]
            out[d * E + i] = s / L[i, i]
    for v in out:
        if not np.isfinite(v):
            return False
    return True
