"""Tests of metampc_drake.learning.blr against independently computed truths (seeded)."""

import math

import numpy as np
import pytest

from metampc_drake.learning.blr import (
    RecursiveBLR,
    SequentialMeanBLR,
    batch_posterior,
    info_to_mean,
    info_to_moments,
    info_update,
    prior_info_vector,
    state_size,
)


def random_problem(E, N, seed, noise_var=0.1):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((E, E))
    prior_cov = A @ A.T / E + 0.1 * np.eye(E)
    prior_mean = rng.standard_normal(E)
    w = rng.standard_normal(E)
    Phi = rng.standard_normal((N, E))
    y = Phi @ w + math.sqrt(noise_var) * rng.standard_normal(N)
    return prior_mean, prior_cov, noise_var, Phi, y, w


def joint_conditioning(prior_mean, prior_cov, noise_var, Phi, y):
    """Posterior of α by conditioning the joint Gaussian of [α; y] (plain np.linalg.solve)."""
    N = Phi.shape[0]
    S_ay = prior_cov @ Phi.T
    S_yy = Phi @ prior_cov @ Phi.T + noise_var * np.eye(N)
    mean = prior_mean + S_ay @ np.linalg.solve(S_yy, y - Phi @ prior_mean)
    cov = prior_cov - S_ay @ np.linalg.solve(S_yy, S_ay.T)
    return mean, cov


def naive_info(prior_mean, prior_cov, noise_var, Phi, y, weights=None):
    """Information-form posterior with explicit inverses (well-conditioned test data only)."""
    w = np.ones(len(y)) if weights is None else weights
    Lp = np.linalg.inv(prior_cov)
    Lam = Lp + (Phi.T * w) @ Phi / noise_var
    b = Lp @ prior_mean + (Phi.T * w) @ y / noise_var
    cov = np.linalg.inv(Lam)
    return cov @ b, cov


