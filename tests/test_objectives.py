"""Objectives against independent truth: exact GP LML, closed forms, torch.distributions."""

import math

import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal, Normal, kl_divergence

from metampc_drake.learning.bases import CosineBasis, NeuralBasis, SoRBasis
from metampc_drake.learning.objectives import (
    TaskBatch, alpaca_loss, elbo_from_features, exact_gp_lml, expected_loglik, mmpc_elbo,
    neg_elbo_cosine_landscape)
from metampc_drake.learning.posterior import Gaussian, blr_posterior, gaussian_kl, predict_y

D64 = torch.float64


def _t(x):
    return torch.as_tensor(x, dtype=D64)


def _se(A, B, ell, s2):
    """Squared-exponential kernel written out independently of the bases."""
    sq = ((A[:, None, :] - B[None, :, :]) ** 2).sum(-1)
    return s2 * torch.exp(-0.5 * sq / ell**2)


def _gp_lml_mvn(tasks, ell, s2, nv):
    total = 0.0
    for X, Y in tasks:
        K = _se(X, X, ell, s2)
        for d in range(Y.shape[1]):
            C = K + nv[d] * torch.eye(X.shape[0], dtype=D64)
            total += float(MultivariateNormal(torch.zeros(X.shape[0], dtype=D64), covariance_matrix=C).log_prob(Y[:, d]))
    return total


def _random_problem(seed):
    g = torch.Generator().manual_seed(seed)
    rs = np.random.default_rng(seed)
    E, d, D = int(rs.integers(2, 7)), int(rs.integers(1, 3)), int(rs.integers(1, 3))
    ell, s2 = float(rs.uniform(0.3, 2.0)), float(rs.uniform(0.3, 3.0))
    nv = _t(10 ** rs.uniform(-3, 0, size=D))
    Z = 2 * torch.randn(E, d, generator=g, dtype=D64)
    tasks = []
    for _ in range(3):
        n = int(rs.integers(4, 30))
        X = 2 * torch.randn(n, d, generator=g, dtype=D64)
        Y = torch.sin(X.sum(-1, keepdim=True) * torch.arange(1, D + 1, dtype=D64)) + 0.3 * torch.randn(n, D, generator=g, dtype=D64)
        tasks.append((X, Y))
    return Z, ell, s2, nv, tasks


@pytest.mark.parametrize("seed", range(8))
def test_elbo_below_exact_gp_lml(seed):
    Z, ell, s2, nv, tasks = _random_problem(seed)
    basis = SoRBasis(Z, lengthscale=ell, outputscale=s2, jitter=1e-8)
    with torch.no_grad():
        elbo = float(mmpc_elbo(basis, nv, tasks))
        lml_lib = float(exact_gp_lml(basis.kernel, nv, tasks))
    lml = _gp_lml_mvn(tasks, ell, s2, nv)
    assert lml_lib == pytest.approx(lml, rel=1e-10, abs=1e-9)
    assert elbo <= lml + 1e-9 * abs(lml)
    assert elbo < lml  # E < N_m here: the bound is strict


def test_elbo_equals_gp_lml_when_Z_equals_X():
    g = torch.Generator().manual_seed(10)
    X = torch.sort(4 * torch.rand(8, generator=g, dtype=D64)).values.unsqueeze(-1)
    Y = torch.cos(2 * X) + 0.2 * torch.randn(8, 1, generator=g, dtype=D64)
    ell, s2, nv = 0.4, 1.3, _t([0.05])
    basis = SoRBasis(X.clone(), lengthscale=ell, outputscale=s2, jitter=1e-10)
    with torch.no_grad():
        elbo = float(mmpc_elbo(basis, nv, [(X, Y)]))
    lml = _gp_lml_mvn([(X, Y)], ell, s2, nv)
    assert abs(elbo - lml) <= 1e-8 * abs(lml)


