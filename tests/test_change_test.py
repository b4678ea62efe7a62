"""The BLR's change test (metampc_drake/change_test.py, blr.normalized_innovation): its innovation
against the predictive distribution, its false-alarm rate against χ², and in the tire estimator a
reset on a grip jump after which the estimate is the batch posterior of the samples since."""

import numpy as np
import pytest
from scipy.stats import binom

from metampc_drake.learning import blr
from metampc_drake.learning.change_test import ChangeTest
from metampc_drake.experiments.race_config import RaceConfig
from metampc_drake.learning.featuremap import FeatureModel, SoRFeatures
from metampc_drake.models import race_car as rc
from metampc_drake.models.race_car import PAPER_PARAMS as P
from metampc_drake.systems.blr_estimator import STATS
from metampc_drake.systems.tire_estimator import TireForceEstimator, tire_observation

DT = 1.0 / 120.0


def random_spd(rng, E):
    A = rng.normal(size=(E, E))
    return A @ A.T + E * np.eye(E)


def test_normalized_innovation_is_the_predictive_residual_over_its_variance():
    rng = np.random.default_rng(0)
    E, s2 = 5, 0.3
    mu_p, S_p = rng.normal(size=E), random_spd(rng, E)
    Phi, Y = rng.normal(size=(7, E)), rng.normal(size=7)
    state = blr.prior_info_vector(mu_p, S_p)
    for phi, y in zip(Phi, Y):
        state = blr.info_update(state, phi, y, s2)
    mean, cov = blr.batch_posterior(mu_p, S_p, s2, Phi, Y)
    phi, y = rng.normal(size=E), 1.7
    expected = (y - phi @ mean) ** 2 / (s2 + phi @ cov @ phi)
    assert blr.normalized_innovation(state, phi, y, s2) == pytest.approx(expected, rel=1e-10)


def test_false_alarms_at_the_declared_rate_when_the_model_holds():
    """Tasks drawn from the prior, Gaussian noise: ν² is χ²₁, and the test's statistic over
    disjoint windows exceeds its threshold with probability p (χ²_W)."""
    rng = np.random.default_rng(1)
    E, s2, test = 4, 0.05, ChangeTest(window=6, false_alarm=0.02)
    prior = blr.prior_info_vector(np.zeros(E), np.eye(E))
    nis = []
    for _ in range(200):
        alpha, state = rng.normal(size=E), prior.copy()
        for _ in range(60):
            phi = rng.normal(size=E)
            y = phi @ alpha + rng.normal(scale=np.sqrt(s2))
            nis.append(blr.normalized_innovation(state, phi, y, s2))
            state = blr.info_update(state, phi, y, s2)
    nis = np.array(nis)
    assert np.mean(nis) == pytest.approx(1.0, abs=0.05)
    sums = nis.reshape(-1, test.window).sum(axis=1)  # 2000 disjoint windows
    lo, hi = binom.ppf([1e-4, 1 - 1e-4], sums.size, test.false_alarm)
    assert lo <= np.sum(sums > test.threshold) <= hi
    # the same statistic through push(): it fires exactly where the window's sum is over
    window, fired = test.initial_state(), []
    for v in nis[:600]:
        window, f = test.push(window, v)
        fired.append(f)
    k = int(np.argmax(fired)) if any(fired) else None
    first = next(i for i in range(test.window - 1, 600) if nis[i - test.window + 1:i + 1].sum() > test.threshold)
    assert k == first


def test_threshold_is_the_chi_square_quantile_and_bad_settings_are_refused():
    assert ChangeTest(6, 1e-3).threshold == pytest.approx(22.458, abs=1e-3)  # χ²₆ table, 0.999
    assert ChangeTest(1, 0.05).threshold == pytest.approx(3.8415, abs=1e-4)
    for bad in [dict(window=0), dict(window=2.5), dict(false_alarm=0.0), dict(false_alarm=1.0)]:
        with pytest.raises(ValueError, match="change test"):
            ChangeTest(**bad)
    with pytest.raises(ValueError, match="normalized innovation"):
        ChangeTest().push(ChangeTest().initial_state(), float("nan"))


# ----------------------------------------------------------------------------- in the estimator

E = 6
Z = np.linspace(-0.45, 0.45, E)[:, None]
NOISE_VAR = 1e-4


def features(s):
    return np.exp(-((s - Z[:, 0]) ** 2) / (2 * 0.15 ** 2))


