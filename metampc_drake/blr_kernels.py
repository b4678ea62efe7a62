"""The numba twin of the tire estimator's hot path (wherever numba is installed): one exact BLR
step per output (:func:`metampc_drake.blr.info_update`, λ = 1) on subset-of-regressors features
of a scalar input (:class:`~metampc_drake.features.featuremap.SoRFeatures`), with the numpy
code's operations in its order (``np.dot`` for its BLAS ``phi @ phi``; numpy's float64 ``exp`` is
libm's here, as numba's), so the estimate is the same to the bit (tested)."""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True)
def sor_info_update(info, z, y, Z, c, scale, noise_var, out):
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
