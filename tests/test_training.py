"""meta_train: improves its objective, reproducible, correct units, ALPaCA sizing, method specifics."""

import math

import numpy as np
import pytest
import torch

from metampc_drake.learning.checkpoint import feature_model_from_checkpoint, load_checkpoint, save_checkpoint
from metampc_drake.learning.training import meta_train

TS = 0.2
THETAS = (0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6)


def mountain_car_tasks(n=25, seed=0):
    """Residual tasks y = −Ts·cos(3p)·θ1 + w, w ~ N(0, 0.001²), p ∈ [−1.2, 0.6] (paper §4.1)."""
    rs = np.random.default_rng(seed)
    tasks = []
    for th in THETAS:
        p = np.sort(rs.uniform(-1.2, 0.6, n))
        tasks.append((p[:, None], -TS * np.cos(3 * p) * th + 1e-3 * rs.standard_normal(n), th))
    return tasks


def _same(a, b, skip=("seconds",)):
    if torch.is_tensor(a):
        return torch.is_tensor(b) and torch.equal(a, b)
    if isinstance(a, dict):
        return set(a) == set(b) and all(_same(a[k], b[k]) for k in a if k not in skip)
    if isinstance(a, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


@pytest.fixture(scope="module")
def mmpc_run():
    tasks = mountain_car_tasks()
    return tasks, meta_train(tasks, "mmpc", num_features=4, seed=0, max_steps=300, lr=0.03, progress=False)


def test_mmpc_improves_objective_and_is_valid(mmpc_run, tmp_path):
    tasks, ck = mmpc_run
    tr = ck["training"]
    assert tr["final_loss"] < tr["initial_loss"] - 50
    assert tr["steps"] > 0 and tr["param_count"] == 4 * 1 + 2 + 1
    assert ck["method"] == "mmpc" and ck["basis"]["kind"] == "sor" and ck["num_features"] == 4
    assert tr["tasks"]["labels"] == list(THETAS) and tr["tasks"]["count"] == 7
    assert "task-moments" in ck["prior"]["rule"]
    # loadable and usable at run time; the online prior mean predicts the average task
    back = load_checkpoint(save_checkpoint(ck, tmp_path / "mmpc.pt"))
    fm = feature_model_from_checkpoint(back)
    p = np.linspace(-1.2, 0.6, 50)
    pred = fm.features.batch(p[:, None]) @ fm.prior_mean[0]
    assert np.sqrt(np.mean((pred - (-TS * np.cos(3 * p) * np.mean(THETAS))) ** 2)) < 0.01


def test_mmpc_bit_for_bit_reproducible(mmpc_run):
    tasks, ck = mmpc_run
    again = meta_train(tasks, "mmpc", num_features=4, seed=0, max_steps=300, lr=0.03, progress=False)
    assert _same(ck, again)


def test_checkpoint_is_in_original_units(mmpc_run):
    """Task posteriors recomputed in raw units from the checkpoint alone equal the stored ones."""
    tasks, ck = mmpc_run
    fm = feature_model_from_checkpoint(ck)
    bp_cov = ck["training"]["basis_prior"]["cov"][0].numpy()
    s2 = float(ck["noise_var"][0])
    P = np.linalg.inv(bp_cov)
    means = []
    for X, y, _ in tasks:
        Phi = fm.features.batch(X)
        Sm = np.linalg.inv(P + Phi.T @ Phi / s2)
        means.append(Sm @ (Phi.T @ y / s2))
    np.testing.assert_allclose(np.array(means), ck["training"]["task_posterior_means"][:, 0].numpy(), rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(fm.prior_mean[0], np.mean(means, 0), rtol=1e-5, atol=1e-8)


def test_mmpc_invariant_to_affine_rescaling():
    """Inputs ×1000 + 5 and outputs ×0.01: same fit, parameters mapped, loss shifted by N·log 0.01."""
    tasks = mountain_car_tasks(n=15)
    kw = dict(num_features=3, seed=0, max_steps=150, lr=0.03, progress=False)
    a = meta_train(tasks, "mmpc", **kw)
    scaled = [(1000 * X + 5, 0.01 * y, lab) for X, y, lab in tasks]
    b = meta_train(scaled, "mmpc", **kw)
    np.testing.assert_allclose(b["basis"]["Z"].numpy(), 1000 * a["basis"]["Z"].numpy() + 5, rtol=1e-6)
    assert b["basis"]["lengthscale"] == pytest.approx(1000 * a["basis"]["lengthscale"], rel=1e-6)
    np.testing.assert_allclose(b["noise_var"].numpy(), 1e-4 * a["noise_var"].numpy(), rtol=1e-6)
    np.testing.assert_allclose(b["prior"]["mean"].numpy(), 0.01 * a["prior"]["mean"].numpy(), rtol=1e-6, atol=1e-12)
    N = sum(len(y) for _, y, _ in tasks)
    assert b["training"]["final_loss"] == pytest.approx(a["training"]["final_loss"] + N * math.log(0.01), rel=1e-6)


def test_alpaca_param_count_and_reproducibility():
    tasks = mountain_car_tasks(n=20)
    kw = dict(num_features=4, max_steps=40, progress=False)
    a = meta_train(tasks, "alpaca", seed=1, **kw)
    tr = a["training"]
    mmpc_count = 4 * 1 + 2 + 1
    assert tr["mmpc_param_count"] == mmpc_count
    ratio = tr["param_count"] / mmpc_count
    assert 100 / 1.5 <= ratio <= 100 * 1.5
    assert a["basis"]["kind"] == "neural" and len(a["basis"]["weights"]) == 3
    assert "ALPaCA" in a["prior"]["rule"]
    assert tr["final_loss"] < tr["initial_loss"]
    assert _same(a, meta_train(tasks, "alpaca", seed=1, **kw))
    c = meta_train(tasks, "alpaca", seed=2, **kw)
    assert not torch.equal(a["basis"]["weights"][0], c["basis"]["weights"][0])
    # explicit sizes are honoured
    d = meta_train(tasks, "alpaca", seed=1, hidden=[6], num_features=4, max_steps=2, progress=False)
    assert [w.shape[0] for w in d["basis"]["weights"]] == [6, 4]


@pytest.mark.slow
def test_cosine_recovers_frequency():
    tasks = mountain_car_tasks(n=20)
    ck = meta_train(tasks, "cosine", seed=0, Ts=TS, max_steps=2500, lr=0.02, progress=False, omega_init=2.0)
    assert abs(abs(ck["basis"]["omega"]) - 3.0) < 0.01
    assert ck["basis"]["Ts"] == TS and ck["num_features"] == 1
    assert ck["training"]["param_count"] == 3
    assert float(ck["prior"]["mean"][0, 0]) == pytest.approx(np.mean(THETAS), abs=0.01)
    assert 1e-7 < float(ck["noise_var"][0]) < 1e-5


def test_mmpc_gp_fixes_inducing_points_at_quantiles():
    tasks = mountain_car_tasks(n=20)
    ck = meta_train(tasks, "mmpc-gp", num_features=4, seed=0, max_steps=200, progress=False)
    allp = np.concatenate([X[:, 0] for X, _, _ in tasks])
    np.testing.assert_allclose(ck["basis"]["Z"][:, 0].numpy(), np.quantile(allp, (np.arange(4) + 0.5) / 4), rtol=1e-12, atol=1e-12)
    assert ck["training"]["param_count"] == 3
    assert ck["training"]["final_loss"] < ck["training"]["initial_loss"]
    assert "exact GP" in ck["training"]["objective"]


def test_multi_output_tire_like_tasks():
    """Two outputs (front and rear tire) on a shared 1-D slip input, different scales."""
    s = np.linspace(-0.3, 0.3, 30)
    tasks = []
    for B, C, D in ((3.3, 1.06, 0.2), (3.6, 1.17, 0.25), (4.9, 1.59, 0.3)):
        F = D * np.sin(C * np.arctan(B * s))
        tasks.append((s[:, None], np.stack([1.2 * F, F], 1)))
    ck = meta_train(tasks, "mmpc", num_features=5, system="race-car", max_steps=100, progress=False)
    assert ck["output_dim"] == 2 and ck["prior"]["mean"].shape == (2, 5) and ck["prior"]["cov"].shape == (2, 5, 5)
    assert ck["noise_var"].shape == (2,) and ck["training"]["param_count"] == 5 + 2 + 2
    fm = feature_model_from_checkpoint(ck)
    assert fm.output_dim == 2


def test_progress_bar_can_be_shown(capsys):
    meta_train(mountain_car_tasks(n=5), "mmpc", num_features=2, max_steps=3, progress=True)
    assert "meta-train mmpc" in capsys.readouterr().err


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown method"):
        meta_train(mountain_car_tasks(n=5), "nope")
    with pytest.raises(ValueError, match="1-D input"):
        meta_train([(np.zeros((4, 2)), np.zeros(4))], "cosine", progress=False)
