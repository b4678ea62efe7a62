"""Torch bases and BLR posterior against independent computations (docs/method.md)."""

import numpy as np
import pytest
import torch

from metampc_drake.learning.bases import CosineBasis, MetaModel, NeuralBasis, SoRBasis, neural_param_count
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint, make_checkpoint
from metampc_drake.learning.objectives import TaskBatch, elbo_from_features, mmpc_elbo
from metampc_drake.learning.posterior import Gaussian, blr_posterior, predict_f, predict_y

D64 = torch.float64


def _t(x):
    return torch.as_tensor(x, dtype=D64)


def _ckpt_for(basis, D=1):
    E = basis.num_features
    return make_checkpoint(method="test", system="test", basis=basis.spec(), prior_mean=torch.zeros(D, E),
                           prior_cov=torch.eye(E).expand(D, E, E), noise_var=torch.full((D,), 0.1),
                           prior_rule="test")


def test_cosine_torch_equals_numpy_featuremap():
    basis = CosineBasis(omega=2.7, prior_var=0.3, Ts=0.2)
    X = torch.linspace(-1.2, 0.6, 37, dtype=D64).unsqueeze(-1)
    fm = feature_model_from_checkpoint(_ckpt_for(basis))
    np.testing.assert_allclose(fm.features.batch(X.numpy()), basis.phi(X).detach().numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fm.features(X[5].numpy()), basis.phi(X[5:6]).detach().numpy()[0], atol=1e-12)
    # analytic form
    np.testing.assert_allclose(basis.phi(X).detach().numpy(), -0.2 * np.cos(2.7 * X.numpy()), atol=1e-15)


def test_sor_torch_equals_numpy_featuremap_with_normalization():
    g = torch.Generator().manual_seed(1)
    E, d = 5, 2
    basis = SoRBasis(torch.randn(E, d, generator=g, dtype=D64), lengthscale=0.8, outputscale=1.7,
                     input_shift=[0.3, -2.0], input_scale=0.25)
    X = 0.3 * torch.randn(40, d, generator=g, dtype=D64) + _t([0.3, -2.0])
    fm = feature_model_from_checkpoint(_ckpt_for(basis))
    np.testing.assert_allclose(fm.features.batch(X.numpy()), basis.phi(X).detach().numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fm.features(X[3].numpy()), basis.phi(X[3:4]).detach().numpy()[0], atol=1e-12)


def test_neural_torch_equals_numpy_featuremap_with_normalization():
    torch.manual_seed(2)
    basis = NeuralBasis(2, 6, output_dim=2, hidden=(7, 5), input_shift=[1.0, -3.0], input_scale=[0.1, 20.0])
    g = torch.Generator().manual_seed(3)
    X = torch.randn(30, 2, generator=g, dtype=D64) * _t([0.1, 20.0]) + _t([1.0, -3.0])
    fm = feature_model_from_checkpoint(_ckpt_for(basis, D=2))
    np.testing.assert_allclose(fm.features.batch(X.numpy()), basis.phi(X).detach().numpy(), rtol=0, atol=1e-12)
    assert fm.output_dim == 2 and fm.num_features == 6


def test_sor_prior_and_kernel():
    Z = _t([[-1.0], [0.0], [0.7]])
    basis = SoRBasis(Z, lengthscale=0.6, outputscale=2.0, jitter=1e-9)
    mean, cov = basis.prior()
    Kzz = 2.0 * torch.exp(-0.5 * (Z - Z.T) ** 2 / 0.36) + 1e-9 * torch.eye(3, dtype=D64)
    torch.testing.assert_close(cov, torch.linalg.inv(Kzz), rtol=1e-10, atol=1e-12)
    assert torch.all(mean == 0)
    X = _t([[0.1], [0.5]])
    torch.testing.assert_close(basis.phi(X), 2.0 * torch.exp(-0.5 * (X - Z.T) ** 2 / 0.36))
    torch.testing.assert_close(basis.kernel(X, X), 2.0 * torch.exp(-0.5 * (X - X.T) ** 2 / 0.36))


