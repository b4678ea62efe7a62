"""The third system: Drake's own cart-pole with payload and friction tasks (experiments/cart_pole.py,
``metampc collect-cart-pole`` / ``metampc cart-pole``), against independent truths: its task
parameters are the MultibodyPlant's own, the shipped dataset is the nominal model's residual of the
plant's transitions, meta-test beats the prior on every held-out task, and the perfect-model MPC and
MMPC swing the pole up and balance it."""

import math

import numpy as np
import pytest

from metampc_drake.cli import main
from metampc_drake.data import data_path
from metampc_drake.experiments import cart_pole as cp
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
from metampc_drake.learning.replay import replay
from metampc_drake.systems.cart_pole import CartPoleTask, cart_pole_plant, task_context

SHIPPED = {m: f"cart_pole_{m}.pt" for m in ("mmpc", "mmpc-gp", "alpaca")}


def _tasks(path):
    z = np.load(path)
    return [(z["x"][z["task"] == i], z["y"][z["task"] == i]) for i in np.unique(z["task"])], z


def _dataset(name):
    from metampc_drake.learning.datasets import load_dataset
    return load_dataset(data_path(name))


def test_task_parameters_are_the_plants_own():
    """A task's payloads add to the model file's masses and its friction is the joints' damping;
    the mass matrix Drake computes with them is the closed form of a cart with a point-mass pole."""
    plant = cart_pole_plant()
    task = CartPoleTask(cart_payload=2.0, pole_payload=0.5, cart_damping=3.0, pole_damping=0.1)
    context = task_context(plant, task)
    assert plant.GetBodyByName("Cart").get_mass(context) == pytest.approx(12.0)
    assert plant.GetBodyByName("Pole").get_mass(context) == pytest.approx(1.5)
    assert plant.GetJointByName("CartSlider").GetDampingVector(context)[0] == 3.0
    assert plant.GetJointByName("PolePin").GetDampingVector(context)[0] == 0.1
    theta, l, mc, mp = 0.7, 0.5, 12.0, 1.5
    plant.SetPositions(context, [0.3, theta])
    M = plant.CalcMassMatrix(context)
    np.testing.assert_allclose(M, [[mc + mp, mp * l * math.cos(theta)], [mp * l * math.cos(theta), mp * l * l]],
                               rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="cart_damping must be a finite non-negative number"):
        CartPoleTask(cart_damping=-1.0)


def test_time_to_balance_closed_form():
    """The first t after which the pole stays within the tolerance of upright; ∞ if it ends down."""
    theta = np.array([0.0, 1.0, 2.5, 3.0, 3.2, 2.0, 3.1, 3.15, 3.14 + 2 * math.pi])
    x = np.zeros((len(theta), 4))
    x[:, 1] = theta
    assert cp.time_to_balance(x, dt=0.1, tolerance=0.2) == pytest.approx(0.6)  # k = 6, wrapped angle at the end
    x[-1, 1] = 0.0
    assert cp.time_to_balance(x, dt=0.1) == math.inf
    x[:, 1] = math.pi
    assert cp.time_to_balance(x, dt=0.1) == 0.0


def test_shipped_data_are_the_nominal_models_residual():
    """The shipped task datasets: 7 training and 3 held-out tasks in time order, inputs the feature
    input g(x, u), outputs of size about the true parameters' effect (not noise alone) except for
    the nominal task itself, whose residual is the process noise (σ = 0.02 per step)."""
    for name, count in (("cart_pole_tasks.npz", 7), ("cart_pole_test_tasks.npz", 3)):
        ds = _dataset(name)  # the task-dataset loader's checks pass
        assert ds.task_ids == list(range(count)) and (ds.input_dim, ds.output_dim) == (5, 2)
        assert ds.input_names == cp.INPUT_NAMES and ds.output_names == cp.OUTPUT_NAMES
        for i in range(count):
            assert (np.diff(ds.t[ds.rows(i)]) > 0).all()
        np.testing.assert_allclose(ds.x[:, 0] ** 2 + ds.x[:, 1] ** 2, 1.0, rtol=1e-12)  # sin², cos² of θ
    tasks, _ = _tasks(data_path("cart_pole_tasks.npz"))
    rms = [float(np.sqrt(np.mean(Y**2))) for _, Y in tasks]
    assert rms[0] == pytest.approx(0.02, rel=0.15)  # the file's own parameters: the noise alone
    assert min(rms[1:]) > 3 * 0.02


@pytest.mark.parametrize("method", ["mmpc", "mmpc-gp", "alpaca"])
def test_meta_test_beats_the_prior_on_held_out_tasks(method):
    """Online BLR from the checkpoint's prior (``learning.replay.replay``: each prediction before its
    sample updates the estimate, the Drake estimator's update) beats the prior alone and no model on
    every held-out task of the shipped test dataset; the prior alone is recomputed here."""
    model = feature_model_from_checkpoint(data_path(SHIPPED[method]))
    ds = _dataset("cart_pole_test_tasks.npz")
    for (X, Y, _), result in zip(ds.tasks(), replay(model, ds)):
        prior = float(np.sqrt(np.mean((model.features.batch(X) @ model.prior_mean.T - Y) ** 2)))
        assert result.rmse < prior and result.rmse < float(np.sqrt(np.mean(Y ** 2)))