def assert_close(a, b, tol=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    scale = max(1.0, float(np.max(np.abs(b))))
    assert np.max(np.abs(a - b)) <= tol * scale, np.max(np.abs(a - b))


# ------------------------------------------------------------------ batch posterior

@pytest.mark.parametrize("E,N", [(1, 7), (4, 2), (4, 30), (14, 9), (14, 60)])
def test_batch_equals_joint_gaussian_conditioning(E, N):
    mu_p, S_p, s2, Phi, y, _ = random_problem(E, N, seed=10 * E + N)
    m, C = batch_posterior(mu_p, S_p, s2, Phi, y)
    m2, C2 = joint_conditioning(mu_p, S_p, s2, Phi, y)
    assert_close(m, m2)
    assert_close(C, C2)
    m3, C3 = naive_info(mu_p, S_p, s2, Phi, y)
    assert_close(m, m3)
    assert_close(C, C3)
    assert np.array_equal(C, C.T)


def test_batch_no_data_is_prior():
    mu_p, S_p, s2, _, _, _ = random_problem(4, 1, seed=1)
    m, C = batch_posterior(mu_p, S_p, s2, np.zeros((0, 4)), np.zeros(0))
    assert_close(m, mu_p, 1e-12)
    assert_close(C, S_p, 1e-12)


# ------------------------------------------------------------------ recursive == batch

@pytest.mark.parametrize("E", [1, 4, 14])
def test_recursive_equals_batch_any_order(E):
    N = 3 * E + 5
    mu_p, S_p, s2, Phi, y, _ = random_problem(E, N, seed=E)
    m_ref, C_ref = batch_posterior(mu_p, S_p, s2, Phi, y)
    rng = np.random.default_rng(100 + E)
    means = []
    for _ in range(4):
        perm = rng.permutation(N)
        blr = RecursiveBLR(mu_p, S_p, s2)
        for i in perm:
            blr.update(Phi[i], y[i])
        assert blr.num_updates == N
        assert_close(blr.mean, m_ref)
        assert_close(blr.cov, C_ref)
        means.append(blr.mean.copy())
    for m in means[1:]:
        assert_close(m, means[0], 1e-12)


def test_recursive_prior_precision_and_reset():
    mu_p, S_p, s2, Phi, y, _ = random_problem(4, 20, seed=3)
    a = RecursiveBLR(mu_p, S_p, s2)
    b = RecursiveBLR(mu_p, None, s2, prior_precision=np.linalg.inv(S_p))
    for i in range(20):
        a.update(Phi[i], y[i])
        b.update(Phi[i], y[i])
    assert_close(a.mean, b.mean)
    assert_close(a.cov, b.cov)
    a.reset()
    assert a.num_updates == 0
    assert_close(a.mean, mu_p, 1e-12)
    assert_close(a.cov, S_p, 1e-12)


def test_predict():
    mu_p, S_p, s2, Phi, y, _ = random_problem(4, 15, seed=4)
    blr = RecursiveBLR(mu_p, S_p, s2)
    blr.update_batch(Phi, y)
    m, C = joint_conditioning(mu_p, S_p, s2, Phi, y)
    x = np.random.default_rng(5).standard_normal((6, 4))
    mf, vf = blr.predict(x[0])
    assert isinstance(mf, float) and isinstance(vf, float)
    assert_close(mf, x[0] @ m)
    assert_close(vf, x[0] @ C @ x[0])
    my, vy = blr.predict_y(x[0])
    assert my == mf and vy == pytest.approx(vf + s2, rel=1e-15)
    mf2, vf2 = blr.predict(x)
    assert_close(mf2, x @ m)
    assert_close(vf2, np.diag(x @ C @ x.T))


def test_moments_cached_until_update():
    mu_p, S_p, s2, Phi, y, _ = random_problem(4, 3, seed=6)
    blr = RecursiveBLR(mu_p, S_p, s2)
    blr.update(Phi[0], y[0])
    m1 = blr.mean
    assert blr.mean is m1
    blr.update(Phi[1], y[1])
    assert blr.mean is not m1


# ------------------------------------------------------------------ forgetting

@pytest.mark.parametrize("E,lam", [(1, 0.9), (4, 0.95), (14, 0.8)])
def test_forgetting_equals_age_weighted_batch(E, lam):
    N = 4 * E + 3
    mu_p, S_p, s2, Phi, y, _ = random_problem(E, N, seed=200 + E)
    blr = RecursiveBLR(mu_p, S_p, s2, forgetting=lam)
    for n in range(1, N + 1):
        blr.update(Phi[n - 1], y[n - 1])
        age = n - 1 - np.arange(n)                     # newest sample has age 0
        w = lam ** age
        # second implementation: batch posterior of the sqrt(weight)-scaled data
        sw = np.sqrt(w)
        m_ref, C_ref = batch_posterior(mu_p, S_p, s2, Phi[:n] * sw[:, None], y[:n] * sw)
        assert_close(blr.mean, m_ref, 1e-9)
        assert_close(blr.cov, C_ref, 1e-9)
    m3, C3 = naive_info(mu_p, S_p, s2, Phi, y, weights=lam ** (N - 1 - np.arange(N)))
    assert_close(blr.mean, m3, 1e-9)
    assert_close(blr.cov, C3, 1e-9)


def test_forgetting_cov_bounded_by_prior():
    E, lam = 4, 0.7
    rng = np.random.default_rng(7)
    mu_p, S_p, s2, _, _, _ = random_problem(E, 1, seed=7, noise_var=1e-3)
    blr = RecursiveBLR(mu_p, S_p, s2, forgetting=lam)
    direction = rng.standard_normal(E)
    for k in range(2000):
        # mostly uninformative data in one direction, then silence (tiny features)
        phi = direction * rng.standard_normal() if k < 1000 else 1e-8 * rng.standard_normal(E)
        blr.update(phi, rng.standard_normal())
        if k % 50 == 0 or k == 1999:
            ev = np.linalg.eigvalsh(S_p - blr.cov)
            assert ev.min() >= -1e-12
    # after the informative data stopped, the posterior relaxes back toward the prior
    assert_close(blr.cov, S_p, 1e-6)


# ------------------------------------------------------------------ recovery & stability

@pytest.mark.parametrize("E", [1, 4, 14])
def test_recovers_true_weights_noise_free(E):
    rng = np.random.default_rng(300 + E)
    w = rng.standard_normal(E)
    blr = RecursiveBLR(np.zeros(E), 10.0 * np.eye(E), 1e-10)
    for _ in range(5 * E):
        phi = rng.standard_normal(E)
        blr.update(phi, float(phi @ w))
    assert np.max(np.abs(blr.mean - w)) < 1e-7


def test_stable_10000_updates_tiny_noise():
    E, N, s2 = 14, 10000, 1e-6
    rng = np.random.default_rng(11)
    w = rng.standard_normal(E)
    Phi = rng.standard_normal((N, E))
    y = Phi @ w + math.sqrt(s2) * rng.standard_normal(N)
    S_p = np.eye(E)
    blr = RecursiveBLR(np.zeros(E), S_p, s2)
    for i in range(N):
        blr.update(Phi[i], y[i])
    Lam = blr.precision
    assert np.array_equal(Lam, Lam.T)                  # bitwise symmetric
    C = blr.cov
    assert np.array_equal(C, C.T)
    assert np.linalg.eigvalsh(C).min() > 0
    np.linalg.cholesky(C)
    m_ref, C_ref = batch_posterior(np.zeros(E), S_p, s2, Phi, y)
    assert np.max(np.abs(blr.mean - m_ref)) < 1e-9
    assert np.max(np.abs(C - C_ref)) < 1e-9 * np.max(np.abs(C_ref))
    # independent check: ridge normal equations (prior N(0, I) -> ridge weight s2)
    ridge = np.linalg.solve(Phi.T @ Phi + s2 * np.eye(E), Phi.T @ y)
    assert np.max(np.abs(blr.mean - ridge)) < 1e-9
    assert np.max(np.abs(blr.mean - w)) < 1e-4


# ------------------------------------------------------------------ state vector

@pytest.mark.parametrize("lam", [1.0, 0.9])
def test_state_vector_round_trip_and_info_update(lam):
    E = 4
    mu_p, S_p, s2, Phi, y, _ = random_problem(E, 12, seed=12)
    blr = RecursiveBLR(mu_p, S_p, s2, forgetting=lam)
    p_info = prior_info_vector(mu_p, S_p)
    assert np.allclose(p_info, blr.prior_info(), rtol=0, atol=1e-14)
    v = blr.state_vector()
    assert v.shape == (state_size(E),) and v.dtype == np.float64
    for i in range(12):
        v_in, v_keep = v, v.copy()
        v = info_update(v_in, Phi[i], y[i], s2, lam, p_info)
        assert np.array_equal(v_in, v_keep) and v is not v_in   # pure: input not mutated
        blr.update(Phi[i], y[i])
        assert np.array_equal(v, blr.state_vector())
    m, C = info_to_moments(v, E)
    assert np.array_equal(m, blr.mean) and np.array_equal(C, blr.cov)
    assert np.array_equal(info_to_mean(v, E), m)  # the mean alone, to the bit
    # round trip
    other = RecursiveBLR.from_state_vector(blr.state_vector(), mu_p, S_p, s2, lam)
    assert np.array_equal(other.state_vector(), blr.state_vector())
    assert np.array_equal(other.mean, blr.mean)
    fresh = RecursiveBLR(mu_p, S_p, s2, lam)
    fresh.set_state(blr.state_vector())
    fresh.update(Phi[0], y[0])
    blr.update(Phi[0], y[0])
    assert np.array_equal(fresh.state_vector(), blr.state_vector())


def test_info_update_does_not_mutate_input():
    mu_p, S_p, s2, Phi, y, _ = random_problem(3, 2, seed=13)
    v0 = prior_info_vector(mu_p, S_p)
    keep = v0.copy()
    info_update(v0, Phi[0], y[0], s2)
    assert np.array_equal(v0, keep)


def test_info_update_requires_prior_for_forgetting():
    mu_p, S_p, s2, Phi, y, _ = random_problem(3, 2, seed=14)
    with pytest.raises(ValueError, match="prior_info"):
        info_update(prior_info_vector(mu_p, S_p), Phi[0], y[0], s2, 0.9)


def test_bad_state_vector():
    blr = RecursiveBLR(np.zeros(3), np.eye(3), 0.1)
    with pytest.raises(ValueError, match="entries"):
        blr.set_state(np.zeros(5))
    bad = blr.state_vector()
    bad[3 + 1] += 1.0                                  # Λ[0,1] != Λ[1,0]
    with pytest.raises(ValueError, match="symmetric"):
        blr.set_state(bad)
    with pytest.raises(ValueError, match="E \\+ E"):
        info_update(np.zeros(5), np.zeros(2), 0.0, 0.1)


# ------------------------------------------------------------------ sequential mean

def test_sequential_mean_one_step_minus_sign():
    rng = np.random.default_rng(15)
    mu0, phi, y = rng.standard_normal(5), rng.standard_normal(5), 0.7
    eta, sw = 0.01, 0.3
    s = SequentialMeanBLR(mu0, eta=eta, sigma_w=sw)
    s.update(phi, y)
    expected = mu0 + eta * ((y - mu0 @ phi) * phi - sw ** 2 * mu0)
    assert_close(s.mean, expected, 1e-15)
    printed_plus = mu0 + eta * ((y - mu0 @ phi) * phi + sw ** 2 * mu0)
    assert not np.allclose(s.mean, printed_plus)
    mf, vf = s.predict(phi)
    assert mf == pytest.approx(float(s.mean @ phi), rel=1e-14) and vf == 0.0
    s.reset()
    assert np.array_equal(s.mean, mu0)


def test_sequential_mean_defaults_and_cov_not_updated():
    S_p = np.diag([1.0, 2.0])
    s = SequentialMeanBLR(np.zeros(2), prior_cov=S_p, noise_var=0.01)
    assert s.eta == 0.0005 and s.sigma_w == 0.02
    s.update(np.array([1.0, 2.0]), 3.0)
    assert np.array_equal(s.cov, S_p)
    m, v = s.predict_y(np.array([1.0, 1.0]))
    assert v == pytest.approx(3.0 + 0.01)


def test_sequential_mean_converges_to_ridge():
    E, N, sw = 4, 40, 0.5
    rng = np.random.default_rng(16)
    Phi = rng.standard_normal((N, E))
    y = Phi @ rng.standard_normal(E) + 0.1 * rng.standard_normal(N)
    # per-sample regularizer ½σ_w²|μ|² summed over N samples -> (ΦᵀΦ + Nσ_w² I) μ = Φᵀy
    ridge = np.linalg.solve(Phi.T @ Phi + N * sw ** 2 * np.eye(E), Phi.T @ y)
    errs = {}
    for eta in (4e-3, 1e-3):
        s = SequentialMeanBLR(np.zeros(E), eta=eta, sigma_w=sw)
        for _ in range(int(400 * 4e-3 / eta)):
            for i in range(N):
                s.update(Phi[i], y[i])
        errs[eta] = np.max(np.abs(s.mean - ridge))
    assert errs[1e-3] < 5e-3 * np.max(np.abs(ridge))
    assert errs[1e-3] < errs[4e-3]                     # O(η) bias of constant-step SGD


# ------------------------------------------------------------------ validation

@pytest.mark.parametrize("cls", ["recursive", "sequential"])
@pytest.mark.parametrize("phi,y,msg", [
    ([1.0, np.nan, 0.0], 1.0, "phi is not finite at index \\[1\\]"),
    ([np.inf, 0.0, 0.0], 1.0, "phi is not finite at index \\[0\\]"),
    ([1.0, 0.0, 0.0], np.nan, "y is not finite"),
    ([1.0, 0.0, 0.0], -np.inf, "y is not finite"),
    ([1.0, 0.0], 1.0, "shape"),
])
def test_non_finite_rejected(cls, phi, y, msg):
    est = (RecursiveBLR(np.zeros(3), np.eye(3), 0.1) if cls == "recursive"
           else SequentialMeanBLR(np.zeros(3)))
    est.update(np.array([0.5, 0.2, 0.1]), 0.3)
    before = est.mean.copy()
    with pytest.raises(ValueError, match=msg):
        est.update(np.array(phi), y)
    assert np.array_equal(est.mean, before)            # rejected sample leaves state untouched
    assert est.num_updates == 1


def test_info_update_rejects_non_finite():
    v = prior_info_vector(np.zeros(2), np.eye(2))
    with pytest.raises(ValueError, match="phi is not finite"):
        info_update(v, [np.nan, 1.0], 0.0, 0.1)
    with pytest.raises(ValueError, match="y is not finite"):
        info_update(v, [0.0, 1.0], np.inf, 0.1)


def test_overflowing_phi_rejected():
    blr = RecursiveBLR(np.zeros(2), np.eye(2), 1e-6)
    with np.errstate(over="ignore"), pytest.raises(ValueError, match="too large"):
        blr.update(np.array([1e160, 0.0]), 0.0)


def test_bad_prior_and_params():
    with pytest.raises(ValueError, match="positive definite"):
        RecursiveBLR(np.zeros(2), np.array([[1.0, 0.0], [0.0, -1.0]]), 0.1)
    with pytest.raises(ValueError, match="positive definite"):
        RecursiveBLR(np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]]), 0.1)
    with pytest.raises(ValueError, match="symmetric"):
        RecursiveBLR(np.zeros(2), np.array([[1.0, 0.5], [0.0, 1.0]]), 0.1)
    with pytest.raises(ValueError, match="shape"):
        RecursiveBLR(np.zeros(2), np.eye(3), 0.1)
    with pytest.raises(ValueError, match="noise_var"):
        RecursiveBLR(np.zeros(2), np.eye(2), 0.0)
    with pytest.raises(ValueError, match="forgetting"):
        RecursiveBLR(np.zeros(2), np.eye(2), 0.1, forgetting=1.5)
    with pytest.raises(ValueError, match="forgetting"):
        RecursiveBLR(np.zeros(2), np.eye(2), 0.1, forgetting=0.0)
    with pytest.raises(ValueError, match="positive definite"):
        batch_posterior(np.zeros(2), -np.eye(2), 0.1, np.zeros((1, 2)), np.zeros(1))
    with pytest.raises(ValueError, match="Phi is not finite"):
        batch_posterior(np.zeros(2), np.eye(2), 0.1, np.array([[np.nan, 0.0]]), np.zeros(1))