def test_elbo_without_trace_is_blr_evidence_sor():
    Z, ell, s2, nv, tasks = _random_problem(20)
    basis = SoRBasis(Z, lengthscale=ell, outputscale=s2, jitter=1e-8)
    with torch.no_grad():
        elbo = float(mmpc_elbo(basis, nv, tasks, trace_term=False))
    E = Z.shape[0]
    Sp = torch.linalg.inv(_se(Z, Z, ell, s2) + 1e-8 * torch.eye(E, dtype=D64))
    total = 0.0
    for X, Y in tasks:
        Phi = _se(X, Z, ell, s2)
        for d in range(Y.shape[1]):
            C = Phi @ Sp @ Phi.T + nv[d] * torch.eye(X.shape[0], dtype=D64)
            total += float(MultivariateNormal(torch.zeros(X.shape[0], dtype=D64), covariance_matrix=C).log_prob(Y[:, d]))
    assert elbo == pytest.approx(total, rel=1e-10)


def test_elbo_without_trace_is_blr_evidence_neural_nonzero_mean():
    torch.manual_seed(3)
    basis = NeuralBasis(1, 3, output_dim=2, hidden=(6,))
    with torch.no_grad():
        basis.alpha0.copy_(_t([[0.5, -1.0, 2.0], [0.1, 0.2, -0.3]]))
        basis.lam_logdiag.copy_(_t([0.3, -0.5, 0.1]))
        basis.lam_offdiag.copy_(_t([0.4, -0.2, 0.7]))
    nv = _t([0.07, 0.4])
    g = torch.Generator().manual_seed(4)
    tasks = [(torch.randn(n, 1, generator=g, dtype=D64), torch.randn(n, 2, generator=g, dtype=D64)) for n in (5, 11)]
    with torch.no_grad():
        elbo = float(mmpc_elbo(basis, nv, tasks))  # degenerate kernel: trace term is 0
        lam_inv = torch.linalg.inv(basis.lam())
        total = 0.0
        for X, Y in tasks:
            Phi = basis.phi(X)
            for d in range(2):
                C = Phi @ (nv[d] * lam_inv) @ Phi.T + nv[d] * torch.eye(X.shape[0], dtype=D64)
                total += float(MultivariateNormal(Phi @ basis.alpha0[d], covariance_matrix=C).log_prob(Y[:, d]))
    assert elbo == pytest.approx(total, rel=1e-10)


def test_weight_space_kl_matches_torch_distributions():
    g = torch.Generator().manual_seed(5)
    for E in (1, 3, 6):
        A, B = torch.randn(2, E, E, generator=g, dtype=D64), torch.randn(2, E, E, generator=g, dtype=D64)
        Sq = A @ A.mT + 0.1 * torch.eye(E, dtype=D64)
        Sp = B @ B.mT + 0.1 * torch.eye(E, dtype=D64)
        mq, mp = torch.randn(2, E, generator=g, dtype=D64), torch.randn(2, E, generator=g, dtype=D64)
        ours = gaussian_kl(Gaussian.from_cov(mq, Sq), Gaussian.from_cov(mp, Sp))
        ref = kl_divergence(MultivariateNormal(mq, covariance_matrix=Sq), MultivariateNormal(mp, covariance_matrix=Sp))
        torch.testing.assert_close(ours, ref, rtol=1e-9, atol=1e-10)
        # shared prior (no batch axis) broadcast against a batch of posteriors
        ours1 = gaussian_kl(Gaussian.from_cov(mq, Sq), Gaussian.from_cov(mp[0], Sp[0]))
        ref1 = kl_divergence(MultivariateNormal(mq, covariance_matrix=Sq), MultivariateNormal(mp[0], covariance_matrix=Sp[0]))
        torch.testing.assert_close(ours1, ref1, rtol=1e-9, atol=1e-10)


