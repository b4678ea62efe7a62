"""Mountain-car Drake systems (plant, BLR estimator, MPC problem and controller, diagram) checked
against independent truths: the closed-form dynamics of paper §4.1, features evaluated by hand from
the checkpoint numbers, batch BLR on the same data, and re-solves of the same program.

Every random draw is seeded; every simulation uses a fixed noise seed.
"""

import numpy as np
import pytest
import torch
from pydrake.systems.analysis import Simulator

from metampc_drake.learning import blr
from metampc_drake.builders import build_mountain_car_diagram, mountain_car_observation, perfect_model
from metampc_drake.cli import data_path
from metampc_drake.control.mountain_car_mpc import MountainCarMpc, MpcSolution
from metampc_drake.experiments import mountain_car as exp
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
from metampc_drake.learning.featuremap import CosineFeatures
from metampc_drake.models import mountain_car as mc
from metampc_drake.systems.blr_estimator import STATS as EST_STATS
from metampc_drake.systems.blr_estimator import BlrEstimator
from metampc_drake.systems.mountain_car import MountainCarPlant
from metampc_drake.systems.mpc_controller import STATS as MPC_STATS
from metampc_drake.systems.mpc_controller import MpcController

# constants of paper §4.1, written out here rather than imported, so that the tests pin them
TS, THETA2, SIGMA_W = 0.2, 0.3, 0.001
P_GOAL = np.pi / 6
CKPT = data_path("mountain_car_mmpc.pt")
#: the MPC sets SNOPT's "Major feasibility tolerance" to 1e-9, so plans meet the model to well below this
PLAN_TOL = 1e-6

# numpy flags "invalid value" when it broadcasts a pydrake symbolic Variable against a float array
# (it happens while MountainCarMpc builds its constraints); the results are checked explicitly here
pytestmark = [
    pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning:metampc_drake.learning.featuremap"),
    pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning:metampc_drake.control.mountain_car_mpc"),
]


# ----------------------------------------------------------------------------- independent truths

def closed_form_step(x, u, theta1, w=0.0):
    """p⁺ = p + Ts v, v⁺ = v − Ts cos(3p) θ1 + Ts u θ2 + σ_w w (w a unit-normal sample)."""
    p, v = x
    return np.array([p + TS * v, v - TS * np.cos(3 * p) * theta1 + TS * u * THETA2 + SIGMA_W * w])


def shipped_raw():
    return torch.load(CKPT, map_location="cpu", weights_only=True)


def sor_phi_by_hand(p):
    """SoR features of the shipped checkpoint, φ_i(p) = s² exp(−(p − z_i)²/(2ℓ²)), from its raw numbers."""
    raw = shipped_raw()
    Z = raw["basis"]["Z"].numpy()[:, 0]
    ell, s2 = float(raw["basis"]["lengthscale"]), float(raw["basis"]["outputscale"])
    return s2 * np.exp(-((p - Z) ** 2) / (2 * ell**2))


def textbook_posterior(mu, S, s2, Phi, y):
    """Σ_m = (Σ_p⁻¹ + ΦᵀΦ/σ²)⁻¹, μ_m = Σ_m(Σ_p⁻¹μ_p + Φᵀy/σ²) with plain inverses."""
    P = np.linalg.inv(S) + Phi.T @ Phi / s2
    C = np.linalg.inv(P)
    return C @ (np.linalg.solve(S, mu) + Phi.T @ y / s2), C


@pytest.fixture(scope="module")
def shipped_model():
    return feature_model_from_checkpoint(CKPT)


def ports(system, kind):
    n = system.num_input_ports() if kind == "in" else system.num_output_ports()
    get = system.get_input_port if kind == "in" else system.get_output_port
    return {get(i).get_name(): get(i).size() for i in range(n)}


# ----------------------------------------------------------------------------- plant

def test_plant_ports_parameter_and_period():
    plant = MountainCarPlant(theta1=0.65)
    assert ports(plant, "in") == {"u": 1, "process_noise": 1}
    assert ports(plant, "out") == {"state": 2}
    ctx = plant.CreateDefaultContext()
    assert ctx.num_numeric_parameter_groups() == 1
    np.testing.assert_array_equal(ctx.get_numeric_parameter(plant.theta_index).get_value(), [0.65, THETA2, SIGMA_W])
    np.testing.assert_array_equal(ctx.get_discrete_state_vector().get_value(), [-0.5, 0.0])
    attr = plant.GetUniquePeriodicDiscreteUpdateAttribute()
    assert attr.period_sec() == pytest.approx(TS) and attr.offset_sec() == 0.0
    plant.set_theta1(ctx, 1.3)
    np.testing.assert_array_equal(ctx.get_numeric_parameter(plant.theta_index).get_value(), [1.3, THETA2, SIGMA_W])