def test_scalar_like_inputs_accepted():
    blr = RecursiveBLR([0.0], [[1.0]], 0.1)
    blr.update([2.0], np.float64(1.0))
    blr.update(np.array([[2.0]]), np.array([1.0]))
    blr.update((2.0,), 1)
    m, C = batch_posterior([0.0], [[1.0]], 0.1, np.full((3, 1), 2.0), np.ones(3))
    assert_close(blr.mean, m)


def test_sor_like_ill_conditioned_prior_predictions_match_batch():
    """SoR basis with prior precision K_ZZ (+jitter): cond(Λ) ~ 1e12.  Weight-space moments of
    the information form lose digits there, but predictions f = φᵀμ must agree with batch."""
    E, ell, s2 = 14, 0.3, 1e-4
    rng = np.random.default_rng(17)
    z = np.linspace(-1, 1, E)
    feats = lambda x: np.exp(-(np.asarray(x)[:, None] - z[None]) ** 2 / (2 * ell ** 2))
    Kzz = feats(z) + 1e-6 * np.eye(E)
    x = rng.uniform(-1, 1, 3000)
    Phi, y = feats(x), np.sin(3 * x) + 0.01 * rng.standard_normal(3000)
    blr = RecursiveBLR(np.zeros(E), None, s2, prior_precision=Kzz)
    blr.update_batch(Phi, y)
    S_p = np.linalg.inv(Kzz)
    m, C = batch_posterior(np.zeros(E), 0.5 * (S_p + S_p.T), s2, Phi, y)
    Pt = feats(np.linspace(-1, 1, 41))
    mf, vf = blr.predict(Pt)
    assert np.max(np.abs(mf - Pt @ m)) < 1e-5
    assert np.max(np.abs(vf - np.einsum("ni,ij,nj->n", Pt, C, Pt))) < 1e-5 * np.max(vf) + 1e-9
    assert np.all(vf > 0)
    assert np.max(np.abs(mf - np.sin(3 * np.linspace(-1, 1, 41)))) < 1e-2