def test_mc_expectation_converges_to_analytic():
    Z, ell, s2, nv, tasks = _random_problem(30)
    basis = SoRBasis(Z, lengthscale=ell, outputscale=s2)
    X, Y = tasks[0]
    with torch.no_grad():
        Phi = basis.phi(X)
        q = blr_posterior(Phi, Y, basis.prior_gaussian(), nv)
        exact = float(expected_loglik(Phi, Y, q, nv).sum())
        gen = torch.Generator().manual_seed(0)
        B, S = 40, 250
        est = np.array([float(expected_loglik(Phi, Y, q, nv, "mc", S, gen).sum()) for _ in range(B)])
        # same thing through the full objective
        elbo_a = float(mmpc_elbo(basis, nv, [tasks[0]]))
        elbo_mc = float(mmpc_elbo(basis, nv, [tasks[0]], expectation="mc", num_samples=B * S,
                                  generator=torch.Generator().manual_seed(1)))
    se = est.std(ddof=1) / math.sqrt(B)  # CLT standard error of the mean of B·S draws
    assert se > 0
    assert abs(est.mean() - exact) < 4 * se
    assert abs(elbo_mc - elbo_a) < 4 * se
    # reproducible for a seeded generator
    with torch.no_grad():
        a = expected_loglik(Phi, Y, q, nv, "mc", 10, torch.Generator().manual_seed(9))
        b = expected_loglik(Phi, Y, q, nv, "mc", 10, torch.Generator().manual_seed(9))
    assert torch.equal(a, b)


def test_exact_gp_lml_multi_output_padded():
    g = torch.Generator().manual_seed(6)
    tasks = [(torch.randn(n, 2, generator=g, dtype=D64), torch.randn(n, 2, generator=g, dtype=D64)) for n in (4, 13, 7)]
    basis = SoRBasis(torch.zeros(1, 2, dtype=D64), lengthscale=0.8, outputscale=1.5)
    nv = _t([0.1, 0.6])
    with torch.no_grad():
        ours = float(exact_gp_lml(basis.kernel, nv, tasks))
    assert ours == pytest.approx(_gp_lml_mvn(tasks, 0.8, 1.5, nv), rel=1e-11)


def _alpaca_reference(basis, nv, tasks, seed, context_max=None):
    """ALPaCA loss with explicit inverses and torch Normal, using the documented draw rule."""
    gen = torch.Generator().manual_seed(seed)
    counts = torch.tensor([X.shape[0] for X, _ in tasks])
    H = counts - 1 if context_max is None else torch.clamp(counts - 1, max=context_max)
    u = torch.rand(len(tasks), generator=gen, dtype=D64)
    ns = [int(min(math.floor(float(u[m]) * (int(H[m]) + 1)), int(H[m]))) for m in range(len(tasks))]
    lam0 = basis.lam()
    per_task = []
    for (X, Y), n in zip(tasks, ns):
        Phi = basis.phi(X)
        Pc, Yc = Phi[:n], Y[:n]
        lam_n = lam0 + Pc.T @ Pc
        inv = torch.linalg.inv(lam_n)
        abar = inv @ (lam0 @ basis.alpha0.T + Pc.T @ Yc)
        ll = 0.0
        for i in range(n, X.shape[0]):
            phi = Phi[i]
            for d in range(Y.shape[1]):
                sd = torch.sqrt(nv[d] * (1 + phi @ inv @ phi))
                ll += float(Normal(phi @ abar[:, d], sd).log_prob(Y[i, d]))
        per_task.append(-ll / (X.shape[0] - n))
        # cross-check against the package's BLR with prior N(ᾱ₀, σ²Λ₀⁻¹)
        post = blr_posterior(Pc, Yc, basis.prior_gaussian(nv), nv)
        my, vy = predict_y(post, Phi[n:], nv)
        torch.testing.assert_close(my.T, Phi[n:] @ abar)
        torch.testing.assert_close(vy.T, nv * (1 + ((Phi[n:] @ inv) * Phi[n:]).sum(-1, keepdim=True)))
    return float(np.mean(per_task)), ns