@pytest.mark.parametrize("theta1", [0.3, 0.9, 1.3])
def test_plant_update_matches_closed_form_with_noise(theta1):
    rng = np.random.default_rng(1)
    plant = MountainCarPlant(theta1=0.5)
    ctx = plant.CreateDefaultContext()
    plant.set_theta1(ctx, theta1)
    for _ in range(5):
        x = rng.uniform([-1.2, -0.07], [0.5, 0.07])
        u, w = rng.uniform(-1, 1), rng.standard_normal()
        ctx.SetDiscreteState(x)
        plant.get_input_port(0).FixValue(ctx, [u])
        plant.GetInputPort("process_noise").FixValue(ctx, [w])
        x_next = plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(0).get_value()
        np.testing.assert_allclose(x_next, closed_form_step(x, u, theta1, w), rtol=0, atol=1e-15)
        assert x_next[1] - closed_form_step(x, u, theta1)[1] == pytest.approx(SIGMA_W * w, rel=1e-6)


def test_plant_without_noise_input_is_noise_free():
    plant = MountainCarPlant(theta1=0.9)
    ctx = plant.CreateDefaultContext()
    x = np.array([-0.3, 0.02])
    ctx.SetDiscreteState(x)
    plant.get_input_port(0).FixValue(ctx, [0.7])
    assert not plant.GetInputPort("process_noise").HasValue(ctx)
    x_next = plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(0).get_value()
    np.testing.assert_allclose(x_next, closed_form_step(x, 0.7, 0.9), rtol=0, atol=1e-15)
    # σ_w from the parameter really scales the sample: zero σ_w with a huge sample is noise-free too
    plant.GetInputPort("process_noise").FixValue(ctx, [1e6])
    ctx.get_mutable_numeric_parameter(plant.theta_index).SetAtIndex(2, 0.0)
    x_next0 = plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(0).get_value()
    np.testing.assert_allclose(x_next0, closed_form_step(x, 0.7, 0.9), rtol=0, atol=1e-15)


# ----------------------------------------------------------------------------- estimator

def make_estimator(model):
    return BlrEstimator(model, mountain_car_observation, nx=2, nu=1, period=TS, offset=TS / 3)


def est_moments(est, ctx, E):
    mean = est.GetOutputPort("alpha_mean").Eval(ctx)
    cov = est.GetOutputPort("alpha_cov").Eval(ctx).reshape(E, E)
    return mean, cov


def est_step(est, ctx, x, u):
    est.GetInputPort("state").FixValue(ctx, np.asarray(x, float))
    est.GetInputPort("control").FixValue(ctx, np.atleast_1d(np.asarray(u, float)))
    ctx.SetDiscreteState(est.EvalUniquePeriodicDiscreteUpdate(ctx))


def est_stats(est, ctx):
    return dict(zip(EST_STATS, est.GetOutputPort("estimator_stats").Eval(ctx)))


def test_estimator_ports_and_prior(shipped_model):
    est = make_estimator(shipped_model)
    E = 4
    assert ports(est, "in") == {"state": 2, "control": 1}
    assert ports(est, "out") == {"alpha_mean": E, "alpha_cov": E * E, "estimator_stats": len(EST_STATS)}
    attr = est.GetUniquePeriodicDiscreteUpdateAttribute()
    assert attr.period_sec() == pytest.approx(TS) and attr.offset_sec() == pytest.approx(TS / 3)
    ctx = est.CreateDefaultContext()
    assert ctx.num_numeric_parameter_groups() == 0
    mean, cov = est_moments(est, ctx, E)
    raw = shipped_raw()
    prior_cov = raw["prior"]["cov"].numpy()[0]
    # the estimator stores the prior in information form: the round trip costs ~cond(Σ_p)·eps
    rtol = 10 * np.linalg.cond(prior_cov) * np.finfo(float).eps
    np.testing.assert_allclose(mean, raw["prior"]["mean"].numpy()[0], rtol=rtol, atol=1e-12)
    np.testing.assert_allclose(cov, prior_cov, rtol=max(rtol, 1e-7), atol=1e-12)


