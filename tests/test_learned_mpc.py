"""The generic learned-residual MPC (metampc_drake.control.learned) against independent truths:
Drake's own equations of its plants, closed forms (RK4 of a linear system, finite-horizon LQR),
Drake's AutoDiffXd and finite differences for the analytic Jacobians, and the perfect model's
residual being zero."""

import math

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.examples import AcrobotPlant, PendulumPlant
from pydrake.systems.primitives import LinearSystem

from metampc_drake.builders.learned_mpc import build_learned_mpc_diagram
from metampc_drake.control.learned import (CompiledExpressions, LearnedResidualMpc, NominalDynamics, QuadraticCost,
                                           ResidualModel)
from metampc_drake.experiments.learned_mpc import simulate
from metampc_drake.learning import blr
from metampc_drake.learning.featuremap import FeatureModel, NeuralFeatures, SoRFeatures
from metampc_drake.systems.cart_pole import CartPoleTask, cart_pole_plant, task_context
from metampc_drake.systems.sampled_plant import SampledPlant

TASK = CartPoleTask(cart_payload=3.0, pole_payload=0.7, cart_damping=2.5, pole_damping=0.15)


@pytest.fixture(scope="module")
def cart_pole():
    plant = cart_pole_plant()
    context = task_context(plant, TASK)
    return plant, context, NominalDynamics.from_system(plant, 0.1, context=context)


def drake_derivatives(system, context, port, x, u):
    context.SetContinuousState(x)
    port.FixValue(context, u)
    return system.EvalTimeDerivatives(context).CopyToVector()


def test_cart_pole_model_is_drakes_multibody_plant(cart_pole):
    """ẋ of the symbolic model (manipulator equations, compiled) against the MultibodyPlant's own
    CalcTimeDerivatives (articulated-body algorithm) at random states and forces, with the task's
    payloads and friction set as the plant's parameters."""
    plant, context, model = cart_pole
    rng = np.random.default_rng(0)
    X, U = rng.uniform(-4, 4, (50, 4)), rng.uniform(-150, 150, (50, 1))
    f = model.derivatives(X, U)
    port = plant.get_actuation_input_port()
    for x, u, fk in zip(X, U, f):
        truth = drake_derivatives(plant, context, port, x, u)
        np.testing.assert_allclose(fk, truth, rtol=1e-12, atol=1e-12 * np.abs(truth).max())
    # the task's parameters matter: the file's own model differs
    default = NominalDynamics.from_system(plant, 0.1)
    assert np.abs(default.derivatives(X, U) - f).max() > 1.0


@pytest.mark.parametrize("plant_type", [PendulumPlant, AcrobotPlant])
def test_example_leaf_systems_are_drakes(plant_type):
    """pydrake.examples' Pendulum and Acrobot (LeafSystems, not multibody) through ToSymbolic."""
    plant = plant_type()
    model = NominalDynamics.from_system(plant, 0.02)
    context = plant.CreateDefaultContext()
    rng = np.random.default_rng(1)
    for _ in range(10):
        x, u = rng.uniform(-3, 3, model.nx), rng.uniform(-2, 2, model.nu)
        truth = drake_derivatives(plant, context, plant.get_input_port(0), x, u)
        np.testing.assert_allclose(model.derivatives(x[None], u[None])[0], truth, rtol=1e-12, atol=1e-12)