def test_alpaca_loss_matches_reference():
    torch.manual_seed(7)
    basis = NeuralBasis(1, 4, output_dim=2, hidden=(8, 8))
    with torch.no_grad():
        basis.alpha0.copy_(torch.randn(2, 4, dtype=D64))
        basis.lam_logdiag.copy_(0.3 * torch.randn(4, dtype=D64))
        basis.lam_offdiag.copy_(0.3 * torch.randn(6, dtype=D64))
    nv = _t([0.2, 0.05])
    g = torch.Generator().manual_seed(8)
    tasks = [(torch.randn(n, 1, generator=g, dtype=D64), torch.randn(n, 2, generator=g, dtype=D64)) for n in (6, 15, 9, 12)]
    with torch.no_grad():
        for seed in (0, 1, 2):
            ours = float(alpaca_loss(basis, nv, tasks, generator=torch.Generator().manual_seed(seed)))
            ref, ns = _alpaca_reference(basis, nv, tasks, seed)
            assert ours == pytest.approx(ref, rel=1e-10)
        # context_max = 0: pure prior predictive
        ours0 = float(alpaca_loss(basis, nv, tasks, generator=torch.Generator().manual_seed(0), context_max=0))
        ref0, ns0 = _alpaca_reference(basis, nv, tasks, 0, context_max=0)
        assert ns0 == [0, 0, 0, 0] and ours0 == pytest.approx(ref0, rel=1e-10)
        # shuffled contexts are reproducible per seed
        a = alpaca_loss(basis, nv, tasks, generator=torch.Generator().manual_seed(3), shuffle=True)
        b = alpaca_loss(basis, nv, tasks, generator=torch.Generator().manual_seed(3), shuffle=True)
    assert torch.equal(a, b)


def test_alpaca_context_sizes_cover_range():
    counts = torch.tensor([5.0])
    H = counts.long() - 1
    gen = torch.Generator().manual_seed(0)
    draws = [int(torch.minimum(torch.floor(torch.rand(1, generator=gen, dtype=D64) * (H + 1)).long(), H)) for _ in range(2000)]
    assert set(draws) == {0, 1, 2, 3, 4}


def _cosine_tasks(seed=0, Ts=0.2):
    rs = np.random.default_rng(seed)
    tasks = []
    for th in (0.3, 0.45, 0.6):
        p = rs.uniform(-1.2, 0.6, 30)
        tasks.append((p, -Ts * np.cos(3 * p) * th + 1e-3 * rs.standard_normal(30)))
    return tasks


def test_cosine_landscape_minima_at_pm3():
    tasks = _cosine_tasks()
    omegas = np.round(np.linspace(-5, 5, 201), 10)
    vals = neg_elbo_cosine_landscape(tasks, omegas, Ts=0.2, prior_var=1.0, noise_var=1e-6)
    assert vals.shape == omegas.shape and np.all(np.isfinite(vals))
    pos, neg = omegas > 0, omegas < 0
    assert omegas[pos][np.argmin(vals[pos])] == pytest.approx(3.0)
    assert omegas[neg][np.argmin(vals[neg])] == pytest.approx(-3.0)
    assert np.min(vals) == pytest.approx(vals[np.argmin(np.abs(omegas - 3.0))])
    np.testing.assert_allclose(vals, vals[::-1], rtol=1e-12)  # even in ω


def test_cosine_landscape_equals_degenerate_gp_lml():
    tasks = _cosine_tasks(1)
    for w in (-2.2, 0.7, 3.0):
        val = neg_elbo_cosine_landscape(tasks, [w], Ts=0.2, prior_var=0.5, noise_var=1e-4)[0]
        ref = 0.0
        for p, y in tasks:
            phi = -0.2 * torch.cos(w * _t(p))
            C = 0.5 * torch.outer(phi, phi) + 1e-4 * torch.eye(len(p), dtype=D64)
            ref -= float(MultivariateNormal(torch.zeros(len(p), dtype=D64), covariance_matrix=C).log_prob(_t(y)))
        assert val == pytest.approx(ref, rel=1e-9)
        # and the ELBO through the trainable basis agrees
        basis = CosineBasis(omega=w, prior_var=0.5)
        with torch.no_grad():
            assert -float(mmpc_elbo(basis, _t([1e-4]), tasks)) == pytest.approx(val, rel=1e-12)


def test_single_task_elbo_from_features_and_batch_agree():
    Z, ell, s2, nv, tasks = _random_problem(40)
    basis = SoRBasis(Z, lengthscale=ell, outputscale=s2)
    X, Y = tasks[1]
    with torch.no_grad():
        a = float(elbo_from_features(basis.phi(X), Y, basis.prior_gaussian(), nv, basis.trace_gap(X)))
        b = float(mmpc_elbo(basis, nv, TaskBatch.from_tasks([(X, Y)])))
    assert a == pytest.approx(b, rel=1e-12)
