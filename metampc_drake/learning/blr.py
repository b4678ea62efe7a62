"""Numpy online Bayesian linear regression for meta-test adaptation (paper Algorithm 1; docs/method.md).

Model: ``y = φᵀα + w``, ``w ~ N(0, σ²)``, prior ``α ~ N(μ_p, Σ_p)``, ``φ ∈ R^E``.

* :func:`batch_posterior` — the task posterior
  ``Σ_m = (Σ_p⁻¹ + ΦᵀΦ/σ²)⁻¹``, ``μ_m = Σ_m(Σ_p⁻¹μ_p + Φᵀy/σ²)``.
* :class:`RecursiveBLR` — the same posterior, one sample at a time, in information form
  ``Λ = Λ_p + Σ φφᵀ/σ²``, ``b = Λ_p μ_p + Σ φ y/σ²`` (``Σ_m = Λ⁻¹``, ``μ_m = Λ⁻¹ b``),
  with optional exponential forgetting of the data part.  The pure functions
  :func:`info_update` / :func:`info_to_moments` carry the same math on a flat state vector
  ``[b (E), Λ (E·E, row-major)]`` so that a Drake LeafSystem can keep it as discrete state.
* :class:`MultiOutputBLR` — D outputs over one Φ (one weight vector and σ² each), stepped by
  :func:`multi_info_update` (the Drake estimator's update; :func:`~metampc_drake.learning.replay.replay`
  runs it over logged tasks).
* :class:`SequentialMeanBLR` — the paper's sequential mean (SGD) update, with the sign of
  the regularizer corrected (see the class docstring).

No Drake, no torch.  Inputs that are not finite are rejected with ``ValueError``; the caller
decides whether to count and skip them (a rejected sample leaves the state untouched).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.linalg.lapack import dpotrs

__all__ = [
    "batch_posterior",
    "state_size",
    "pack_info",
    "unpack_info",
    "prior_info_vector",
    "info_update",
    "info_to_moments",
    "info_to_mean",
    "normalized_innovation",
    "RecursiveBLR",
    "SequentialMeanBLR",
    "sequential_mean_update",
    "multi_info_update",
    "MultiOutputBLR",
]


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------

def _as_scalar(y, name="y") -> float:
    """Convert a Python/numpy scalar or a size-1 array to float, or raise ValueError."""
    if type(y) is not float:
        a = np.asarray(y)
        if a.size != 1:
            raise ValueError(f"{name} must be a scalar, got shape {a.shape}")
        y = float(a.reshape(()))
    if not math.isfinite(y):
        raise ValueError(f"{name} is not finite ({y!r})")
    return y


def _as_phi(phi, E: int) -> np.ndarray:
    phi = np.asarray(phi, dtype=float)
    if phi.shape != (E,):
        if phi.size == E:
            phi = phi.reshape(E)
        else:
            raise ValueError(f"phi must have shape ({E},), got {phi.shape}")
    return phi


def _phi_problem(phi: np.ndarray) -> str:
    """Describe why phi was rejected (slow path, only called on error)."""
    bad = ~np.isfinite(phi)
    if bad.any():
        idx = np.flatnonzero(bad)
        return f"phi is not finite at index {idx.tolist()} (values {phi[idx].tolist()})"
    return f"phi is too large: |phi|²/σ² overflows (max |phi_i| = {np.max(np.abs(phi)):.3g})"


def _check_noise_var(noise_var) -> float:
    noise_var = _as_scalar(noise_var, "noise_var")
    if not noise_var > 0.0:
        raise ValueError(f"noise_var must be > 0, got {noise_var!r}")
    return noise_var


def _check_forgetting(forgetting) -> float:
    forgetting = _as_scalar(forgetting, "forgetting")
    if not (0.0 < forgetting <= 1.0):
        raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
    return forgetting


def _check_mean(prior_mean) -> np.ndarray:
    m = np.array(prior_mean, dtype=float).reshape(-1)
    if m.size == 0:
        raise ValueError("prior_mean must have at least one entry")
    if not np.isfinite(m).all():
        raise ValueError("prior_mean is not finite")
    return m


def _check_spd(S, E: int, name: str):
    """Validate a symmetric positive definite (E, E) matrix; return (S_sym, lower Cholesky)."""
    S = np.array(S, dtype=float)
    if S.ndim == 0 and E == 1:
        S = S.reshape(1, 1)
    if S.shape != (E, E):
        raise ValueError(f"{name} must have shape ({E}, {E}), got {S.shape}")
    if not np.isfinite(S).all():
        raise ValueError(f"{name} is not finite")
    scale = max(np.max(np.abs(S)), np.finfo(float).tiny)
    if np.max(np.abs(S - S.T)) > 1e-10 * scale:
        raise ValueError(f"{name} is not symmetric")
    S = 0.5 * (S + S.T)
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name} is not positive definite") from None
    return S, L


def _inv_from_chol(L: np.ndarray) -> np.ndarray:
    """(L Lᵀ)⁻¹ = L⁻ᵀL⁻¹ by a triangular solve; exactly symmetric, PSD by construction."""
    Linv = solve_triangular(L, np.eye(L.shape[0]), lower=True, check_finite=False)
    return Linv.T @ Linv


# --------------------------------------------------------------------------------------------
# batch posterior
# --------------------------------------------------------------------------------------------

def batch_posterior(prior_mean, prior_cov, noise_var, Phi, y):
    """Task posterior (paper eq. model_qm) from N samples at once.

    ``Σ_m = (Σ_p⁻¹ + ΦᵀΦ/σ²)⁻¹``, ``μ_m = Σ_m(Σ_p⁻¹μ_p + Φᵀy/σ²)``.

    Computed without inverting Σ_p: with ``Σ_p = L Lᵀ`` and the whitened weights
    ``α = μ_p + L β`` (``β ~ N(0, I)``), ``Φ̃ = Φ L``,
    ``Σ_m = L A⁻¹ Lᵀ`` and ``μ_m = μ_p + L A⁻¹ Φ̃ᵀ(y − Φμ_p)/σ²`` with
    ``A = I + Φ̃ᵀΦ̃/σ²`` (≥ I, so its Cholesky solve is well conditioned).  Algebraically
    identical to the equation above.

    Parameters: prior_mean (E,), prior_cov (E, E) SPD, noise_var σ² > 0, Phi (N, E), y (N,).
    N = 0 returns the prior.  Returns ``(mean (E,), cov (E, E))``.
    """
    mu_p = _check_mean(prior_mean)
    E = mu_p.size
    _, L = _check_spd(prior_cov, E, "prior_cov")
    s2 = _check_noise_var(noise_var)
    Phi = np.asarray(Phi, dtype=float)
    if Phi.ndim == 1 and E == 1:
        Phi = Phi[:, None]
    if Phi.ndim != 2 or Phi.shape[1] != E:
        raise ValueError(f"Phi must have shape (N, {E}), got {Phi.shape}")
    y = np.asarray(y, dtype=float).reshape(-1)
    if y.shape[0] != Phi.shape[0]:
        raise ValueError(f"y must have {Phi.shape[0]} entries, got {y.shape[0]}")
    if not np.isfinite(Phi).all():
        raise ValueError("Phi is not finite")
    if not np.isfinite(y).all():
        raise ValueError("y is not finite")

    Pt = Phi @ L                                   # Φ̃ = Φ L
    A = np.eye(E) + (Pt.T @ Pt) / s2               # whitened posterior precision
    A = 0.5 * (A + A.T)
    c = cho_factor(A, lower=True, check_finite=False)
    r = y - Phi @ mu_p
    beta = cho_solve(c, Pt.T @ r / s2, check_finite=False)
    mean = mu_p + L @ beta
    # Σ_m = L A⁻¹ Lᵀ = (L R⁻ᵀ)(L R⁻ᵀ)ᵀ with A = R Rᵀ: symmetric PSD by construction
    M = solve_triangular(c[0], L.T, lower=True, check_finite=False)   # R⁻¹ Lᵀ
    cov = M.T @ M
    return mean, cov


# --------------------------------------------------------------------------------------------
# information-form state vector  [b (E), Λ (E·E row-major)]
# --------------------------------------------------------------------------------------------

def state_size(E: int) -> int:
    """Length of the flat information state ``[b, vec(Λ)]``: E + E²."""
    return E + E * E


def _features_of_state(n: int) -> int:
    """E of a flat information state of ``n = E + E²`` entries, or ValueError."""
    E = int(round((math.sqrt(1 + 4 * n) - 1) / 2))
    if state_size(E) != n:
        raise ValueError(f"state vector length {n} is not E + E² for any E")
    return E


def pack_info(b, Lam) -> np.ndarray:
    """Pack information vector b (E,) and precision Λ (E, E) into one flat float vector."""
    b = np.asarray(b, dtype=float).reshape(-1)
    E = b.size
    Lam = np.asarray(Lam, dtype=float)
    if Lam.shape != (E, E):
        raise ValueError(f"precision must have shape ({E}, {E}), got {Lam.shape}")
    out = np.empty(state_size(E))
    out[:E] = b
    out[E:] = Lam.reshape(-1)
    return out


def unpack_info(state_vec, E: int):
    """Views ``(b (E,), Λ (E, E))`` into a flat state vector (no copy if it is a float array)."""
    v = np.asarray(state_vec, dtype=float).reshape(-1)
    if v.size != state_size(E):
        raise ValueError(f"state vector must have {state_size(E)} entries for E={E}, got {v.size}")
    return v[:E], v[E:].reshape(E, E)


def prior_info_vector(prior_mean, prior_cov=None, *, prior_precision=None) -> np.ndarray:
    """Packed prior information ``[Λ_p μ_p, Λ_p]`` with ``Λ_p = Σ_p⁻¹`` (Cholesky solve).

    Pass ``prior_precision`` instead of ``prior_cov`` when the precision is the well-known
    matrix (e.g. the SoR prior ``Σ_p = K_ZZ⁻¹`` has ``Λ_p = K_ZZ``); this avoids inverting.
    """
    mu_p = _check_mean(prior_mean)
    E = mu_p.size
    if prior_precision is not None:
        Lam_p, _ = _check_spd(prior_precision, E, "prior_precision")
    elif prior_cov is not None:
        _, L = _check_spd(prior_cov, E, "prior_cov")
        Lam_p = _inv_from_chol(L)
    else:
        raise ValueError("give prior_cov or prior_precision")
    return pack_info(Lam_p @ mu_p, Lam_p)


def _rank_one_inplace(b, Lam, phi, y, inv_sd, lam, prior_b_c, prior_L_c, wbuf, Mbuf):
    """In-place information update (no validation, no allocation beyond scalars).

    ``Λ ← λΛ + (1−λ)Λ_p + wwᵀ``, ``b ← λb + (1−λ)b_p + w·(y/σ)`` with ``w = φ/σ``, i.e.
    ``Λ ← λ(Λ − Λ_p) + Λ_p + φφᵀ/σ²`` (same for b).  ``prior_b_c = (1−λ)b_p`` and
    ``prior_L_c = (1−λ)Λ_p`` are precomputed; skipped when λ = 1 (exact BLR).
    Using the outer product of w = φ/σ with itself keeps Λ bitwise symmetric.
    """
    np.multiply(phi, inv_sd, out=wbuf)
    np.multiply.outer(wbuf, wbuf, out=Mbuf)
    if lam != 1.0:
        Lam *= lam
        Lam += prior_L_c
        b *= lam
        b += prior_b_c
    Lam += Mbuf
    wbuf *= y * inv_sd
    b += wbuf


def info_update(state_vec, phi, y, noise_var, forgetting=1.0, prior_info=None):
    """Pure recursive BLR step on the flat information state; returns a new vector.

    ``Λ ← λ(Λ − Λ_p) + Λ_p + φφᵀ/σ²``, ``b ← λ(b − b_p) + b_p + φy/σ²``
    (λ = 1: exact BLR, ``Λ = Λ_p + Σφφᵀ/σ²``, ``b = Λ_pμ_p + Σφy/σ²``).

    ``prior_info`` is the packed prior ``[Λ_pμ_p, Λ_p]`` (:func:`prior_info_vector`), needed
    only when ``forgetting < 1``.  Raises ValueError on non-finite phi or y.
    """
    v = np.array(state_vec, dtype=float).reshape(-1)        # copy: the input is not mutated
    E = _features_of_state(v.size)
    lam = _check_forgetting(forgetting)
    s2 = _check_noise_var(noise_var)
    phi = _as_phi(phi, E)
    y = _as_scalar(y)
    inv_sd = 1.0 / math.sqrt(s2)
    if not math.isfinite(float(phi @ phi) * inv_sd * inv_sd):
        raise ValueError(_phi_problem(phi))
    pb_c = pL_c = None
    if lam != 1.0:
        if prior_info is None:
            raise ValueError("prior_info is required when forgetting < 1")
        pb, pL = unpack_info(prior_info, E)
        pb_c, pL_c = (1.0 - lam) * pb, (1.0 - lam) * pL
    b, Lam = v[:E], v[E:].reshape(E, E)
    _rank_one_inplace(b, Lam, phi, y, inv_sd, lam, pb_c, pL_c, np.empty(E), np.empty((E, E)))
    return v


def _chol_lower(Lam: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.cholesky(Lam)
    except np.linalg.LinAlgError:
        raise ValueError("information matrix Λ is not positive definite "
                         "(state corrupted or numerically degenerate)") from None


def info_to_moments(state_vec, E: int):
    """Posterior moments from the information state: ``Σ_m = Λ⁻¹``, ``μ_m = Λ⁻¹ b``.

    Cholesky ``Λ = L Lᵀ``; ``μ = cho_solve``, ``Σ = L⁻ᵀL⁻¹`` (symmetric PSD by construction).
    Returns ``(mean (E,), cov (E, E))``.
    """
    b, Lam = unpack_info(state_vec, E)
    L = _chol_lower(Lam)
    mean = cho_solve((L, True), b, check_finite=False)
    return mean, _inv_from_chol(L)


def info_to_mean(state_vec, E: int) -> np.ndarray:
    """The posterior mean ``μ_m = Λ⁻¹ b`` alone (the mean of :func:`info_to_moments`, to the bit:
    LAPACK's ``potrs``, which ``cho_solve`` calls, without its wrapper's overhead)."""
    b, Lam = unpack_info(state_vec, E)
    mean, info = dpotrs(_chol_lower(Lam), b, lower=1)
    if info != 0:
        raise ValueError(f"potrs failed (info {info})")
    return mean


def normalized_innovation(state_vec, phi, y, noise_var) -> float:
    """Squared innovation of a new sample ``(φ, y)`` before it is assimilated, normalized by its
    predictive variance: ``ν² = (y − φᵀμ)² / (σ² + φᵀΣφ)`` (μ, Σ: the posterior of ``state_vec``).

    Under the BLR's own model ν² is χ²₁, independent of the earlier samples' (the prediction-error
    decomposition of the marginal likelihood); :mod:`metampc_drake.learning.change_test` sums it over a
    window.  One Cholesky of Λ: ``φᵀΣφ = |L⁻¹φ|²``, ``φᵀμ = (L⁻¹φ)ᵀ(L⁻¹b)``.
    """
    v = np.asarray(state_vec, dtype=float).reshape(-1)
    E = _features_of_state(v.size)
    s2 = _check_noise_var(noise_var)
    phi = _as_phi(phi, E)
    y = _as_scalar(y)
    b, Lam = unpack_info(v, E)
    L = _chol_lower(Lam)
    w = solve_triangular(L, phi, lower=True, check_finite=False)
    r = y - float(w @ solve_triangular(L, b, lower=True, check_finite=False))
    return r * r / (s2 + float(w @ w))


# --------------------------------------------------------------------------------------------
# classes
# --------------------------------------------------------------------------------------------

class RecursiveBLR:
    """Exact recursive BLR in information form, with optional exponential forgetting.

    State: precision ``Λ = Λ_p + Σ φφᵀ/σ²`` and information vector ``b = Λ_pμ_p + Σ φy/σ²``;
    the posterior (paper eq. model_qm) is ``Σ_m = Λ⁻¹``, ``μ_m = Λ⁻¹ b``.

    With forgetting λ ∈ (0, 1] only the DATA part decays:
    ``Λ ← λ(Λ − Λ_p) + Λ_p + φφᵀ/σ²`` (same for b), so ``Λ ⪰ Λ_p`` and ``Σ_m ⪯ Σ_p`` always;
    after n updates this is the batch posterior with sample i weighted by ``λ^(n−i)``.
    λ = 1 is exact BLR.

    ``update`` is an O(E²) in-place rank-one add; ``mean``/``cov`` are computed on demand by
    Cholesky and cached until the next update.  ``state_vector()`` packs ``[b, vec(Λ)]``
    (see :func:`info_update` / :func:`info_to_moments`, which share the math).

    ``prior_cov`` may be None if ``prior_precision`` (= Σ_p⁻¹) is given instead.
    """

    def __init__(self, prior_mean, prior_cov, noise_var, forgetting=1.0, *,
                 prior_precision=None):
        mu_p = _check_mean(prior_mean)
        E = mu_p.size
        self.E = E
        self.noise_var = _check_noise_var(noise_var)
        self.forgetting = _check_forgetting(forgetting)
        self.prior_mean = mu_p
        self._prior_info = prior_info_vector(mu_p, prior_cov, prior_precision=prior_precision)
        if prior_cov is not None:
            self.prior_cov, _ = _check_spd(prior_cov, E, "prior_cov")
        else:
            _, Lp = _check_spd(prior_precision, E, "prior_precision")
            self.prior_cov = _inv_from_chol(Lp)
        pb, pL = unpack_info(self._prior_info, E)
        self.prior_precision = pL
        lam = self.forgetting
        self._pb_c = (1.0 - lam) * pb
        self._pL_c = (1.0 - lam) * pL
        self._inv_sd = 1.0 / math.sqrt(self.noise_var)
        self._inv_var = self._inv_sd * self._inv_sd
        self._state = np.empty(state_size(E))
        self._b = self._state[:E]
        self._Lam = self._state[E:].reshape(E, E)
        self._wbuf = np.empty(E)
        self._Mbuf = np.empty((E, E))
        self.reset()

    # -- state ----------------------------------------------------------------------------
    def reset(self):
        """Back to the prior (Λ = Λ_p, b = Λ_pμ_p)."""
        self._state[:] = self._prior_info
        self.num_updates = 0
        self._moments = None

    def prior_info(self) -> np.ndarray:
        """Packed prior information ``[Λ_pμ_p, vec(Λ_p)]`` (copy), the ``prior_info`` of
        :func:`info_update`."""
        return self._prior_info.copy()

    def state_vector(self) -> np.ndarray:
        """Flat copy of ``[b (E), vec(Λ) (E², row-major)]``."""
        return self._state.copy()

    def set_state(self, state_vec):
        """Load a flat ``[b, vec(Λ)]`` vector (validated: length, finite, symmetric Λ)."""
        b, Lam = unpack_info(state_vec, self.E)
        if not (np.isfinite(b).all() and np.isfinite(Lam).all()):
            raise ValueError("state vector is not finite")
        scale = max(np.max(np.abs(Lam)), np.finfo(float).tiny)
        if np.max(np.abs(Lam - Lam.T)) > 1e-10 * scale:
            raise ValueError("precision in state vector is not symmetric")
        self._b[:] = b
        self._Lam[:] = Lam
        self._moments = None

    @classmethod
    def from_state_vector(cls, state_vec, prior_mean, prior_cov, noise_var, forgetting=1.0, *,
                          prior_precision=None):
        """Construct with the given prior and load ``state_vec``."""
        obj = cls(prior_mean, prior_cov, noise_var, forgetting, prior_precision=prior_precision)
        obj.set_state(state_vec)
        return obj

    @property
    def information_vector(self) -> np.ndarray:
        return self._b.copy()

    @property
    def precision(self) -> np.ndarray:
        return self._Lam.copy()

    # -- update ---------------------------------------------------------------------------
    def update(self, phi, y):
        """One sample: ``Λ += φφᵀ/σ²``, ``b += φy/σ²`` (after forgetting, if λ < 1).

        O(E²), in place.  Raises ValueError (state untouched) if phi or y is not finite.
        """
        E = self.E
        if type(phi) is not np.ndarray or phi.dtype != np.float64 or phi.shape != (E,):
            phi = _as_phi(phi, E)
        if type(y) is not float or not math.isfinite(y):
            y = _as_scalar(y)
        if not math.isfinite(float(phi.dot(phi)) * self._inv_var):
            raise ValueError(_phi_problem(phi))
        _rank_one_inplace(self._b, self._Lam, phi, y, self._inv_sd, self.forgetting,
                          self._pb_c, self._pL_c, self._wbuf, self._Mbuf)
        self.num_updates += 1
        self._moments = None

    def update_batch(self, Phi, y):
        """Sequential :meth:`update` over rows (order matters only if forgetting < 1)."""
        Phi = np.asarray(Phi, dtype=float).reshape(-1, self.E)
        y = np.asarray(y, dtype=float).reshape(-1)
        if y.size != Phi.shape[0]:
            raise ValueError(f"y must have {Phi.shape[0]} entries, got {y.size}")
        for i in range(Phi.shape[0]):
            self.update(Phi[i], float(y[i]))

    # -- moments --------------------------------------------------------------------------
    def _compute(self):
        if self._moments is None:
            L = _chol_lower(self._Lam)
            mean = cho_solve((L, True), self._b, check_finite=False)
            self._moments = (mean, _inv_from_chol(L))
        return self._moments

    @property
    def mean(self) -> np.ndarray:
        """Posterior mean ``μ_m = Λ⁻¹ b`` (cached until the next update; do not mutate)."""
        return self._compute()[0]

    @property
    def cov(self) -> np.ndarray:
        """Posterior covariance ``Σ_m = Λ⁻¹`` (cached until the next update; do not mutate)."""
        return self._compute()[1]

    def predict(self, phi):
        """Latent f = φᵀα: ``(φᵀμ_m, φᵀΣ_mφ)``; phi (E,) -> floats, (N, E) -> arrays (N,)."""
        return _predict(self.mean, self.cov, phi, self.E)

    def predict_y(self, phi):
        """Observation y = f + w: ``(φᵀμ_m, φᵀΣ_mφ + σ²)``."""
        m, v = self.predict(phi)
        return m, v + self.noise_var


def _predict(mean, cov, phi, E):
    phi = np.asarray(phi, dtype=float)
    if phi.ndim == 2 and phi.shape[1] == E:
        return phi @ mean, np.einsum("ni,ij,nj->n", phi, cov, phi)
    phi = _as_phi(phi, E)
    return float(phi @ mean), float(phi @ cov @ phi)


def sequential_mean_update(mean, phi, y, eta=0.0005, sigma_w=0.02):
    """Pure form of :meth:`SequentialMeanBLR.update`; returns a new vector.

    ``μ ← μ + η((y − μᵀφ)φ − σ_w²μ)`` (MINUS sign, see :class:`SequentialMeanBLR`), evaluated
    in the same order as the class (``μ(1 − ησ_w²) + (ηr)φ``), so the two agree bit for bit.
    Raises ValueError on non-finite phi, y or residual, or a non-finite result.
    """
    mu = np.array(mean, dtype=float).reshape(-1)        # copy: the input is not mutated
    E = mu.size
    phi = _as_phi(phi, E)
    y = _as_scalar(y)
    eta = _as_scalar(eta, "eta")
    sigma_w = _as_scalar(sigma_w, "sigma_w")
    r = y - float(mu.dot(phi))
    if not math.isfinite(r):
        raise ValueError(_phi_problem(phi))
    step = phi * (eta * r)
    mu *= 1.0 - eta * sigma_w ** 2
    mu += step
    if not np.isfinite(mu).all():
        raise ValueError("sequential mean update overflowed")
    return mu


class SequentialMeanBLR:
    """The paper's sequential mean update (SGD on a ridge objective), paper eq. sequential_update.

    The paper prints ``μ ← μ + η((y − μᵀφ)φ + σ²μ)``.  As a gradient step on the per-sample
    ridge objective ``½(y − μᵀφ)² + ½σ_w²|μ|²`` (its footnote) the regularizer enters with a
    MINUS sign, which is what is implemented here::

        μ ← μ + η((y − μᵀφ)φ − σ_w²μ)

    (with the printed plus sign the update would push μ away from zero and diverge).
    The regularizer shrinks toward 0, not toward the prior mean, as in the paper.
    Defaults η = 0.0005, σ_w = 0.02 (paper).

    Only the mean is adapted: ``cov`` is the prior covariance, NOT updated (zeros if no
    ``prior_cov`` was given); ``predict`` uses it, ``predict_y`` adds ``noise_var``.
    """

    def __init__(self, prior_mean, eta=0.0005, sigma_w=0.02, *, prior_cov=None, noise_var=0.0):
        self.prior_mean = _check_mean(prior_mean)
        E = self.E = self.prior_mean.size
        self.eta = _as_scalar(eta, "eta")
        if not self.eta > 0.0:
            raise ValueError(f"eta must be > 0, got {self.eta!r}")
        self.sigma_w = _as_scalar(sigma_w, "sigma_w")
        self.noise_var = _as_scalar(noise_var, "noise_var")
        if self.noise_var < 0.0:
            raise ValueError(f"noise_var must be >= 0, got {self.noise_var!r}")
        if prior_cov is None:
            self.prior_cov = np.zeros((E, E))
        else:
            self.prior_cov, _ = _check_spd(prior_cov, E, "prior_cov")
        self._shrink = 1.0 - self.eta * self.sigma_w ** 2
        self._mu = np.empty(E)
        self._buf = np.empty(E)
        self.reset()

    def reset(self):
        """Back to the prior mean."""
        self._mu[:] = self.prior_mean
        self.num_updates = 0

    def update(self, phi, y):
        """``μ ← μ + η((y − μᵀφ)φ − σ_w²μ)`` (minus sign, see class docstring)."""
        E = self.E
        if type(phi) is not np.ndarray or phi.dtype != np.float64 or phi.shape != (E,):
            phi = _as_phi(phi, E)
        if type(y) is not float or not math.isfinite(y):
            y = _as_scalar(y)
        r = y - float(self._mu.dot(phi))
        if not math.isfinite(r):
            raise ValueError(_phi_problem(phi))
        np.multiply(phi, self.eta * r, out=self._buf)
        self._mu *= self._shrink
        self._mu += self._buf
        self.num_updates += 1

    @property
    def mean(self) -> np.ndarray:
        return self._mu.copy()

    @property
    def cov(self) -> np.ndarray:
        """The prior covariance (not updated by this estimator)."""
        return self.prior_cov

    def predict(self, phi):
        """``(φᵀμ, φᵀΣ_pφ)`` — the variance uses the (un-updated) prior covariance."""
        return _predict(self._mu, self.prior_cov, phi, self.E)

    def predict_y(self, phi):
        m, v = self.predict(phi)
        return m, v + self.noise_var


# --------------------------------------------------------------------------------------------
# several outputs over one feature map, and the predict-then-update replay
# --------------------------------------------------------------------------------------------

def multi_info_update(state_vec, phis, y, noise_var, forgetting=1.0, prior_infos=None):
    """One sample of D outputs: :func:`info_update` of each output's ``[b_d, vec(Λ_d)]`` block.

    ``state_vec`` concatenates the D blocks (D·(E + E²)); ``phis`` (D, E) holds output d's
    features in row d (a shared Φ(x) repeated); ``y`` (D,); ``noise_var`` (D,); ``prior_infos``
    the D packed priors (needed when ``forgetting < 1``). Returns a new vector; raises ValueError
    (nothing changed) if any output's sample is not finite. This is the update the Drake
    :class:`~metampc_drake.systems.blr_estimator.BlrEstimator` runs.
    """
    v = np.asarray(state_vec, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    D = y.size
    nv = np.asarray(noise_var, dtype=float).reshape(-1)
    if nv.size != D or v.size % D:
        raise ValueError(f"state of {v.size} entries, {nv.size} noise variances and {D} outputs disagree")
    n = v.size // D
    if len(phis) != D:
        raise ValueError(f"phis must have one row per output ({D}), got {len(phis)}")
    parts = [info_update(v[d * n:(d + 1) * n], phis[d], y[d], nv[d], forgetting,
                         None if prior_infos is None else prior_infos[d]) for d in range(D)]
    return np.concatenate(parts)


class MultiOutputBLR:
    """D exact recursive BLRs over one feature map Φ (paper eq. model_qm per output): output d has
    its own weights α_d ~ N(μ_p,d, Σ_p,d) and noise σ²_d, and every sample updates all D.

    The state is the concatenation of the D information blocks ``[b_d, vec(Λ_d)]`` that
    :func:`multi_info_update` (the Drake estimator's update) steps; ``update`` runs exactly that
    math in place. ``prior_mean`` (D, E), ``prior_cov`` (D, E, E), ``noise_var`` (D,).
    :meth:`from_model` takes a :class:`~metampc_drake.learning.featuremap.FeatureModel`.
    """

    def __init__(self, prior_mean, prior_cov, noise_var, forgetting=1.0):
        mean = np.atleast_2d(np.asarray(prior_mean, dtype=float))
        D, E = mean.shape
        cov = np.asarray(prior_cov, dtype=float).reshape(D, E, E)
        nv = np.asarray(noise_var, dtype=float).reshape(-1)
        if nv.size != D:
            raise ValueError(f"noise_var must have {D} entries, got {nv.size}")
        self.D, self.E = D, E
        self.outputs = [RecursiveBLR(mean[d], cov[d], nv[d], forgetting) for d in range(D)]
        self.noise_var = np.array([b.noise_var for b in self.outputs])
        self.forgetting = self.outputs[0].forgetting

    @classmethod
    def from_model(cls, model, forgetting=1.0) -> "MultiOutputBLR":
        """The estimator of a FeatureModel's online prior and noise."""
        return cls(model.prior_mean, model.prior_cov, model.noise_var, forgetting)

    def reset(self):
        for b in self.outputs:
            b.reset()

    @property
    def num_updates(self) -> int:
        return self.outputs[0].num_updates

    def prior_infos(self) -> list:
        return [b.prior_info() for b in self.outputs]

    def state_vector(self) -> np.ndarray:
        """``[b_0, vec(Λ_0), ..., b_{D-1}, vec(Λ_{D-1})]`` (copy), :func:`multi_info_update`'s state."""
        return np.concatenate([b.state_vector() for b in self.outputs])

    def set_state(self, state_vec):
        v = np.asarray(state_vec, dtype=float).reshape(-1)
        n = state_size(self.E)
        if v.size != self.D * n:
            raise ValueError(f"state vector must have {self.D * n} entries, got {v.size}")
        for d, b in enumerate(self.outputs):
            b.set_state(v[d * n:(d + 1) * n])

    def _rows(self, phi):
        phi = np.asarray(phi, dtype=float)
        if phi.shape == (self.D, self.E):
            return phi
        return np.broadcast_to(_as_phi(phi, self.E), (self.D, self.E))

    def update(self, phi, y):
        """One sample: ``phi`` (E,) shared by the outputs or (D, E) one row each, ``y`` (D,).
        Raises ValueError with nothing changed if any part is not finite."""
        rows = self._rows(phi)
        y = np.asarray(y, dtype=float).reshape(-1)
        if y.size != self.D:
            raise ValueError(f"y must have {self.D} entries, got {y.size}")
        if not (np.isfinite(y).all() and np.isfinite(rows).all()):
            raise ValueError("sample is not finite")
        for d, b in enumerate(self.outputs):
            b.update(rows[d], float(y[d]))

    @property
    def mean(self) -> np.ndarray:
        """Posterior means (D, E)."""
        return np.stack([b.mean for b in self.outputs])

    @property
    def cov(self) -> np.ndarray:
        """Posterior covariances (D, E, E)."""
        return np.stack([b.cov for b in self.outputs])

    def predict(self, phi):
        """Latent f_d = φ_dᵀα_d: (means (D,), variances (D,)) from the information form (one
        Cholesky of each Λ_d; no moments formed)."""
        rows = self._rows(phi)
        m, v = np.empty(self.D), np.empty(self.D)
        for d, b in enumerate(self.outputs):
            L = _chol_lower(b._Lam)
            w = solve_triangular(L, rows[d], lower=True, check_finite=False)
            m[d] = float(w @ solve_triangular(L, b._b, lower=True, check_finite=False))
            v[d] = float(w @ w)
        return m, v

    def predict_y(self, phi):
        """Observation y_d = f_d + w_d: (means (D,), variances + σ²_d)."""
        m, v = self.predict(phi)
        return m, v + self.noise_var