def test_estimator_single_update_equals_batch_blr(shipped_model):
    est = make_estimator(shipped_model)
    E = 4
    ctx = est.CreateDefaultContext()
    x_prev, u = np.array([-0.45, 0.01]), 0.8
    x = closed_form_step(x_prev, u, 0.9, w=0.3)
    est.GetInputPort("state").FixValue(ctx, x_prev)
    est.GetInputPort("control").FixValue(ctx, [0.0])
    est.ExecuteInitializationEvents(ctx)  # remembers x_prev
    assert est_stats(est, ctx) == {"updates": 0, "rejected": 0, "resets": 0}
    est_step(est, ctx, x, u)
    assert est_stats(est, ctx) == {"updates": 1, "rejected": 0, "resets": 0}
    # the residual of §4.1 and the features of the checkpoint, computed by hand
    y = x[1] - x_prev[1] - TS * THETA2 * u
    phi = sor_phi_by_hand(x_prev[0])[None, :]
    raw = shipped_raw()
    mu_p, S_p = raw["prior"]["mean"].numpy()[0], raw["prior"]["cov"].numpy()[0]
    s2 = float(raw["noise_var"][0])
    mean_ref, cov_ref = blr.batch_posterior(mu_p, S_p, s2, phi, [y])
    mean, cov = est_moments(est, ctx, E)
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(cov, cov_ref, rtol=1e-6, atol=1e-12)
    # and with plain inverses, as a second implementation
    mean_tb, _ = textbook_posterior(mu_p, S_p, s2, phi, np.array([y]))
    np.testing.assert_allclose(mean, mean_tb, rtol=1e-6, atol=1e-8)
    # the update moved the estimate (the test would be empty otherwise)
    assert np.max(np.abs(mean - mu_p)) > 1e-3


def test_estimator_rejects_nan_measurement(shipped_model):
    est = make_estimator(shipped_model)
    E = 4
    ctx = est.CreateDefaultContext()
    x0 = np.array([-0.5, 0.0])
    est.GetInputPort("state").FixValue(ctx, x0)
    est.GetInputPort("control").FixValue(ctx, [0.0])
    est.ExecuteInitializationEvents(ctx)
    x1 = closed_form_step(x0, 1.0, 0.9)
    est_step(est, ctx, x1, 1.0)
    mean1, cov1 = est_moments(est, ctx, E)
    est_step(est, ctx, [np.nan, 0.01], 1.0)
    assert est_stats(est, ctx) == {"updates": 1, "rejected": 1, "resets": 0}
    mean2, cov2 = est_moments(est, ctx, E)
    np.testing.assert_array_equal(mean2, mean1)
    np.testing.assert_array_equal(cov2, cov1)
    # a NaN input is rejected the same way
    x2 = closed_form_step(x1, -1.0, 0.9)
    est_step(est, ctx, x2, -1.0)  # no valid x_prev after the NaN: nothing to pair with, nothing counted
    assert est_stats(est, ctx) == {"updates": 1, "rejected": 1, "resets": 0}
    est_step(est, ctx, closed_form_step(x2, 0.5, 0.9), np.nan)
    assert est_stats(est, ctx)["rejected"] == 2
    np.testing.assert_array_equal(est_moments(est, ctx, E)[0], mean1)


def test_estimator_sequence_equals_batch_blr(shipped_model):
    rng = np.random.default_rng(7)
    est = make_estimator(shipped_model)
    E = 4
    ctx = est.CreateDefaultContext()
    theta1 = 0.9
    x = np.array([-0.5, 0.0])
    est.GetInputPort("state").FixValue(ctx, x)
    est.GetInputPort("control").FixValue(ctx, [0.0])
    est.ExecuteInitializationEvents(ctx)
    P, Y = [], []
    for _ in range(30):
        u = rng.uniform(-1, 1)
        x_next = closed_form_step(x, u, theta1, rng.standard_normal())
        x_next[0] = np.clip(x_next[0], -1.2, 0.6)
        est_step(est, ctx, x_next, u)
        P.append(x[0])
        Y.append(x_next[1] - x[1] - TS * THETA2 * u)
        x = x_next
    assert est_stats(est, ctx) == {"updates": 30, "rejected": 0, "resets": 0}
    raw = shipped_raw()
    mu_p, S_p = raw["prior"]["mean"].numpy()[0], raw["prior"]["cov"].numpy()[0]
    Phi = np.stack([sor_phi_by_hand(p) for p in P])
    mean_ref, cov_ref = blr.batch_posterior(mu_p, S_p, float(raw["noise_var"][0]), Phi, np.array(Y))
    mean, cov = est_moments(est, ctx, E)
    np.testing.assert_allclose(mean, mean_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cov, cov_ref, rtol=1e-6, atol=1e-12)
    # the learned residual predicts the true one along the data (the estimate is meaningful)
    assert np.max(np.abs(Phi @ mean - mc.true_residual(np.array(P), theta1))) < 5e-3


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_estimator_rejects_overflowing_features():
    from metampc_drake.learning.featuremap import FeatureModel
    model = FeatureModel(CosineFeatures(3.0, 1e200), [[0.5]], [[[1.0]]], [1e-6])  # |φ| ~ 1e200: finite
    est = make_estimator(model)
    ctx = est.CreateDefaultContext()
    est.GetInputPort("state").FixValue(ctx, [-0.5, 0.0])
    est.GetInputPort("control").FixValue(ctx, [0.0])
    est.ExecuteInitializationEvents(ctx)
    est_step(est, ctx, [-0.5, 0.01], 0.0)
    assert est_stats(est, ctx) == {"updates": 0, "rejected": 1, "resets": 0}
    np.testing.assert_array_equal(est_moments(est, ctx, 1)[0], [0.5])