def test_rk4_of_a_linear_system_is_its_taylor_polynomial():
    """RK4 on ẋ = Ax + Bu with u held is x⁺ = Σ_{j≤4} (hA)^j/j! x + Σ_{1≤j≤4} h^j A^{j−1}/j! B u,
    and its Jacobians are those two matrices (substeps compose them)."""
    A = np.array([[0.0, 1.0, 0.0], [-2.0, -0.3, 1.0], [0.5, 0.0, -1.0]])
    B = np.array([[0.0], [1.0], [0.3]])
    h = 0.2
    model = NominalDynamics.from_function(lambda x, u: A @ x + B @ u, 3, 1, h)
    Ad = sum(np.linalg.matrix_power(h * A, j) / math.factorial(j) for j in range(5))
    Bd = sum(h**j * np.linalg.matrix_power(A, j - 1) / math.factorial(j) for j in range(1, 5)) @ B
    rng = np.random.default_rng(2)
    X, U = rng.normal(size=(7, 3)), rng.normal(size=(7, 1))
    F, FA, FB = model.batch(X, U, jacobian=True)
    np.testing.assert_allclose(F, X @ Ad.T + U @ Bd.T, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(FA, np.broadcast_to(Ad, FA.shape), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(FB, np.broadcast_to(Bd, FB.shape), rtol=1e-13, atol=1e-14)
    two = NominalDynamics.from_function(lambda x, u: A @ x + B @ u, 3, 1, 2 * h, substeps=2)
    F2, A2, B2 = two.batch(X, U, jacobian=True)
    np.testing.assert_allclose(F2, X @ (Ad @ Ad).T + U @ (Ad @ Bd + Bd).T, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(A2[0], Ad @ Ad, rtol=1e-12)
    np.testing.assert_allclose(B2[0], Ad @ Bd + Bd, rtol=1e-12)


def test_rk4_jacobians_are_drakes_autodiff(cart_pole):
    """∂F/∂(x, u) of the compiled RK4 step against RK4 run on the plant's ToAutoDiffXd()."""
    plant, context, model = cart_pole
    ad_plant = plant.ToAutoDiffXd()
    ad_context = ad_plant.CreateDefaultContext()
    ad_context.SetTimeStateAndParametersFrom(context)
    port = ad_plant.get_actuation_input_port()
    h = model.dt
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, u = rng.uniform(-3, 3, 4), rng.uniform(-100, 100, 1)
        v = InitializeAutoDiff(np.concatenate([x, u]))[:, 0]
        xa, ua = v[:4], v[4:]

        def f(y):
            ad_context.SetContinuousState(y)
            port.FixValue(ad_context, ua)
            return ad_plant.EvalTimeDerivatives(ad_context).CopyToVector()
        k1 = f(xa)
        k2 = f(xa + 0.5 * h * k1)
        k3 = f(xa + 0.5 * h * k2)
        k4 = f(xa + h * k3)
        step = xa + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        F, A, B = model.batch(x[None], u[None], jacobian=True)
        J = ExtractGradient(step)
        np.testing.assert_allclose(F[0], ExtractValue(step).ravel(), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(np.hstack([A[0], B[0]]), J, rtol=1e-10, atol=1e-10 * np.abs(J).max())


def test_perfect_model_residual_is_zero(cart_pole):
    """The sampled plant (RK4 on the MultibodyPlant's own derivatives) minus the perfect model
    (RK4 on the compiled symbolic model of the same task) is zero to round-off; against the
    model file's nominal model it is not."""
    plant, context, perfect = cart_pole
    sampled = SampledPlant(plant, 0.1, context=context)
    fz = lambda x, u: np.array([np.sin(x[1]), np.cos(x[1]), x[2], x[3], u[0]], dtype=object)
    Bd = np.array([[0.05, 0], [0, 0.05], [1, 0], [0, 1]])
    rng = np.random.default_rng(4)
    X = rng.uniform(-3, 3, (30, 4))
    U = rng.uniform(-150, 150, (30, 1))
    for model, zero in ((perfect, True), (NominalDynamics.from_system(plant, 0.1), False)):
        residual = ResidualModel(model, fz, Bd)
        y = np.array([residual.observe(x, u, sampled.transition(x, u))[1] for x, u in zip(X, U)])
        scale = np.abs(X).max()
        if zero:
            assert np.abs(y).max() < 1e-12 * scale
        else:
            assert np.abs(y).max() > 0.1


def test_sampled_discrete_plant_takes_one_update_per_period():
    """A discrete LinearSystem sampled at its own period: x⁺ = A x + B u exactly, and its
    symbolic model is the same update."""
    A, B = np.array([[1.0, 0.1], [-0.2, 0.9]]), np.array([[0.0], [0.5]])
    system = LinearSystem(A, B, np.eye(2), np.zeros((2, 1)), 0.1)
    plant = SampledPlant(system, 0.1)
    model = NominalDynamics.from_system(system, 0.1)
    x, u = np.array([0.3, -0.7]), np.array([1.5])
    np.testing.assert_allclose(plant.transition(x, u), A @ x + B @ u, rtol=1e-15, atol=1e-16)
    np.testing.assert_allclose(model.step(x, u), A @ x + B @ u, rtol=1e-15, atol=1e-15)
    with pytest.raises(ValueError, match="updates every"):
        NominalDynamics.from_system(system, 0.2)


def test_compiled_expressions_refuse_a_foreign_variable():
    import pydrake.symbolic as sym
    x, y = sym.Variable("x"), sym.Variable("y")
    with pytest.raises(ValueError, match="uses the variable y"):
        CompiledExpressions([x * y], [x])
    f = CompiledExpressions([sym.sin(x) * 2.0, sym.Expression(3.0)], [x])
    values, J = f(np.array([[0.5], [1.0]]), jacobian=True)
    np.testing.assert_allclose(values, [[2 * np.sin(0.5), 3.0], [2 * np.sin(1.0), 3.0]])
    np.testing.assert_allclose(J[:, :, 0], [[2 * np.cos(0.5), 0.0], [2 * np.cos(1.0), 0.0]])


def _lqr(A, B, Q, R, Qf, N, x0):
    """Finite-horizon LQR (Riccati recursion) from x0: the optimal inputs and states."""
    P, gains = Qf, []
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
        gains.append(K)
    gains.reverse()
    X, U = [x0], []
    for K in gains:
        U.append(-K @ X[-1])
        X.append(A @ X[-1] + B @ U[-1])
    return np.array(U), np.array(X)


@pytest.mark.parametrize("solver", ["snopt", "ipopt"])
def test_mpc_of_a_linear_quadratic_problem_is_the_lqr(solver):
    """A double integrator with a learned residual that is linear in the state (a one-layer
    "network" Φ(z) = Wz, z = x, weights α): the MPC's plan is the finite-horizon LQR of
    A + B_d αᵀW, to the solver's tolerance."""
    h = 0.1
    A0 = np.array([[1.0, h], [0.0, 1.0]])
    B = np.array([[0.5 * h * h], [h]])
    model = NominalDynamics.from_function(lambda x, u: A0 @ x + B @ u, 2, 1, h, continuous=False)
    W = np.array([[0.3, -0.2], [0.1, 0.4], [-0.5, 0.2]])  # E = 3 features of z = x
    features = NeuralFeatures([W], [np.zeros(3)])
    Bd = np.array([[0.0], [1.0]])
    alpha = np.array([0.2, -0.1, 0.3])
    residual = ResidualModel(model, lambda x, u: x, Bd, features)
    Q, R, Qf = np.diag([2.0, 0.5]), np.array([[0.1]]), np.diag([5.0, 1.0])
    N = 12
    mpc = LearnedResidualMpc(residual, QuadraticCost(Q, R, Qf), N, -1e3, 1e3, solver=solver,
                             options={"Major optimality tolerance": 1e-10, "Major feasibility tolerance": 1e-10}
                             if solver == "snopt" else {"tol": 1e-10})
    x0 = np.array([1.0, -0.5])
    sol, z = mpc.solve(x0, alpha)
    assert sol.success
    U, X = _lqr(A0 + Bd @ (alpha @ W)[None, :], B, Q, R, Qf, N, x0)
    np.testing.assert_allclose(sol.U, U, atol=1e-6)
    np.testing.assert_allclose(sol.X, X, atol=1e-6)


def _learned_cart_pole_problem(model, E=6, seed=5):
    rng = np.random.default_rng(seed)
    features = SoRFeatures(rng.normal(size=(E, 5)), 0.8, 1.1)
    fz = lambda x, u: np.array([np.sin(x[1]), np.cos(x[1]), x[2] / 2, x[3] / 8, u[0] / 150], dtype=object)
    Bd = np.array([[0.05, 0], [0, 0.05], [1, 0], [0, 1]])
    residual = ResidualModel(model, fz, Bd, features)
    mpc = LearnedResidualMpc(residual, QuadraticCost([1, 10, 0.01, 0.01], [1e-3], x_ref=[0, np.pi, 0, 0]), 6,
                             -150, 150)
    mpc.set_alpha(rng.normal(size=2 * E))
    return mpc, rng


def test_dynamics_constraint_jacobian_is_the_derivative(cart_pole):
    """The program's dynamics constraint (nominal RK4 + B_d Φ(g(x, u))ᵀα) evaluated by Drake's
    evaluator on AutoDiffXd: with the solvers' identity seed and with a random seed (the chain
    rule), against central finite differences of the float evaluation."""
    mpc, rng = _learned_cart_pole_problem(cart_pole[2])
    evaluator = [b for b in mpc.prog.GetAllConstraints() if b.evaluator().get_description() == "dynamics"][0].evaluator()
    n = evaluator.num_vars()
    v = rng.uniform(-1, 1, n) * np.r_[np.ones(n - mpc.N) * 2, np.ones(mpc.N) * 100]
    eps = 1e-6
    fd = np.stack([(evaluator.Eval(v + eps * e) - evaluator.Eval(v - eps * e)) / (2 * eps) for e in np.eye(n)], 1)
    J = ExtractGradient(evaluator.Eval(InitializeAutoDiff(v)))
    np.testing.assert_allclose(J, fd, atol=1e-5 * np.abs(fd).max())
    seed = rng.normal(size=(n, 3))
    Jseed = ExtractGradient(evaluator.Eval(InitializeAutoDiff(v, seed)))
    np.testing.assert_allclose(Jseed, fd @ seed, atol=1e-5 * np.abs(fd @ seed).max())
    # the declared sparsity pattern holds every nonzero
    pattern = np.zeros_like(J, dtype=bool)
    rows, cols = zip(*evaluator.gradient_sparsity_pattern())
    pattern[list(rows), list(cols)] = True
    assert not np.any(J[~pattern])


def test_estimator_in_the_diagram_is_the_batch_posterior(cart_pole):
    """Plant, estimator and MPC wired by build_learned_mpc_diagram: the logged states follow the
    plant's transition exactly (no noise), and the estimate the MPC used at step k is the batch
    BLR posterior of the measurements of steps 0..k−1 recomputed from the logs."""
    plant, context, model = cart_pole
    mpc, rng = _learned_cart_pole_problem(NominalDynamics.from_system(plant, 0.1))
    E = mpc.residual_model.num_features
    fm = FeatureModel(mpc.residual_model.features, rng.normal(size=(2, E)) * 0.1,
                      np.stack([np.eye(E) * 0.5, np.eye(E) * 0.2]), [1e-3, 4e-3])
    bundle = build_learned_mpc_diagram(plant, mpc, fm, plant_context=context, x0=[0.0, 0.2, 0.0, 0.0])
    run = simulate(bundle, 0.6, seed=0)
    X, U = run["x"], run["u"]
    for k in range(len(U)):
        np.testing.assert_allclose(X[k + 1], bundle.plant.transition(X[k], U[k]), rtol=0, atol=0)
    Z, Y = mpc.residual_model.measurements(X, U)
    Phi = fm.features.batch(Z)
    k = len(U) - 1
    for d in range(2):
        mean, _ = blr.batch_posterior(fm.prior_mean[d], fm.prior_cov[d], fm.noise_var[d], Phi[:k], Y[:k, d])
        np.testing.assert_allclose(run["alpha_mean"][k][d * E:(d + 1) * E], mean, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(run["alpha_mean"][0], fm.prior_mean.ravel(), rtol=1e-12, atol=1e-15)


def test_bad_models_are_refused():
    model = NominalDynamics.from_function(lambda x, u: x + u[0], 2, 1, 0.1)
    with pytest.raises(ValueError, match="full column rank"):
        ResidualModel(model, lambda x, u: x, np.zeros((2, 1)))
    with pytest.raises(ValueError, match=r"Bd must be a finite \(2, D\)"):
        ResidualModel(model, lambda x, u: x, np.ones((3, 1)))
    with pytest.raises(ValueError, match="dt must be positive"):
        NominalDynamics.from_function(lambda x, u: x, 2, 1, 0.0)
    with pytest.raises(ValueError, match="gives 1 values for 2 states"):
        NominalDynamics.from_function(lambda x, u: x[:1], 2, 1, 0.1)
    with pytest.raises(ValueError, match="a lower bound exceeds"):
        LearnedResidualMpc(model, QuadraticCost([1, 1], [1]), 5, 1.0, -1.0)
    with pytest.raises(ValueError, match="Q must be symmetric positive semidefinite"):
        LearnedResidualMpc(model, QuadraticCost([[1, 2], [0, 1]], [1]), 5, -1.0, 1.0)
    residual = ResidualModel(model, lambda x, u: x, [[0.0], [1.0]], SoRFeatures(np.zeros((3, 2)), 1.0, 1.0))
    mpc = LearnedResidualMpc(residual, QuadraticCost([1, 1], [1]), 5, -1.0, 1.0)
    with pytest.raises(ValueError, match=r"alpha must have 3 entries \(D·E\)"):
        mpc.solve(np.zeros(2), np.zeros(4))
    with pytest.raises(ValueError, match="the features take 1 inputs"):
        residual.with_features(SoRFeatures(np.zeros((3, 1)), 1.0, 1.0))
