"""Mountain-car experiment helpers: the online prior rule, type-II ML noise, input tightening."""

import numpy as np
import pytest
import torch

from metampc_drake.builders import perfect_model
from metampc_drake.control.mountain_car_mpc import MountainCarMpc
from metampc_drake.experiments import mountain_car as exp
from metampc_drake.learning.featuremap import FeatureModel, SoRFeatures
from metampc_drake.learning.training import meta_train

pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")


def synthetic_tasks(seed=0):
    rng = np.random.default_rng(seed)
    tasks = []
    for theta1 in (0.3, 0.4, 0.5, 0.6):
        p = rng.uniform(-1.0, 0.5, size=25)
        tasks.append((p[:, None], -0.2 * np.cos(3 * p) * theta1 + 1e-3 * rng.standard_normal(25)))
    return tasks


def test_prior_spread_widens_only_the_between_task_covariance():
    """cov(spread) = spread²·Cov(μ_m) + mean Σ_m, so cov(2) − cov(1) = 3·Cov(μ_m) exactly."""
    tasks = synthetic_tasks()
    one = meta_train(tasks, "mmpc", num_features=4, seed=0, max_steps=50, progress=False, prior_spread=1.0)
    two = meta_train(tasks, "mmpc", num_features=4, seed=0, max_steps=50, progress=False, prior_spread=2.0)
    mus = one["training"]["task_posterior_means"].numpy()[:, 0, :]
    between = np.cov(mus.T)  # second implementation: numpy's sample covariance, ddof = 1
    diff = two["prior"]["cov"].numpy()[0] - one["prior"]["cov"].numpy()[0]
    np.testing.assert_allclose(diff, 3 * between, rtol=1e-6, atol=1e-14)
    np.testing.assert_array_equal(one["prior"]["mean"].numpy(), two["prior"]["mean"].numpy())
    assert "spread = 2" in two["prior"]["rule"]
    with pytest.raises(ValueError, match="prior_spread"):
        meta_train(tasks, "mmpc", num_features=4, prior_spread=0.0, progress=False)


def test_evidence_noise_maximizes_the_blr_evidence():
    """The type-II ML σ² is the maximizer of log N(y | Φμ_p, ΦΣ_pΦᵀ + σ²I) (torch on a fine grid)."""
    rng = np.random.default_rng(3)
    Z = np.linspace(-1.0, 0.5, 4)[:, None]
    model = FeatureModel(SoRFeatures(Z, 0.6, 1.0), [np.zeros(4)], [np.eye(4)], [1e-6])
    p = rng.uniform(-1.0, 0.5, 30)
    y = -0.2 * np.cos(3 * p) * 0.9 + 0.004 * rng.standard_normal(30)
    Phi = model.features.batch(p[:, None])
    best = exp.evidence_noise_var(model, Phi, y)
    grid = np.exp(np.linspace(np.log(best) - 1, np.log(best) + 1, 401))
    S = torch.tensor(Phi @ Phi.T)
    ll = [torch.distributions.MultivariateNormal(torch.zeros(30, dtype=torch.float64),
                                                 S + v * torch.eye(30, dtype=torch.float64))
          .log_prob(torch.tensor(y)).item() for v in grid]
    assert abs(np.log(grid[int(np.argmax(ll))]) - np.log(best)) < 0.01
    # misfit of a 4-feature basis plus noise 0.004: the estimate is near 0.004² and far above the prior's 1e-6
    assert 0.5 * 0.004**2 < best < 4 * 0.004**2


@pytest.mark.slow
def test_pooled_coverage_counts_every_realization():
    model = perfect_model(0.9)
    model = FeatureModel(model.features, [[0.5]], [[[1.0]]], [1e-6])
    result = exp.evaluate(model, 0.9, seed=7, realizations=2)
    rows = result["realizations"]
    assert [r["seed"] for r in rows] == [7, 8]
    assert result["closed_loop"]["reached_goal"]
    # the pooled coverage is the point-weighted mean of the per-realization ones
    n = [exp.transitions(exp.simulate(0.9, perfect_model(0.9), learn=False, seed=s))[1].size for s in (7, 8)]
    pooled = sum(r["coverage_2sigma"] * k for r, k in zip(rows, n)) / sum(n)
    assert result["coverage_2sigma"] == pytest.approx(pooled)
    # the known basis with a free weight fits the true residual to the noise level
    assert result["residual_rmse"] < 3e-3


@pytest.mark.parametrize("tighten", [0.0, 0.1, 0.3])
def test_tightened_input_bounds(tighten):
    problem = MountainCarMpc(perfect_model(1.3).features, horizon=30, tighten=tighten)
    sol, z = problem.solve(np.array([-0.5, 0.0]), [1.3])
    assert sol.success
    U = problem.inputs_of(z)[:, 0]
    assert abs(U[0]) <= 1 + 1e-9
    assert np.max(np.abs(U[1:])) <= 1 - tighten + 1e-9
    # a bang-bang swing-up uses the whole (tightened) range
    assert np.max(np.abs(U[1:])) > 1 - tighten - 1e-3


def test_solve_stats_report_solver_iterations():
    """The controller's solve_stats carry the solver's iteration count (gradient evaluations of the
    nonlinear dynamics), equal to what a direct solve of the same problem reports."""
    from metampc_drake.systems.mpc_controller import STATS, MpcController
    problem = MountainCarMpc(perfect_model(0.9).features, horizon=20)
    direct, _ = MountainCarMpc(perfect_model(0.9).features, horizon=20).solve(np.array([-0.5, 0.0]), [0.9])
    assert direct.success and direct.iterations > 0
    controller = MpcController(problem, period=0.2)
    context = controller.CreateDefaultContext()
    controller.GetInputPort("state").FixValue(context, [-0.5, 0.0])
    controller.GetInputPort("alpha").FixValue(context, [0.9])
    context.SetDiscreteState(controller.EvalUniquePeriodicDiscreteUpdate(context))
    stats = dict(zip(STATS, controller.GetOutputPort("solve_stats").Eval(context)))
    assert stats["success"] == 1 and stats["iterations"] == direct.iterations