# ----------------------------------------------------------------------------- MPC problem

def plan_parts(problem, z):
    prog = problem.prog
    X = z[np.array(prog.FindDecisionVariableIndices(problem.X.ravel()))].reshape(problem.N + 1, 2)
    U = z[np.array(prog.FindDecisionVariableIndices(problem.U))]
    A = z[np.array(prog.FindDecisionVariableIndices(problem.alpha))]
    return X, U, A


def model_residuals(X, U, alpha, phi_fn):
    """Violations of p_{k+1} = p_k + Ts v_k and v_{k+1} = v_k + Ts θ2 u_k + φ(p_k)ᵀα."""
    rp = X[1:, 0] - X[:-1, 0] - TS * X[:-1, 1]
    rv = X[1:, 1] - X[:-1, 1] - TS * THETA2 * U - np.array([phi_fn(p) @ alpha for p in X[:-1, 0]])
    return np.abs(rp).max(), np.abs(rv).max()


def check_prediction_model(X, U, alpha, phi_fn, tol=PLAN_TOL):
    rp, rv = model_residuals(X, U, alpha, phi_fn)
    assert rp <= 1e-9  # linear equality: met to round-off
    assert rv <= tol


def alpha_box(problem):
    boxes = [b for b in problem.prog.bounding_box_constraints()
             if len(b.variables()) == problem.num_features
             and all(v.EqualTo(a) for v, a in zip(b.variables(), problem.alpha))]
    assert len(boxes) == 1
    return boxes[0].evaluator()


def test_mpc_plan_satisfies_prediction_model_sor(shipped_model):
    problem = MountainCarMpc(shipped_model.features, horizon=40)
    x0 = np.array([-0.5, 0.0])
    alpha = shipped_model.prior_mean[0]
    sol, z = problem.solve(x0, alpha)
    assert sol.success
    X, U, A = plan_parts(problem, z)
    np.testing.assert_allclose(X[0], x0, atol=1e-9)
    np.testing.assert_allclose(A, alpha, atol=1e-9)
    check_prediction_model(X, U, alpha, sor_phi_by_hand)
    assert np.all(np.abs(U) <= 1 + 1e-9)
    assert np.all(X[1:, 0] >= -1.2 - 1e-9)
    np.testing.assert_array_equal(sol.u, U[:1])
    np.testing.assert_array_equal(sol.U, U)
    np.testing.assert_array_equal(sol.X, X)


def test_mpc_plan_meets_model_to_1e_6_with_default_options(shipped_model):
    problem = MountainCarMpc(shipped_model.features, horizon=40)
    alpha = shipped_model.prior_mean[0]
    sol, z = problem.solve(np.array([-0.5, 0.0]), alpha)
    X, U, _ = plan_parts(problem, z)
    assert sol.success
    check_prediction_model(X, U, alpha, sor_phi_by_hand, tol=1e-6)


def test_mpc_plan_meets_model_tightly_with_tight_solver_tolerance(shipped_model):
    """The ~1e-6 residual is the solver's tolerance, not a modelling error: tighten it and it vanishes."""
    problem = MountainCarMpc(shipped_model.features, horizon=40)
    problem.set_solver_option("Major feasibility tolerance", 1e-10)
    alpha = shipped_model.prior_mean[0]
    sol, z = problem.solve(np.array([-0.5, 0.0]), alpha)
    X, U, _ = plan_parts(problem, z)
    assert sol.success
    check_prediction_model(X, U, alpha, sor_phi_by_hand, tol=1e-8)


