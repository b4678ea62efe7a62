"""Grip change: the ground truth's grip-scaled weights, the tire-force prediction error and the
recovery time, against hand-computed values."""

from types import SimpleNamespace

import numpy as np
import pytest

from metampc_drake.analysis import metrics
from metampc_drake.learning.pacejka import PacejkaFeatures
from metampc_drake.models.tires import GripSchedule, PacejkaTire
from metampc_drake.systems.race_car import GripScaledWeights


def test_grip_scaled_weights_follow_the_schedule_at_the_current_progress():
    alpha0 = np.array([0.23, 0.2])
    system = GripScaledWeights(alpha0, GripSchedule(0.64, 0.5, 1.0), lap_length=10.0)
    context = system.CreateDefaultContext()
    for s, factor in ((0.0, 1.0), (4.99, 1.0), (5.0, 0.64), (9.99, 0.64)):
        system.get_input_port().FixValue(context, [s, s + 20.0])
        np.testing.assert_allclose(system.get_output_port().Eval(context), factor * alpha0, rtol=1e-15)


def _run(tire_f, tire_r, mu, t, grip):
    """A logged run of constant slips with the learned weights ``mu`` (T, 2, 1)."""
    s = np.array([0.05, -0.03])
    tire = np.column_stack([np.full_like(t, s[0]), np.full_like(t, s[1]),
                            grip * tire_f(s[0]), grip * tire_r(s[1]), grip])
    return {"t": t, "tire": tire, "t_alpha": t[::4], "alpha_mean": mu.reshape(len(t[::4]), 2)}


def test_tire_prediction_error_is_the_rms_of_the_force_errors_at_the_operating_point():
    front, rear = PacejkaTire(3.0, 1.2, 0.25), PacejkaTire(3.0, 1.2, 0.22)
    model = SimpleNamespace(output_dim=2, features=PacejkaFeatures(3.0, 1.2))  # Φ(s) = sin(C atan(Bs))
    t = np.arange(480) / 120.0
    grip = np.where(t < 2.0, 1.0, 0.64)
    n = len(t[::4])
    exact = np.tile([front.D, rear.D], (n, 1))
    # the true curve scaled by the grip in force: the exact weights are D·g
    g_alpha = np.where(t[::4] < 2.0, 1.0, 0.64)[:, None]
    run = _run(front, rear, exact * g_alpha, t, grip)
    np.testing.assert_allclose(metrics.tire_prediction_error(run, model), 0.0, atol=1e-15)
    # weights that ignore the change: after it (and a full window later) the error is
    # sqrt(((1−g)F_f)² + ((1−g)F_r)²)/2) with F the un-scaled forces at the slips
    run = _run(front, rear, exact, t, grip)
    err = metrics.tire_prediction_error(run, model, window=0.25)
    expected = np.sqrt(((0.36 * front(0.05)) ** 2 + (0.36 * rear(-0.03)) ** 2) / 2.0)
    late = run["t_alpha"] >= 2.25
    np.testing.assert_allclose(err[late], expected, rtol=1e-12)
    np.testing.assert_allclose(err[run["t_alpha"] < 2.0], 0.0, atol=1e-15)


def test_recovery_time_is_when_the_error_is_back_within_twice_its_pre_change_level():
    t = np.arange(0.0, 4.0, 1.0 / 120.0)
    grip = np.where(t < 2.0, 1.0, 0.64)
    run = {"t": t, "tire": np.column_stack([np.zeros((len(t), 4)), grip]),
           "state": np.zeros((len(t), 6)), "progress": np.zeros((len(t), 2)), "t_alpha": t[::4]}
    # an error of 1 before the change, 10 just after, decaying as 10·exp(−(t − 2)/0.2)
    ta = run["t_alpha"]
    err = np.where(ta < 2.0, 1.0, np.maximum(10.0 * np.exp(-(ta - 2.0) / 0.2), 0.5))
    track = SimpleNamespace(errors=lambda X, Y, s: (np.zeros_like(X), np.zeros_like(X)))
    out = metrics.grip_change_figures(run, track, GripSchedule.paper(), err)
    (event,) = out["changes"]
    assert event["t_s"] == pytest.approx(2.0) and event["grip_to"] == 0.64
    assert event["pre_error_N"] == 1.0 and event["peak_error_N"] == pytest.approx(10.0)
    # 10·exp(−τ/0.2) ≤ 2  ⇔  τ ≥ 0.2·ln 5 = 0.3219 s; the first 30 Hz sample after that
    first = ta[(ta >= 2.0) & (10.0 * np.exp(-(ta - 2.0) / 0.2) <= 2.0)][0] - 2.0
    assert event["recovery_s"] == pytest.approx(first, abs=1e-12)
    assert 0.3219 <= event["recovery_s"] < 0.3219 + 4 / 120 + 1e-9
