"""Meta-learning on a user's task data (issue 36 items 1-2): the minibatch ELBO's expectation and
gradient are the full ones (all batches enumerated), the per-dimension scaling round-trips into the
checkpoint's numpy features, the prior rule's criterion is the replay's log score, the linear
baseline is the tasks' least-squares fits, and on a task family with a known residual meta-test
beats both baselines on held-out tasks."""

import itertools
import json

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from metampc_drake.learning.baselines import fit_linear_baseline, linear_model
from metampc_drake.learning.bases import MetaModel, SoRBasis
from metampc_drake.learning.replay import replay
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
from metampc_drake.learning.objectives import mmpc_elbo, mmpc_elbo_minibatch
from metampc_drake.learning.priors import choose_prior, log_evidence, sufficient_stats, task_moments
from metampc_drake.learning.training import DATA_SETTINGS, holdout_split, meta_train


def _family(n, tasks, seed, d=3, D=2, outside=False):
    """y_d = θ_m1·sin(u_0 + A_d u_1) + θ_m2·u_2² A_d' + noise, inputs of spreads 0.01, 1, 30."""
    rng = np.random.default_rng(seed)
    spreads = np.array([0.01, 1.0, 30.0])[:d]
    out = []
    for m in range(tasks):
        th = rng.normal(1.0, 0.3, 2) * (1.6 if outside and m == tasks - 1 else 1.0)
        t = np.arange(n) * 0.05
        u = np.stack([np.sin(rng.uniform(0.2, 1.0) * t + rng.uniform(0, 6)) + 0.3 * rng.normal(size=n)
                      for _ in range(d)], 1)
        X = u * spreads
        Y = np.stack([th[0] * np.sin(u[:, 0] + (j + 1) * 0.5 * u[:, 1]) + th[1] * (j - 0.5) * u[:, 2] ** 2
                      for j in range(D)], 1) + 0.05 * rng.normal(size=(n, D))
        out.append((X, Y))
    return out


def _tiny_basis(seed=0, d=2, E=3):
    g = torch.Generator().manual_seed(seed)
    Z = torch.randn(E, d, generator=g, dtype=torch.float64)
    basis = SoRBasis(Z, lengthscale=0.9, outputscale=1.1, input_scale=torch.tensor([0.5, 2.0]), ard=True)
    model = MetaModel(basis, 2, 0.2)
    tasks = [(torch.randn(6, d, generator=g, dtype=torch.float64), torch.randn(6, 2, generator=g, dtype=torch.float64)),
             (torch.randn(5, d, generator=g, dtype=torch.float64), torch.randn(5, 2, generator=g, dtype=torch.float64))]
    return basis, model, tasks


def test_minibatch_elbo_expectation_and_gradient_are_the_full_ones():
    basis, model, tasks = _tiny_basis()
    params = [p for p in model.parameters() if p.requires_grad]
    full = mmpc_elbo(basis, model.noise_var, tasks)
    g_full = torch.autograd.grad(full, params)
    B = 2
    combos = [list(itertools.combinations(range(X.shape[0]), B)) for X, _ in tasks]
    vals, grads = [], []
    for c0 in combos[0]:
        for c1 in combos[1]:
            v = mmpc_elbo_minibatch(basis, model.noise_var, tasks, B, indices=[list(c0), list(c1)])
            vals.append(float(v.detach()))
            grads.append(torch.autograd.grad(v, params))
    assert np.mean(vals) == pytest.approx(float(full.detach()), rel=1e-10)
    assert np.std(vals) > 1e-3 * abs(float(full.detach()))  # a real estimator, not the full value every time
    for j, g in enumerate(g_full):
        mean_g = torch.stack([gr[j] for gr in grads]).mean(0)
        torch.testing.assert_close(mean_g, g, rtol=1e-7, atol=1e-9)
    # all rows: the full objective itself
    assert float(mmpc_elbo_minibatch(basis, model.noise_var, tasks, None).detach()) == pytest.approx(float(full.detach()), rel=1e-12)