def test_mpc_updates_bounds_in_place():
    phi = lambda p: np.array([-TS * np.cos(3 * p)])  # noqa: E731
    problem = MountainCarMpc(CosineFeatures(3.0, TS), horizon=40)
    prog = problem.prog
    n_vars, n_cons = prog.num_vars(), len(prog.GetAllConstraints())
    x0 = np.array([-0.5, 0.0])
    sol1, z1 = problem.solve(x0, [0.3])
    X1, U1, _ = plan_parts(problem, z1)
    check_prediction_model(X1, U1, np.array([0.3]), phi)
    np.testing.assert_array_equal(alpha_box(problem).lower_bound(), [0.3])
    np.testing.assert_array_equal(alpha_box(problem).upper_bound(), [0.3])
    x0b = np.array([-0.4, 0.01])
    sol2, z2 = problem.solve(x0b, [1.3])
    assert sol1.success and sol2.success
    assert problem.prog is prog and prog.num_vars() == n_vars and len(prog.GetAllConstraints()) == n_cons
    np.testing.assert_array_equal(alpha_box(problem).lower_bound(), [1.3])
    np.testing.assert_array_equal(alpha_box(problem).upper_bound(), [1.3])
    X2, U2, A2 = plan_parts(problem, z2)
    np.testing.assert_allclose(X2[0], x0b, atol=1e-9)
    np.testing.assert_allclose(A2, [1.3], atol=1e-9)
    check_prediction_model(X2, U2, np.array([1.3]), phi)
    assert np.all(np.abs(U2) <= 1 + 1e-9)
    assert np.max(np.abs(U2 - U1)) > 1e-2  # a different slope is a different plan
    # the in-place update leaves no stale state: a freshly built program gives the same plan
    fresh = MountainCarMpc(CosineFeatures(3.0, TS), horizon=40)
    sol3, z3 = fresh.solve(x0b, [1.3])
    np.testing.assert_allclose(plan_parts(fresh, z3)[1], U2, atol=1e-6)
    # and solving the first problem again reproduces the first plan
    _, z4 = problem.solve(x0, [0.3])
    np.testing.assert_allclose(plan_parts(problem, z4)[1], U1, atol=1e-6)


def test_mpc_shift_and_inputs_of():
    problem = MountainCarMpc(CosineFeatures(3.0, TS), horizon=6)
    rng = np.random.default_rng(3)
    z = rng.standard_normal(problem.num_vars)
    X, U, A = plan_parts(problem, z)
    X1, U1, A1 = plan_parts(problem, problem.shift(z))
    np.testing.assert_array_equal(U1, np.r_[U[1:], U[-1]])
    np.testing.assert_array_equal(X1, np.vstack([X[1:], X[-1:]]))
    np.testing.assert_array_equal(A1, A)
    np.testing.assert_array_equal(problem.inputs_of(z), U.reshape(-1, 1))
    np.testing.assert_array_equal(problem.safe_input(X[0]), [0.0])


# ----------------------------------------------------------------------------- MPC controller

def make_controller(horizon=8, features=None):
    problem = MountainCarMpc(features or CosineFeatures(3.0, TS), horizon=horizon)
    return problem, MpcController(problem, TS, offset=2 * TS / 3)


def ctrl_fix(ctrl, ctx, x, alpha):
    ctrl.GetInputPort("state").FixValue(ctx, np.asarray(x, float))
    ctrl.GetInputPort("alpha").FixValue(ctx, np.asarray(alpha, float))


def ctrl_stats(ctrl, ctx):
    return dict(zip(MPC_STATS, ctrl.GetOutputPort("solve_stats").Eval(ctx)))


def test_controller_ports(shipped_model):
    problem, ctrl = make_controller(horizon=10, features=shipped_model.features)
    assert ports(ctrl, "in") == {"state": 2, "alpha": 4}
    assert ports(ctrl, "out") == {"control": 1, "plan": problem.num_vars, "solve_stats": len(MPC_STATS),
                                  "predicted_states": 11 * 2}
    assert problem.num_vars == 11 * 2 + 10 + 4 + 10  # X, U, α, slacks
    attr = ctrl.GetUniquePeriodicDiscreteUpdateAttribute()
    assert attr.period_sec() == pytest.approx(TS) and attr.offset_sec() == pytest.approx(2 * TS / 3)
    assert ctrl.CreateDefaultContext().num_numeric_parameter_groups() == 0