def test_cli_refuses_bad_arguments_before_work(capsys, tmp_path):
    for argv, needle in ((["cart-pole", "--tasks", "5"], "held-out task indices are 0, 1 and 2"),
                         (["cart-pole", "--controllers", "mpc"], "unknown controller(s) mpc"),
                         (["cart-pole", "--seeds", "0"], "must be in 1..1000")):
        assert main(argv) == 2 and needle in capsys.readouterr().err
    assert main(["cart-pole", "--checkpoint", "cosine=x.pt"]) == 2
    assert "expected METHOD=CKPT" in capsys.readouterr().err
    missing = tmp_path / "missing.pt"
    assert main(["cart-pole", "--controllers", "mmpc", "--checkpoint", f"mmpc={missing}"]) == 1
    assert "not found" in capsys.readouterr().err
    assert main(["cart-pole", "--controllers", "mmpc", "--checkpoint",
                 f"mmpc={data_path('mountain_car_mmpc.pt')}"]) == 1
    assert "not a cart-pole checkpoint" in capsys.readouterr().err
    assert main(["collect-cart-pole", "--out", str(tmp_path), "--tasks", "test"]) == 2
    assert "is a directory" in capsys.readouterr().err


@pytest.mark.slow
def test_perfect_model_and_mmpc_swing_up_and_balance():
    """On held-out task 0 the perfect-model MPC swings the pole up and keeps it up within 2 s and
    MMPC (online from the shipped checkpoint) within 20 % of it; the nominal model, which does not
    know the payloads and friction, takes more than twice as long."""
    setup = cp.CartPoleSetup()
    task = cp.TEST_TASKS[0]
    model = feature_model_from_checkpoint(data_path(SHIPPED["mmpc"]))
    perfect = cp.closed_loop(setup, "perfect", task, seed=0)
    mmpc = cp.closed_loop(setup, "mmpc", task, seed=0, model=model)
    nominal = cp.closed_loop(setup, "nominal", task, seed=0)
    assert perfect["time_to_balance"] < 2.0 and perfect["failures"] == 0
    assert mmpc["time_to_balance"] <= 1.2 * perfect["time_to_balance"] + 1e-9
    assert nominal["time_to_balance"] > 2 * perfect["time_to_balance"]
    # the estimate the MPC used moved off the prior toward the task
    assert np.abs(mmpc["alpha_mean"][-1] - model.prior_mean.ravel()).max() > 0


@pytest.mark.slow
def test_cli_cart_pole_writes_its_figures(tmp_path):
    import json
    out = tmp_path / "cp.json"
    assert main(["cart-pole", "--controllers", "perfect", "--tasks", "0", "--seeds", "1", "--quiet",
                 "--json", str(out)]) == 0
    payload = json.loads(out.read_text())
    run = payload["runs"][0]
    direct = cp.closed_loop(cp.CartPoleSetup(), "perfect", cp.TEST_TASKS[0], seed=0)
    assert run["time_to_balance"] == direct["time_to_balance"] and run["cost"] == pytest.approx(direct["cost"])


def test_oracle_alpha_is_the_batch_posterior_by_plain_inverses():
    """The oracle's weights (the basis with perfect adaptation to a task's own data) are the batch
    BLR posterior mean from the checkpoint's prior, here by the textbook inverses,
    μ = (Σ_p⁻¹ + ΦᵀΦ/σ²)⁻¹(Σ_p⁻¹μ_p + ΦᵀY/σ²) per output."""
    model = feature_model_from_checkpoint(data_path(SHIPPED["mmpc"]))
    tasks, _ = _tasks(data_path("cart_pole_test_tasks.npz"))
    X, Y = tasks[1]
    Phi = model.features.batch(X)
    fitted = cp.oracle_alpha(model, X, Y).reshape(2, -1)
    for d in range(2):
        P = np.linalg.inv(model.prior_cov[d])
        mean = np.linalg.solve(P + Phi.T @ Phi / model.noise_var[d],
                               P @ model.prior_mean[d] + Phi.T @ Y[:, d] / model.noise_var[d])
        # the plain inverse of the ill-conditioned SoR prior (E = 32) costs digits: 1e-5 of the outputs
        np.testing.assert_allclose(Phi @ fitted[d], Phi @ mean, rtol=1e-5, atol=1e-5 * np.abs(Y[:, d]).max())


@pytest.mark.slow
def test_shipped_training_data_are_reproduced_by_the_collection():
    """The first run of the shipped training dataset (task 0 from rest, noise seed 0) collected
    again by the same code: the same rows to the bit (the seed fixes the noise; SNOPT is
    deterministic)."""
    from metampc_drake.experiments.learned_mpc import collect_task_data
    setup = cp.CartPoleSetup()
    tasks = cp.TRAIN_TASKS[:2]  # a dataset holds two tasks at least; task 0's first run is compared
    data = collect_task_data(setup.plant, [task_context(setup.plant, task) for task in tasks],
                             lambda i, _: setup.problem(setup.perfect_dynamics(tasks[i])), setup.residual,
                             duration=cp.COLLECT_DURATION, x0s=cp.COLLECT_X0[:1], seed=0, noise_std=cp.NOISE_STD)
    shipped = _dataset("cart_pole_tasks.npz")
    n = len(data.rows(0))
    assert n == int(round(cp.COLLECT_DURATION / cp.DT))
    np.testing.assert_array_equal(data.x[:n], shipped.x[:n])
    np.testing.assert_array_equal(data.y[:n], shipped.y[:n])
    np.testing.assert_array_equal(data.t[:n], shipped.t[:n])