def test_per_dimension_scaling_round_trips_into_the_checkpoint():
    tasks = _family(60, 3, seed=0)
    ck = meta_train(tasks, "mmpc", DATA_SETTINGS, num_features=6, max_steps=30, progress=False)
    ell = ck["basis"]["lengthscale"]
    assert torch.is_tensor(ell) and ell.shape == (3,)
    # one lengthscale per input in raw units: their ratios follow the inputs' 3000-fold spreads
    assert float(ell[2] / ell[0]) > 100
    X = np.vstack([X for X, _ in tasks])
    fm = feature_model_from_checkpoint(ck).features
    # the same map by hand from the checkpoint's raw numbers
    Z, s2 = ck["basis"]["Z"].numpy(), ck["basis"]["outputscale"]
    by_hand = s2 * np.exp(-0.5 * (((X[:, None, :] - Z[None]) / ell.numpy()) ** 2).sum(-1))
    np.testing.assert_allclose(fm.batch(X), by_hand, rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(np.array([fm(x) for x in X[:5]]), by_hand[:5], rtol=1e-12)


def test_per_dimension_basis_phi_equals_spec_features():
    basis, _, tasks = _tiny_basis()
    X = tasks[0][0] * torch.tensor([0.01, 50.0], dtype=torch.float64)
    from metampc_drake.learning.checkpoint import features_from_spec
    np.testing.assert_allclose(features_from_spec(basis.spec()).batch(X.numpy()), basis.phi(X).detach().numpy(),
                               rtol=1e-12)


def test_log_evidence_and_the_loto_criterion_are_the_replay_score():
    rng = np.random.default_rng(3)
    E, D, n = 3, 2, 25
    Phi = rng.normal(size=(n, E))
    Y = rng.normal(size=(n, D))
    mean = rng.normal(size=(D, E))
    Acov = rng.normal(size=(D, E, E))
    cov = Acov @ Acov.transpose(0, 2, 1) + 0.1 * np.eye(E)
    nv = np.array([0.3, 0.05])
    ev = log_evidence(sufficient_stats(Phi, Y), mean, cov, nv)
    truth = sum(multivariate_normal.logpdf(Y[:, j], Phi @ mean[j], Phi @ cov[j] @ Phi.T + nv[j] * np.eye(n))
                for j in range(D))
    assert ev == pytest.approx(truth, rel=1e-10)
    # the criterion's score of a left-out task is the log score of its replay under that prior
    from metampc_drake.learning.featuremap import FeatureModel, LinearFeatures
    lin = LinearFeatures(np.zeros(3), np.ones(3))
    tasks = _family(40, 3, seed=1)
    tasks = [(X, Y) for X, Y in tasks]
    means, covs, stats = [], [], []
    for X, Y in tasks:
        P = lin.batch(X)
        b = np.linalg.lstsq(P, Y, rcond=None)[0].T
        means.append(b)
        covs.append(np.stack([0.01 * np.linalg.inv(P.T @ P)] * 2))
        stats.append(sufficient_stats(P, Y))
    spread, floor, table = choose_prior(np.array(means), np.array(covs), stats, nv, spreads=[2.0], floors=[0.1])
    m_, c_ = task_moments(torch.tensor(np.array(means[1:])), torch.tensor(np.array(covs[1:])), 2.0, 0.1)
    r0 = replay(FeatureModel(lin, m_.numpy(), c_.numpy(), nv), [tasks[0]])[0]
    scores = []
    for m in range(3):
        keep = [i for i in range(3) if i != m]
        mm, cc = task_moments(torch.tensor(np.array(means)[keep]), torch.tensor(np.array(covs)[keep]), 2.0, 0.1)
        scores.append(replay(FeatureModel(lin, mm.numpy(), cc.numpy(), nv), [tasks[m]])[0].log_score)
    assert r0.log_score == pytest.approx(scores[0])
    assert table[0]["loto_log_evidence"] == pytest.approx(sum(scores), rel=1e-9)


def test_linear_baseline_is_the_tasks_least_squares_fits():
    tasks = _family(50, 3, seed=2)
    entry = fit_linear_baseline(tasks, spread=1.0, floor=0.0)
    fits = []
    for X, Y in tasks:
        A = np.hstack([X, np.ones((len(X), 1))])
        fits.append(np.linalg.lstsq(A, Y, rcond=None)[0])  # raw units, (d+1, D)
    model = linear_model(entry)
    # the prior mean's function is the average of the raw least-squares functions
    Xq = np.vstack([X for X, _ in tasks])
    avg = np.mean([np.hstack([Xq, np.ones((len(Xq), 1))]) @ f for f in fits], axis=0)
    np.testing.assert_allclose(model.features.batch(Xq) @ model.prior_mean.T, avg, rtol=1e-9, atol=1e-9)


def test_holdout_split_rule():
    tr, va = holdout_split(1000, 0.2, 10, seed=4, task_index=1)
    tr, va = tr.numpy(), va.numpy()
    assert len(va) == 200 and len(tr) == 800 and not set(tr) & set(va)
    blocks = sorted({int(i) // 100 for i in va})
    assert len(blocks) == 2 and all(set(range(b * 100, b * 100 + 100)) <= set(va) for b in blocks)  # contiguous
    again = holdout_split(1000, 0.2, 10, seed=4, task_index=1)[1].numpy()
    other = holdout_split(1000, 0.2, 10, seed=4, task_index=2)[1].numpy()
    np.testing.assert_array_equal(va, again)
    assert len(other) == 200
    assert len(holdout_split(3, 0.2, 10, 0, 0)[1]) == 1


@pytest.mark.parametrize("method", ["mmpc", "mmpc-gp", "alpaca"])
def test_meta_test_beats_both_baselines_on_held_out_tasks(method):
    """A task family whose residual is nonlinear in the inputs and varies between tasks: the
    meta-learned features with the online prior predict held-out tasks (one outside the range)
    better than online linear BLR with its own prior rule, and than no model."""
    train = _family(300, 4, seed=10)
    test = _family(300, 3, seed=11, outside=True)
    kw = dict(num_features=12, max_steps=300, progress=False, batch_size=100, gp_points=120)
    ck = meta_train(train, method, DATA_SETTINGS, **kw)
    res = replay(feature_model_from_checkpoint(ck), test)
    lin = replay(linear_model(ck["baselines"]["linear"]), test)
    zero = [float(np.sqrt(np.mean(Y ** 2))) for _, Y in test]
    mean = np.mean([r.rmse for r in res])
    assert mean < 0.8 * np.mean([r.rmse for r in lin]), (mean, [r.rmse for r in lin])
    assert mean < 0.5 * np.mean(zero)
    assert all(0.75 < r.coverage_2sigma <= 1.0 for r in res), [r.coverage_2sigma for r in res]
    info = ck["training"]
    assert info["holdout"]["best_step"] <= info["steps"]
    if method == "mmpc-gp":
        assert "120 rows" in info["objective"] and info["subsample"]["points_per_task"] == 120


def test_alpaca_prior_alone_is_sensible():
    """ALPaCA trained on empty contexts too: its prior predictive before any data is about the
    training outputs' size, not many times it (issue 36: 16.5 N against a force of a few N)."""
    train = _family(300, 4, seed=10)
    ck = meta_train(train, "alpaca", DATA_SETTINGS, num_features=12, max_steps=300, progress=False)
    model = feature_model_from_checkpoint(ck)
    X = np.vstack([X for X, _ in train])
    Y = np.vstack([Y for _, Y in train])
    prior_pred = model.features.batch(X) @ model.prior_mean.T
    assert np.sqrt(np.mean((Y - prior_pred) ** 2)) < np.sqrt(np.mean(Y ** 2))


def test_cli_meta_train_and_meta_test(tmp_path, capsys):
    from metampc_drake.cli import main
    from metampc_drake.learning.datasets import make_dataset, save_dataset
    def write(tasks, path):
        X = np.vstack([X for X, _ in tasks])
        Y = np.vstack([Y for _, Y in tasks])
        ids = np.concatenate([np.full(len(X), i) for i, (X, _) in enumerate(tasks)])
        save_dataset(make_dataset(X, Y, ids), path)
    write(_family(120, 3, seed=5), tmp_path / "train.npz")
    write(_family(80, 2, seed=6), tmp_path / "test.npz")
    ck = tmp_path / "m.pt"
    assert main(["meta-train", "--data", str(tmp_path / "train.npz"), "--method", "mmpc", "--features", "6",
                 "--out", str(ck), "--quiet", "--max-steps", "40"]) == 0
    out = capsys.readouterr().out
    assert "online prior: task-moments" in out and "held-out" in out
    js = tmp_path / "t.json"
    assert main(["meta-test", "--checkpoint", str(ck), "--data", str(tmp_path / "test.npz"), "--json", str(js),
                 "--plot", str(tmp_path / "t.png")]) == 0
    payload = json.loads(js.read_text())
    assert [set(t) >= {"task", "n", "rmse", "coverage_2sigma", "baseline_zero_rmse", "baseline_linear_rmse"}
            for t in payload["tasks"]] == [True, True]
    assert set(payload["mean"]) >= {"rmse", "baseline_zero_rmse", "baseline_linear_rmse"}
    assert payload["mean"]["rmse"] == pytest.approx(np.mean([t["rmse"] for t in payload["tasks"]]))
    assert "won" in capsys.readouterr().out
    assert (tmp_path / "t.png").stat().st_size > 1000


def test_cli_bad_data_exits_1_before_training(tmp_path, capsys):
    from metampc_drake.cli import main
    X = np.random.default_rng(0).normal(size=(20, 2))
    Y = X[:, :1].copy()
    Y[3] = np.nan
    np.savez(tmp_path / "bad.npz", x=X, y=Y, task=np.repeat([0, 1], 10))
    out = tmp_path / "m.pt"
    assert main(["meta-train", "--data", str(tmp_path / "bad.npz"), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "NaN" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    np.savez(tmp_path / "one.npz", x=X, y=X[:, :1], task=np.zeros(20, dtype=int))
    assert main(["meta-train", "--data", str(tmp_path / "one.npz"), "--out", str(out), "--quiet"]) == 1
    assert "one task only" in capsys.readouterr().err
    # usage errors: exit 2
    np.savez(tmp_path / "ok.npz", x=X, y=X[:, :1], task=np.repeat([0, 1], 10))
    assert main(["meta-train", "--data", str(tmp_path / "ok.npz"), "--method", "cosine", "--out", str(out)]) == 2
    assert main(["meta-train", "--data", str(tmp_path / "ok.npz"), "--system", "race-car", "--out", str(out)]) == 2
    csv = tmp_path / "d.csv"
    csv.write_text("task,a,b\n0,1,2\n0,2,3\n1,1,1\n1,3,3\n")
    assert main(["meta-train", "--data", str(csv), "--out", str(out)]) == 2  # no --inputs/--outputs


def test_per_dimension_features_take_autodiff_and_symbolic_inputs():
    """The MPC evaluates the features on AutoDiffXd and symbolic scalars: the per-dimension map gives
    the float values and the analytic derivative dφ_i/dx_j = −φ_i (x_j − z_ij)/ℓ_j²."""
    from pydrake.autodiffutils import AutoDiffXd
    from pydrake.symbolic import Variable
    from metampc_drake.learning.featuremap import SoRFeatures
    Z = np.array([[0.0, 1.0], [0.5, -2.0], [-0.3, 4.0]])
    ell = np.array([0.02, 3.0])
    fm = SoRFeatures(Z, ell, 1.7)
    x = np.array([0.01, 0.5])
    ad = np.array([AutoDiffXd(x[0], [1.0, 0.0]), AutoDiffXd(x[1], [0.0, 1.0])], dtype=object)
    out = fm(ad)
    phi = fm(x)
    np.testing.assert_allclose([v.value() for v in out], phi, rtol=1e-14)
    grad = np.array([v.derivatives() for v in out])
    np.testing.assert_allclose(grad, -phi[:, None] * (x - Z) / ell**2, rtol=1e-12)
    v = [Variable("a"), Variable("b")]
    sym = fm(np.array(v, dtype=object))
    env = {v[0]: x[0], v[1]: x[1]}
    np.testing.assert_allclose([e.Evaluate(env) for e in sym], phi, rtol=1e-13)