def test_controller_update_applies_first_input_of_plan():
    problem, ctrl = make_controller(horizon=40)
    ctx = ctrl.CreateDefaultContext()
    x0, alpha = np.array([-0.5, 0.0]), np.array([0.9])
    ctrl_fix(ctrl, ctx, x0, alpha)
    values = ctrl.EvalUniquePeriodicDiscreteUpdate(ctx)
    u, plan = values.get_vector(0).get_value(), values.get_vector(1).get_value()
    X, U, A = plan_parts(problem, plan)
    assert u[0] == U[0]
    np.testing.assert_allclose(X[0], x0, atol=1e-9)
    check_prediction_model(X, U, alpha, lambda p: np.array([-TS * np.cos(3 * p)]))
    # the same as a direct (cold-start) solve of the problem
    sol, _ = problem.solve(x0, alpha, None)
    np.testing.assert_allclose(u, sol.u, atol=1e-9)
    assert abs(u[0]) > 0.1
    ctx.SetDiscreteState(values)
    # the predicted horizon port is the plan's states, starting at the measured state
    np.testing.assert_array_equal(ctrl.GetOutputPort("predicted_states").Eval(ctx).reshape(-1, 2), X)
    assert ctrl_stats(ctrl, ctx) | {"solve_ms": 0} == {"solve_ms": 0, "success": 1, "failures": 0, "solves": 1,
                                                       "consecutive_failures": 0, "iterations": sol.iterations}
    assert sol.iterations > 0
    np.testing.assert_array_equal(ctrl.GetOutputPort("control").Eval(ctx), u)
    # initialization computes the first input by the same rule
    ctx2 = ctrl.CreateDefaultContext()
    ctrl_fix(ctrl, ctx2, x0, alpha)
    ctrl.ExecuteInitializationEvents(ctx2)
    np.testing.assert_allclose(ctrl.GetOutputPort("control").Eval(ctx2), u, atol=1e-9)


def failing(problem, monkeypatch, fail_if):
    """Replace problem.solve by one that reports failure (with a garbage plan) when fail_if(call number)."""
    original = problem.solve
    calls = {"n": 0, "failed": 0}

    def solve(x0, alpha, guess=None):
        calls["n"] += 1
        if fail_if(calls["n"]):
            calls["failed"] += 1
            bad = np.full(problem.num_vars, 99.0)
            return MpcSolution(np.array([99.0]), np.full(problem.N, 99.0), np.full((problem.N + 1, 2), 99.0),
                               False, 0.5), bad
        return original(x0, alpha, guess)

    monkeypatch.setattr(problem, "solve", solve)
    return calls


def test_controller_failure_uses_shifted_plan_then_safe_input(monkeypatch):
    N = 6
    problem, ctrl = make_controller(horizon=N)
    fail = {"on": False}
    calls = failing(problem, monkeypatch, lambda n: fail["on"])
    ctx = ctrl.CreateDefaultContext()
    x0 = np.array([-0.5, 0.0])
    ctrl_fix(ctrl, ctx, x0, [0.9])

    def update():
        ctx.SetDiscreteState(ctrl.EvalUniquePeriodicDiscreteUpdate(ctx))
        return ctrl.GetOutputPort("control").Eval(ctx)[0], ctrl.GetOutputPort("plan").Eval(ctx).copy()

    u0, plan0 = update()
    _, U0, _ = plan_parts(problem, plan0)
    assert u0 == U0[0] and len(set(np.round(U0, 6))) > 1  # a plan with distinct inputs
    fail["on"] = True
    for j in range(1, N + 2):
        u, plan = update()
        s = ctrl_stats(ctrl, ctx)
        assert (s["success"], s["failures"], s["solves"], s["consecutive_failures"]) == (0, j, j + 1, j)
        assert not np.any(plan == 99.0)
        if j < N:
            assert u == U0[j]  # the shifted previous plan's next input
            np.testing.assert_array_equal(plan_parts(problem, plan)[1], np.r_[U0[j:], np.full(j, U0[-1])])
        else:
            assert u == 0.0  # the plan ran out: safe_input (coast)
    fail["on"] = False
    u, plan = update()
    s = ctrl_stats(ctrl, ctx)
    assert (s["success"], s["failures"], s["solves"], s["consecutive_failures"]) == (1, N + 1, N + 3, 0)
    assert u == plan_parts(problem, plan)[1][0] and u != 0.0
    assert calls == {"n": N + 3, "failed": N + 1}