def test_degenerate_bases_have_zero_trace_gap_and_their_kernel():
    basis = CosineBasis(omega=3.0, prior_var=0.5)
    X = torch.linspace(-1, 1, 9, dtype=D64).unsqueeze(-1)
    phi = basis.phi(X)
    torch.testing.assert_close(basis.kernel(X, X), 0.5 * phi @ phi.T)
    assert float(basis.trace_gap(X)) == 0.0
    torch.manual_seed(0)
    nb = NeuralBasis(1, 3, output_dim=2, hidden=(4,))
    with torch.no_grad():
        nb.lam_offdiag.copy_(_t([0.2, -0.1, 0.3]))
        nb.lam_logdiag.copy_(_t([0.1, -0.2, 0.4]))
    nv = _t([0.3, 2.0])
    mean, cov = nb.prior(nv)
    lam = nb.lam()
    for dd in range(2):
        torch.testing.assert_close(cov[dd], nv[dd] * torch.linalg.inv(lam), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(nb.kernel(X, X, nv)[1], nb.phi(X) @ cov[1] @ nb.phi(X).T)


def test_blr_posterior_matches_explicit_formula():
    g = torch.Generator().manual_seed(4)
    N, E, D = 12, 3, 2
    Phi = torch.randn(N, E, generator=g, dtype=D64)
    Y = torch.randn(N, D, generator=g, dtype=D64)
    A = torch.randn(D, E, E, generator=g, dtype=D64)
    Sp = A @ A.mT + 0.5 * torch.eye(E, dtype=D64)
    mp = torch.randn(D, E, generator=g, dtype=D64)
    nv = _t([0.2, 0.05])
    post = blr_posterior(Phi, Y, Gaussian.from_cov(mp, Sp), nv)
    for dd in range(D):
        Sm = torch.linalg.inv(torch.linalg.inv(Sp[dd]) + Phi.T @ Phi / nv[dd])
        mm = Sm @ (torch.linalg.inv(Sp[dd]) @ mp[dd] + Phi.T @ Y[:, dd] / nv[dd])
        torch.testing.assert_close(post.cov()[dd], Sm, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(post.mean[dd], mm, rtol=1e-10, atol=1e-12)
    Ps = torch.randn(5, E, generator=g, dtype=D64)
    mf, vf = predict_f(post, Ps)
    my, vy = predict_y(post, Ps, nv)
    _, Cf = predict_f(post, Ps, full_cov=True)
    torch.testing.assert_close(mf, my)
    torch.testing.assert_close(vy - vf, nv.reshape(-1, 1).expand(D, 5))
    for dd in range(D):
        torch.testing.assert_close(Cf[dd], Ps @ post.cov()[dd] @ Ps.T, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(vf[dd], torch.diagonal(Cf[dd]))


def test_sor_blr_predictive_equals_gp_with_sor_kernel():
    """f-predictive of BLR over SoR features == GP posterior with k_SoR(x,x') = k(x,Z)K_ZZ⁻¹k(Z,x')."""
    g = torch.Generator().manual_seed(5)
    E, N, jit = 6, 25, 1e-6
    Z = torch.linspace(-2, 2, E, dtype=D64).unsqueeze(-1)
    basis = SoRBasis(Z, lengthscale=0.9, outputscale=1.4, jitter=jit)
    X = 4 * torch.rand(N, 1, generator=g, dtype=D64) - 2
    y = torch.sin(2 * X[:, 0]) + 0.1 * torch.randn(N, generator=g, dtype=D64)
    Xs = torch.linspace(-2.5, 2.5, 11, dtype=D64).unsqueeze(-1)
    s2 = 0.02
    with torch.no_grad():
        post = blr_posterior(basis.phi(X), y, basis.prior_gaussian(), _t([s2]))
        mean, cov = predict_f(post, basis.phi(Xs), full_cov=True)

    # independent: the SE kernel written out, K_ZZ + jitter inverted by a generic solve
    def k(A, B):
        return 1.4 * torch.exp(-0.5 * (A - B.T) ** 2 / 0.81)

    Kzz = k(Z, Z) + jit * torch.eye(E, dtype=D64)

    def ksor(A, B):
        return k(A, Z) @ torch.linalg.solve(Kzz, k(Z, B))

    C = ksor(X, X) + s2 * torch.eye(N, dtype=D64)
    gp_mean = ksor(Xs, X) @ torch.linalg.solve(C, y)
    gp_cov = ksor(Xs, Xs) - ksor(Xs, X) @ torch.linalg.solve(C, ksor(X, Xs))
    torch.testing.assert_close(mean[0], gp_mean, rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(cov[0], gp_cov, rtol=1e-6, atol=1e-9)


def test_padded_batch_equals_per_task_sum():
    g = torch.Generator().manual_seed(6)
    basis = SoRBasis(torch.randn(4, 1, generator=g, dtype=D64), lengthscale=0.7)
    model = MetaModel(basis, 2, noise_var=[0.1, 0.3])
    tasks = [(torch.randn(n, 1, generator=g, dtype=D64), torch.randn(n, 2, generator=g, dtype=D64)) for n in (3, 9, 6)]
    with torch.no_grad():
        batched = mmpc_elbo(basis, model.noise_var, tasks)
        prior = basis.prior_gaussian()
        loop = sum(elbo_from_features(basis.phi(X), Y, prior, model.noise_var, basis.trace_gap(X)) for X, Y in tasks)
    torch.testing.assert_close(batched, loop, rtol=1e-12, atol=1e-10)
    tb = TaskBatch.from_tasks(tasks)
    assert tb.X.shape == (3, 9, 1) and tb.counts.tolist() == [3.0, 9.0, 6.0]


def test_param_counts():
    sor = MetaModel(SoRBasis(torch.zeros(4, 2, dtype=D64)), 3)
    assert sor.param_count() == 4 * 2 + 2 + 3
    sor_fixed = MetaModel(SoRBasis(torch.zeros(4, 2, dtype=D64), learn_inducing=False), 1)
    assert sor_fixed.param_count() == 3
    nn_model = MetaModel(NeuralBasis(2, 4, output_dim=3, hidden=(8, 9)), 3)
    assert nn_model.param_count() == neural_param_count(2, 4, 3, [8, 9])
    assert neural_param_count(2, 4, 3, [8, 9]) == (2 * 8 + 8) + (8 * 9 + 9) + (9 * 4 + 4) + 3 * 4 + 10 + 3
    assert MetaModel(CosineBasis(), 1).param_count() == 3


def test_gaussian_sample_statistics():
    g = torch.Generator().manual_seed(7)
    A = torch.randn(3, 3, generator=g, dtype=D64)
    cov = A @ A.T + 0.3 * torch.eye(3, dtype=D64)
    q = Gaussian.from_cov(_t([1.0, -2.0, 0.5]), cov)
    s = q.sample(200000, torch.Generator().manual_seed(8))
    torch.testing.assert_close(s.mean(0), q.mean, atol=0.02, rtol=0)
    torch.testing.assert_close(torch.cov(s.T), cov, atol=0.05, rtol=0.02)


@pytest.mark.parametrize("kind", ["cosine", "sor", "neural"])
def test_bases_handle_batched_inputs(kind):
    torch.manual_seed(0)
    basis = {"cosine": CosineBasis(), "sor": SoRBasis(torch.zeros(3, 1, dtype=D64)),
             "neural": NeuralBasis(1, 3, hidden=(4,))}[kind]
    X = torch.randn(2, 5, 1, dtype=D64)
    torch.testing.assert_close(basis.phi(X)[1], basis.phi(X[1]))


def test_featuremap_batch_derivative_matches_torch_autograd():
    """dΦ/dx of the numpy maps (used by the numeric MPC constraints) against torch autograd."""
    from metampc_drake.learning.featuremap import CosineFeatures, NeuralFeatures, SoRFeatures
    rng = np.random.default_rng(5)
    Z = rng.normal(size=(4, 1))
    Ws = [rng.normal(size=(6, 1)), rng.normal(size=(6, 6)), rng.normal(size=(3, 6))]
    bs = [rng.normal(size=6), rng.normal(size=6), rng.normal(size=3)]

    def torch_phi(kind, x):
        if kind == "cosine":
            return -0.2 * torch.cos(3.0 * x)[:, None]
        if kind == "sor":
            return 1.7 * torch.exp(-(x[:, None] - torch.tensor(Z[:, 0])) ** 2 / (2 * 0.6**2))
        h = x[:, None]
        for i, (W, b) in enumerate(zip(Ws, bs)):
            h = h @ torch.tensor(W).T + torch.tensor(b)
            if i < len(Ws) - 1:
                h = torch.tanh(h)
        return h

    maps = {"cosine": CosineFeatures(3.0, 0.2), "sor": SoRFeatures(Z, 0.6, 1.7), "neural": NeuralFeatures(Ws, bs)}
    x = np.linspace(-1.2, 0.8, 9)
    for kind, fm in maps.items():
        xt = torch.tensor(x, requires_grad=True)
        out = torch_phi(kind, xt)
        jac = np.stack([torch.autograd.grad(out[:, e].sum(), xt, retain_graph=True)[0].numpy()
                        for e in range(out.shape[1])], axis=1)
        np.testing.assert_allclose(fm.batch(x), out.detach().numpy(), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(fm.batch_derivative(x), jac, rtol=1e-10, atol=1e-13)


def test_batch_jacobian_is_the_derivative_of_every_feature_map():
    """∂Φ/∂x of every map (what the generic MPC's constraint Jacobian uses) against central finite
    differences of ``batch``: SoR isotropic and per-dimension, neural, linear, cosine."""
    from metampc_drake.learning.featuremap import CosineFeatures, LinearFeatures, NeuralFeatures, SoRFeatures
    rng = np.random.default_rng(11)
    maps = [SoRFeatures(rng.normal(size=(6, 3)), 0.7, 1.3), SoRFeatures(rng.normal(size=(6, 3)), [0.5, 1.2, 2.0], 1.3),
            NeuralFeatures([rng.normal(size=(5, 3)), rng.normal(size=(4, 5))], [rng.normal(size=5), rng.normal(size=4)]),
            LinearFeatures(rng.normal(size=3), [0.5, 2.0, 3.0]), CosineFeatures(3.0, 0.2)]
    for fm in maps:
        d = fm.input_dim
        X = rng.normal(size=(7, d))
        J = fm.batch_jacobian(X)
        assert J.shape == (7, fm.num_features, d)
        eps = 1e-6
        fd = np.stack([(fm.batch(X + eps * e) - fm.batch(X - eps * e)) / (2 * eps) for e in np.eye(d)], -1)
        np.testing.assert_allclose(J, fd, atol=1e-8 * max(1.0, np.abs(fd).max()))
