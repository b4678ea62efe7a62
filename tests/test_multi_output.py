"""The multi-output estimator and the replay (learning/blr.py): after n updates the estimator is the
batch posterior by plain inverses (closed form), its state is the Drake BlrEstimator's to the bit,
and the replay's predictions are those of a hand-written loop over closed-form posteriors."""

import numpy as np
import pytest

from metampc_drake.learning import blr
from metampc_drake.learning.featuremap import FeatureModel, SoRFeatures
from metampc_drake.learning.replay import replay

D, E, d = 3, 5, 2


def _model(seed=0):
    rng = np.random.default_rng(seed)
    Z = rng.normal(size=(E, d))
    fm = SoRFeatures(Z, lengthscale=np.array([0.8, 1.7]), outputscale=1.3)
    mean = rng.normal(size=(D, E))
    A = rng.normal(size=(D, E, E))
    cov = A @ A.transpose(0, 2, 1) + 0.5 * np.eye(E)
    return FeatureModel(fm, mean, cov, np.array([0.05, 0.2, 0.01]))


def _data(seed=1, n=40):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    Y = np.stack([np.sin(X[:, 0]), X[:, 1] ** 2, X.sum(1)], 1) + 0.1 * rng.normal(size=(n, D))
    return X, Y


def _textbook(mu, S, s2, Phi, y):
    P = np.linalg.inv(S) + Phi.T @ Phi / s2
    C = np.linalg.inv(P)
    return C @ (np.linalg.solve(S, mu) + Phi.T @ y / s2), C


def test_multi_output_equals_batch_posterior():
    model, (X, Y) = _model(), _data()
    Phi = model.features.batch(X)
    est = blr.MultiOutputBLR.from_model(model)
    for k in range(len(X)):
        est.update(Phi[k], Y[k])
    for j in range(D):
        mu, C = _textbook(model.prior_mean[j], model.prior_cov[j], model.noise_var[j], Phi, Y[:, j])
        np.testing.assert_allclose(est.mean[j], mu, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(est.cov[j], C, rtol=1e-7, atol=1e-12)
    m, v = est.predict_y(Phi[0])
    mu0, C0 = zip(*[_textbook(model.prior_mean[j], model.prior_cov[j], model.noise_var[j], Phi, Y[:, j])
                    for j in range(D)])
    np.testing.assert_allclose(m, [Phi[0] @ mu0[j] for j in range(D)], rtol=1e-8)
    np.testing.assert_allclose(v, [Phi[0] @ C0[j] @ Phi[0] + model.noise_var[j] for j in range(D)], rtol=1e-7)


def test_state_is_multi_info_update_to_the_bit():
    model, (X, Y) = _model(), _data()
    Phi = model.features.batch(X)
    est = blr.MultiOutputBLR.from_model(model)
    state = est.state_vector()
    for k in range(len(X)):
        est.update(Phi[k], Y[k])
        state = blr.multi_info_update(state, [Phi[k]] * D, Y[k], model.noise_var)
    np.testing.assert_array_equal(est.state_vector(), state)
    with pytest.raises(ValueError, match="not finite"):
        est.update(Phi[0], [0.0, np.nan, 0.0])
    np.testing.assert_array_equal(est.state_vector(), state)  # nothing changed


def test_drake_estimator_runs_the_same_update():
    from metampc_drake.systems.blr_estimator import BlrEstimator
    model, (X, Y) = _model(), _data(n=12)
    # the plant state carries the sample: x = [x_1, x_2, y_1, y_2, y_3]; observe reads the new state
    est_sys = BlrEstimator(model, lambda xp, u, x: (x[:d], x[d:]), nx=d + D, nu=1, period=0.1)
    ctx = est_sys.CreateDefaultContext()
    est_sys.GetInputPort("control").FixValue(ctx, np.zeros(1))
    est_sys.GetInputPort("state").FixValue(ctx, np.zeros(d + D))
    est = blr.MultiOutputBLR.from_model(model)
    Phi = model.features.batch(X)
    # the first update only remembers the state (no previous one)
    est_sys.GetInputPort("state").FixValue(ctx, np.r_[X[0], Y[0]])
    ctx.SetDiscreteState(est_sys.EvalUniquePeriodicDiscreteUpdate(ctx))
    for k in range(1, len(X)):
        est_sys.GetInputPort("state").FixValue(ctx, np.r_[X[k], Y[k]])
        ctx.SetDiscreteState(est_sys.EvalUniquePeriodicDiscreteUpdate(ctx))
        est.update(Phi[k], Y[k])
    np.testing.assert_array_equal(ctx.get_discrete_state(0).get_value(), est.state_vector())
    np.testing.assert_allclose(est_sys.GetOutputPort("alpha_mean").Eval(ctx), est.mean.reshape(-1),
                               rtol=1e-9, atol=1e-12)


def test_replay_equals_hand_written_loop():
    model, (X, Y) = _model(), _data(n=25)
    Phi = model.features.batch(X)
    res = replay(model, [(X, Y, "a")])[0]
    mean, var = np.empty_like(Y), np.empty_like(Y)
    for k in range(len(X)):  # prediction k from the closed-form posterior of samples 0..k-1
        for j in range(D):
            mu, C = _textbook(model.prior_mean[j], model.prior_cov[j], model.noise_var[j], Phi[:k], Y[:k, j])
            mean[k, j] = Phi[k] @ mu
            var[k, j] = Phi[k] @ C @ Phi[k] + model.noise_var[j]
    np.testing.assert_allclose(res.mean, mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(res.var, var, rtol=1e-7)
    err = Y - mean
    assert res.label == "a" and res.n == 25
    assert res.rmse == pytest.approx(np.sqrt(np.mean(err ** 2)), rel=1e-9)
    assert res.coverage_2sigma == pytest.approx(np.mean(np.abs(err) <= 2 * np.sqrt(var)), abs=1e-12)
    # the prequential log score is the task's log evidence under the prior (chain rule)
    from scipy.stats import multivariate_normal
    ev = sum(multivariate_normal.logpdf(Y[:, j], Phi @ model.prior_mean[j],
                                        Phi @ model.prior_cov[j] @ Phi.T + model.noise_var[j] * np.eye(25))
             for j in range(D))
    assert res.log_score == pytest.approx(ev, rel=1e-8)