def test_controller_failure_before_any_plan_and_nan_state(monkeypatch):
    problem, ctrl = make_controller(horizon=6)
    calls = failing(problem, monkeypatch, lambda n: n == 1)
    ctx = ctrl.CreateDefaultContext()
    ctrl_fix(ctrl, ctx, [-0.5, 0.0], [0.9])
    ctx.SetDiscreteState(ctrl.EvalUniquePeriodicDiscreteUpdate(ctx))
    assert ctrl.GetOutputPort("control").Eval(ctx)[0] == 0.0  # no plan yet: safe input
    assert ctrl_stats(ctrl, ctx)["failures"] == 1
    ctrl_fix(ctrl, ctx, [np.nan, 0.0], [0.9])  # a non-finite measurement is a failure without a solve
    ctx.SetDiscreteState(ctrl.EvalUniquePeriodicDiscreteUpdate(ctx))
    s = ctrl_stats(ctrl, ctx)
    assert (s["failures"], s["solves"], s["consecutive_failures"]) == (2, 2, 2)
    assert calls["n"] == 1


def test_closed_loop_with_injected_failures_reaches_goal(monkeypatch, shipped_model):
    original = MountainCarMpc.solve
    calls = {"n": 0, "failed": 0}

    def solve(self, x0, alpha, guess=None):
        calls["n"] += 1
        if calls["n"] % 3 == 0:
            calls["failed"] += 1
            return MpcSolution(np.array([99.0]), np.full(self.N, 99.0), np.full((self.N + 1, 2), 99.0),
                               False, 0.0), np.full(self.num_vars, 99.0)
        return original(self, x0, alpha, guess)

    monkeypatch.setattr(MountainCarMpc, "solve", solve)
    run = exp.simulate(0.9, shipped_model, learn=True, seed=0)
    assert run["steps"] is not None and run["steps"] <= exp.MAX_STEPS
    assert run["x"][-1, 0] >= P_GOAL and np.all(run["x"][:-1, 0] < P_GOAL)
    K = run["steps"]
    assert calls["failed"] >= 8
    # sample k was taken after the initialization solve and k periodic solves: (k+1)//3 failures
    k = np.arange(K)
    np.testing.assert_array_equal(run["solve_stats"][:, 2], (k + 1) // 3)
    np.testing.assert_array_equal(run["solve_stats"][:, 3], k + 1)
    np.testing.assert_array_equal(run["solve_stats"][:, 1], ((k + 1) % 3 != 0).astype(float))
    assert np.all(np.abs(run["u"]) <= 1 + 1e-9)


# ----------------------------------------------------------------------------- diagram

def test_diagram_named_systems(shipped_model):
    names = lambda b: {s.get_name() for s in b.diagram.GetSystems()}  # noqa: E731
    logs = {"log_state", "log_u", "log_solve_stats"}
    est_logs = {"log_alpha_mean", "log_alpha_cov", "log_estimator_stats"}
    b = build_mountain_car_diagram(0.9, shipped_model, learn=True, horizon=10)
    assert names(b) == {"plant", "mpc", "estimator", "process_noise"} | logs | est_logs
    assert b.diagram.get_name() == "mountain_car_mmpc"
    assert b.diagram.GetSubsystemByName("estimator") is b.estimator
    assert b.diagram.GetSubsystemByName("plant") is b.plant and b.diagram.GetSubsystemByName("mpc") is b.controller
    b = build_mountain_car_diagram(0.9, perfect_model(0.9), learn=False, noise=False, horizon=10)
    assert names(b) == {"plant", "mpc", "alpha"} | logs
    assert b.estimator is None and b.diagram.get_name() == "mountain_car_mpc"


def test_diagram_logs_are_aligned(shipped_model):
    theta1, K = 0.9, 12
    b = build_mountain_car_diagram(theta1, shipped_model, learn=True, noise=False)
    sim = Simulator(b.diagram)
    ctx = sim.get_mutable_context()
    sim.Initialize()
    ctrl_ctx = b.controller.GetMyContextFromRoot(ctx)
    problem = b.controller.problem
    plans = []
    for k in range(K + 1):
        sim.AdvanceTo(k * TS)
        plans.append(b.controller.GetOutputPort("plan").Eval(ctrl_ctx).copy())
    logs = {n: lg.FindLog(ctx) for n, lg in b.loggers.items()}
    np.testing.assert_allclose(logs["state"].sample_times(), TS * np.arange(K + 1), atol=1e-12)
    x = logs["state"].data().T
    u = logs["u"].data().T[:, 0]
    alpha = logs["alpha_mean"].data().T
    assert x.shape == (K + 1, 2) and alpha.shape == (K + 1, 4)
    np.testing.assert_array_equal(x[0], [-0.5, 0.0])
    # x_{k+1} = g(x_k, u_k) with the noise-free true dynamics
    for k in range(K):
        np.testing.assert_allclose(x[k + 1], closed_form_step(x[k], u[k], theta1), rtol=0, atol=1e-14)
    # α_k = batch BLR on the pairs 0..k-1 (α_0 the prior)
    raw = shipped_raw()
    mu_p, S_p, s2 = raw["prior"]["mean"].numpy()[0], raw["prior"]["cov"].numpy()[0], float(raw["noise_var"][0])
    y = x[1:, 1] - x[:-1, 1] - TS * THETA2 * u[:K]
    Phi = np.stack([sor_phi_by_hand(p) for p in x[:-1, 0]])
    for k in range(K + 1):
        ref, _ = blr.batch_posterior(mu_p, S_p, s2, Phi[:k], y[:k])
        np.testing.assert_allclose(alpha[k], ref, rtol=0, atol=1e-9)
    # u_k came from the plan solved at x_k with α_k
    for k in range(K + 1):
        X, U, A = plan_parts(problem, plans[k])
        np.testing.assert_allclose(X[0], x[k], atol=1e-9)
        np.testing.assert_allclose(A, alpha[k], atol=1e-9)
        assert U[0] == u[k]
    assert len(set(np.round(u, 6))) > 2 and np.max(np.abs(alpha[-1] - mu_p)) > 1e-3
    stats = logs["estimator_stats"].data().T
    np.testing.assert_array_equal(stats[:, 0], np.arange(K + 1))
    np.testing.assert_array_equal(stats[:, 1], 0)


# ----------------------------------------------------------------------------- system level

def test_mmpc_reaches_goal_on_test_slope(shipped_model):
    run = exp.simulate(0.9, shipped_model, learn=True, seed=100)
    assert run["steps"] is not None and run["steps"] <= exp.MAX_STEPS
    K = run["steps"]
    assert run["x"].shape == (K + 1, 2) and run["x"][K, 0] >= P_GOAL and np.all(run["x"][:K, 0] < P_GOAL)
    assert run["solve_stats"][-1, 2] == 0
    # online BLR learned the slope: along the trajectory the last estimate is within 0.005 of the true
    # residual (peak 0.18), where the meta-learned prior mean alone is off by ~0.09
    P = run["x"][:K, 0]
    Phi = np.stack([sor_phi_by_hand(p) for p in P])
    truth = mc.true_residual(P, 0.9)
    assert np.max(np.abs(Phi @ run["alpha_mean"][-1] - truth)) < 0.005
    assert np.max(np.abs(Phi @ run["alpha_mean"][0] - truth)) > 0.05


def test_simulation_is_deterministic_in_the_seed(shipped_model):
    a = exp.simulate(0.9, shipped_model, learn=True, seed=5, stop_at_goal=False, max_steps=30)
    b = exp.simulate(0.9, shipped_model, learn=True, seed=5, stop_at_goal=False, max_steps=30)
    c = exp.simulate(0.9, shipped_model, learn=True, seed=6, stop_at_goal=False, max_steps=30)
    assert a["x"].shape == (31, 2)
    np.testing.assert_array_equal(a["x"], b["x"])
    np.testing.assert_array_equal(a["u"], b["u"])
    np.testing.assert_array_equal(a["alpha_mean"], b["alpha_mean"])
    assert not np.array_equal(a["x"], c["x"])
    # the difference is process noise: a few σ_w, not a different trajectory from the first step
    assert 0 < np.max(np.abs(a["x"][1] - c["x"][1])) < 10 * SIGMA_W


@pytest.mark.parametrize("theta1", [0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.9, 1.3])
def test_perfect_model_mpc_reaches_goal(theta1):
    assert set(mc.TRAIN_THETA1) | set(mc.TEST_THETA1) == {0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.9, 1.3}
    run = exp.simulate(theta1, perfect_model(theta1), learn=False, seed=0)
    assert run["steps"] is not None and run["steps"] <= 40
    assert run["x"][-1, 0] >= P_GOAL and np.all(run["x"][:-1, 0] < P_GOAL)
    assert run["solve_stats"][-1, 2] == 0
