"""The cautious MPCC (control/mpcc/cautious.py): its tightenings against independent truths (a
simulated double integrator, sampled tire weights, finite differences of the learned curve) and
the program that takes them."""

from __future__ import annotations

import numpy as np
import pytest

from metampc_drake.control.mpcc import MpccSettings, cautious
from metampc_drake.control.mpcc.guesses import caution
from metampc_drake.data import SHIPPED, data_path
from metampc_drake.experiments.race import make_controller
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
from metampc_drake.models import tires as tr
from metampc_drake.models.race_car import PAPER_PARAMS
from metampc_drake.models.track import Track


@pytest.fixture(scope="module")
def model():
    return feature_model_from_checkpoint(str(data_path(SHIPPED["race-car"]["mmpc"])))


def test_band_tightening_is_the_drift_of_a_held_force_error():
    """d_k equals the position of a double integrator (mass m) driven by the force κσ_j held over
    stage j, integrated exactly interval by interval; capped at ``cap``."""
    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.0, 0.05, 25)
    Ts, m, kappa = 1 / 30, PAPER_PARAMS.m, 1.5
    pos, vel, drift = 0.0, 0.0, []
    for s in sigma:
        a = kappa * s / m
        pos, vel = pos + vel * Ts + 0.5 * a * Ts * Ts, vel + a * Ts
        drift.append(pos)
    np.testing.assert_allclose(cautious.band_tightening(sigma, Ts, m, kappa, np.inf), drift, rtol=1e-12)
    capped = cautious.band_tightening(sigma, Ts, m, kappa, 0.02)
    np.testing.assert_allclose(capped, np.minimum(drift, 0.02), rtol=1e-12)
    assert np.all(cautious.band_tightening(np.zeros(25), Ts, m, kappa, 0.02) == 0.0)


def test_force_std_is_the_spread_of_sampled_curves(model):
    """σ_F(s) = sqrt(φᵀΣφ): the standard deviation of φ(s)ᵀα over α ~ N(μ, Σ) (sampled)."""
    mean, cov = model.prior_mean[1], model.prior_cov[1]
    s = np.array([-0.4, -0.1, 0.0, 0.25, 0.4])
    alpha = np.random.default_rng(1).multivariate_normal(mean, cov, size=200_000)
    forces = model.features.batch(s[:, None]) @ alpha.T  # (5, samples)
    np.testing.assert_allclose(cautious.force_std(model.features, cov, s), forces.std(axis=1), rtol=1e-2)


def test_slip_tightening_is_the_force_uncertainty_on_the_initial_slope(model):
    """s_max − κ σ_F(±s_max) / F̂'(0) with the slope from a finite difference of the learned curve;
    never below s_max / 2; unchanged without uncertainty."""
    mean, cov = model.prior_mean[1], model.prior_cov[1]
    feats = model.features
    h = 1e-6
    slope = float((feats.batch(np.array([[h]])) - feats.batch(np.array([[-h]])))[0] @ mean) / (2 * h)
    sigma = max(cautious.force_std(feats, cov, [-0.4, 0.4]))
    for kappa in (0.5, 1.0):
        want = max(0.4 - kappa * sigma / slope, 0.2)
        assert cautious.slip_tightening(feats, mean, cov, 0.4, kappa) == pytest.approx(want, rel=1e-7)
    assert cautious.slip_tightening(feats, mean, 100 * cov, 0.4, 1.0) == 0.2
    assert cautious.slip_tightening(feats, mean, 0 * cov, 0.4, 1.0) == 0.4


def test_a_cautious_mpcc_is_prepared_with_the_tightened_slip_bound_and_band(model):
    """With the covariance set, a solve is prepared with :func:`caution`'s slip bound and per-stage
    band; without it (or with κ = 0) the preparation is that of the plain MPCC."""
    track = Track.paper()
    tires = tr.base_tire_pair()
    settings = MpccSettings().replace(solver="rti", horizon=12, cautious=1.0, bounds={"slip_max": 0.4})
    mpcc, alpha = make_controller("mmpc", track, tires, settings=settings, model=model)
    plain, _ = make_controller("mmpc", track, tires, settings=settings.replace(cautious=0.0), model=model)
    assert mpcc.uses_alpha_cov and not plain.uses_alpha_cov
    cov = np.concatenate([c.ravel() for c in model.prior_cov])
    p = track.position(0.3)
    x0 = np.array([p[0], p[1], float(track.heading(0.3)), 1.5, 0.0, 0.0])
    z = mpcc.cold_start(x0, alpha)
    z_plain = z.copy()
    prep_plain = plain.prepare(z_plain, x0, float(z[mpcc.layout.ith[0]]), np.zeros(2), alpha)
    prep_none = mpcc.prepare(z.copy(), x0, float(z[mpcc.layout.ith[0]]), np.zeros(2), alpha)
    np.testing.assert_array_equal(prep_none.linearization.ub, prep_plain.linearization.ub)
    mpcc.set_alpha_cov(cov)
    zz = z.copy()
    prep = mpcc.prepare(zz, x0, float(z[mpcc.layout.ith[0]]), np.zeros(2), alpha)
    bound, margin = caution(mpcc.settings, mpcc.model, mpcc.states_of(zz), mpcc.inputs_of(zz), alpha, mpcc.alpha_cov,
                            mpcc.band_margin)
    np.testing.assert_array_equal(prep.slip_bound, bound)
    assert np.all(bound < 0.4) and np.all(bound >= 0.2)
    np.testing.assert_array_equal(prep.band_margin, margin)
    extra = margin - mpcc.band_margin
    assert np.all(np.diff(extra) >= 0) and extra[-1] > 0 and np.all(extra <= settings.cautious_cap)
    np.testing.assert_allclose(prep.linearization.ub[:, 0], prep_plain.linearization.ub[:, 0] - extra, atol=1e-12)
    sol, _ = mpcc.solve(x0, alpha)
    assert sol.success
    with pytest.raises(ValueError, match="alpha_cov"):
        mpcc.set_alpha_cov(cov[:-1])
    with pytest.raises(ValueError, match="cautious"):
        MpccSettings(cautious=-1.0)