def test_a_grip_jump_resets_the_task_whose_estimates_then_are_the_batch_posteriors_since():
    """The plant's tires are the feature model (F = Φ(s)ᵀα); after 60 noise-free steps the rear
    force is scaled by 0.64. No reset before the jump and one within a window after it (the
    rear's test fires); it resets the task, so from then on both tires' estimates are the batch
    posteriors, from the prior, of the samples since."""
    s = np.linspace(-0.5, 0.5, 201)
    Phi = np.stack([features(v) for v in s])
    alphas = [np.linalg.lstsq(Phi, 0.3 * np.sin(1.5 * np.arctan(4.0 * s)) * k, rcond=None)[0] for k in (1.0, 0.9)]
    model = FeatureModel(SoRFeatures(Z, 0.15, 1.0), np.zeros((2, E)), np.stack([np.eye(E)] * 2),
                         [NOISE_VAR, NOISE_VAR])
    test = ChangeTest(window=6, false_alarm=1e-6)
    est = TireForceEstimator(model, P, change_test=test)
    obs = tire_observation(P, DT)
    rng = np.random.default_rng(3)
    x = np.array([0.0, 0.0, 0.0, 1.5, 0.0, 0.0])
    ctx = est.CreateDefaultContext()
    est.GetInputPort("state").FixValue(ctx, x)
    est.GetInputPort("control").FixValue(ctx, np.zeros(2))
    est.ExecuteInitializationEvents(ctx)
    kept, everything, resets = [], [], []  # samples since the last reset, all samples
    for k in range(100):
        grip = 1.0 if k < 60 else 0.64
        tires = tuple((lambda a, g: (lambda v: g * float(features(float(v)) @ a)))(a, g)
                      for a, g in zip(alphas, (1.0, grip)))  # the rear tire's grip drops
        if k % 12 == 0:
            u = np.array([rng.uniform(0.1, 0.4), rng.uniform(-0.35, 0.35)])
        x_next = rc.rk4_step(x, u, DT, tires, P)
        est.GetInputPort("state").FixValue(ctx, x_next)
        est.GetInputPort("control").FixValue(ctx, u)
        before = dict(zip(STATS, est.GetOutputPort("estimator_stats").Eval(ctx)))["resets"]
        ctx.SetDiscreteState(est.EvalUniquePeriodicDiscreteUpdate(ctx))
        after = dict(zip(STATS, est.GetOutputPort("estimator_stats").Eval(ctx)))["resets"]
        m = obs(x, u, x_next)
        if after > before:
            resets.append((k, after - before))
            kept = []
        if m is not None:
            kept.append(m)
            everything.append(m)
        x = x_next
    assert len(resets) == 1 and 60 <= resets[0][0] <= 60 + test.window and resets[0][1] == 1
    mean = est.GetOutputPort("alpha_mean").Eval(ctx)
    assert len(kept) < len(everything)
    for d in range(2):  # the task changed: the front relearned too
        Phi_k = np.stack([features(z[d, 0]) for z, _ in kept])
        m_ref, _ = blr.batch_posterior(np.zeros(E), np.eye(E), NOISE_VAR, Phi_k, np.array([y[d] for _, y in kept]))
        np.testing.assert_allclose(mean[d * E:(d + 1) * E], m_ref, rtol=1e-6, atol=1e-8)


def test_race_config_turns_the_test_on_under_a_grip_change_only():
    assert RaceConfig().blr_change_test() is None
    assert RaceConfig(grip_change=0.64).blr_change_test() == ChangeTest(6, 1e-3)
    assert RaceConfig(grip_change=0.64, change_alarm=0.0).blr_change_test() is None
    assert RaceConfig(change_alarm=0.01).blr_change_test() == ChangeTest(6, 0.01)
    assert RaceConfig(grip_change=0.64).forgetting == 1.0
    with pytest.raises(ValueError, match="change_alarm"):
        RaceConfig(change_alarm=1.0)


def test_the_change_window_is_a_setting():
    """``change_window`` sets the χ² test's window: its threshold is scipy's χ²_W quantile at the
    false-alarm probability; ``--set change_window=W`` reaches it; outside 1..1000 it is refused
    naming the setting."""
    from scipy.stats import chi2

    from metampc_drake.cli import build_parser
    from metampc_drake.cli.race import race_config
    test = RaceConfig(grip_change=0.64, change_window=12).blr_change_test()
    assert test == ChangeTest(12, 1e-3) and test.threshold == pytest.approx(chi2.isf(1e-3, 12), rel=1e-12)
    assert RaceConfig().change_window == 6 and RaceConfig(grip_change=0.64).blr_change_test().window == 6
    config = race_config(build_parser().parse_args(["race", "--set", "change_window=12", "--grip-change", "0.64"]))
    assert config.blr_change_test() == test
    with pytest.raises(ValueError, match=r"change_window must be in 1..1000, got 0"):
        RaceConfig().set("change_window", "0")
