"""Race-car tire data and meta-trained tire checkpoints (experiments/tires.py; docs/race_car.md).

Finite-difference accuracy: ``lateral_forces_from_states`` differences the logged 120 Hz states and
evaluates the inverted lateral dynamics at the step midpoint; the slips are taken at the same
midpoint.  Noise-free, the observed force then equals the true Pacejka force at that slip up to the
O(dt²) midpoint error, measured at < 0.007 N front / < 0.004 N rear (≈ 2 % of the peak force) over the
first 2 s of a nominal race; the test allows 0.015 N (5 % of the peak) and requires the median error
to be below 0.002 N.
"""

import numpy as np
import pytest

from metampc_drake.builders import RACE_PLANT_DT
from metampc_drake.cli import data_path
from metampc_drake.experiments import race
from metampc_drake.experiments import tires as T
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint, load_checkpoint
from metampc_drake.models import race_car as rc
from metampc_drake.models.tires import all_task_tire_pairs
from metampc_drake.models.track import Track
from metampc_drake.systems.race_car import N_SUBSTEPS

DATASET = data_path("race_car_tire_tasks.npz")
METHODS = ("mmpc", "mmpc-gp", "alpaca")


@pytest.fixture(scope="module")
def data():
    return T.load_tire_data(DATASET)


@pytest.fixture(scope="module")
def noise_free_run():
    track, pair = Track.paper(), all_task_tire_pairs()[3]
    mpcc, alpha = race.make_controller("nominal", track, pair, solver="rti")
    return pair, race.simulate_race(track, pair, mpcc, alpha, laps=1, seed=0, noise=False, time_limit=2.0)


def test_logged_alignment(noise_free_run):
    """state[k+1] is the plant step of (state[k], u[k]): the pairing collect_tire_data relies on."""
    pair, run = noise_free_run
    x, u = run["state"], run["u"]
    for k in range(50, len(x) - 1, 37):
        xn = rc.rk4_step(x[k], u[k], RACE_PLANT_DT, pair, n_substeps=N_SUBSTEPS)
        np.testing.assert_allclose(xn, x[k + 1], atol=1e-12)


def test_noise_free_observed_forces_equal_pacejka(noise_free_run):
    pair, run = noise_free_run
    s, F, valid = T.tire_samples(run["state"], run["u"], RACE_PLANT_DT)
    assert valid.sum() > 100
    true = np.stack([pair.front(s[valid, 0]), pair.rear(s[valid, 1])], 1)
    err = np.abs(F[valid] - true)
    assert np.abs(true).max() > 0.1  # the car actually corners
    assert err.max() < 0.015, err.max(0)
    assert np.median(err) < 0.002, np.median(err, 0)
    # low-speed samples are rejected
    vx = run["state"][:, 3]
    assert not valid[np.minimum(vx[:-1], vx[1:]) < T.VX_REJECT].any()


def test_dataset_shape(data):
    assert data["format"] == "metampc_drake.tire_tasks"
    assert len(data["tasks"]) == 7
    pairs = all_task_tire_pairs()
    for i, t in enumerate(data["tasks"]):
        assert t["s"].shape == (200, 2) and t["F"].shape == (200, 2) and t["index"].shape == (200,)
        assert np.all(np.isfinite(t["s"])) and np.all(np.isfinite(t["F"]))
        assert len(np.unique(t["index"])) == 200
        np.testing.assert_allclose(t["tires"], [pairs[i].front.B, pairs[i].front.C, pairs[i].front.D,
                                                pairs[i].rear.B, pairs[i].rear.C, pairs[i].rear.D])
        assert t["seed"] == i
        # the samples are reproducible from the stored logs
        s, F, valid = T.tire_samples(t["state"], t["u"], RACE_PLANT_DT)
        assert valid[t["index"]].all()
        np.testing.assert_allclose(s[t["index"]], t["s"])
        np.testing.assert_allclose(F[t["index"]], t["F"])
        assert np.all(t["state"][t["index"], 3] >= T.VX_REJECT)
    assert len(T.training_tasks(data)) == 14


def test_racing_data_cover_the_slip_bound_and_hold_no_spin(data):
    """The shipped data are racing (each task's own ground truth): no sample beyond
    RACING_SLIP_RANGE; for each tire the tasks' slips reach past the races' slip bound (the range the
    MPCC may plan in is the range the basis and the prior are trained on), and every task's come
    within 10 % of it (at v ≤ 3.5 m/s the grippiest task's front slips stop at 0.37 rad: its racing
    line needs no more); the recorded maximum is the data's."""
    from metampc_drake.control.mpcc import MpccSettings
    SLIP_MAX = MpccSettings().bounds.slip_max  # the races' slip bound
    assert data["info"]["controller"].startswith("each task's own ground-truth MPCC")
    per_task = np.array([np.abs(t["s"]).max(axis=0) for t in data["tasks"]])  # (tasks, [front, rear])
    assert per_task.max() <= T.RACING_SLIP_RANGE
    assert np.all(per_task.max(axis=0) >= SLIP_MAX) and np.all(per_task >= 0.9 * SLIP_MAX)
    assert data["info"]["max_abs_slip_rad"] == float(per_task.max())


@pytest.mark.parametrize("method", METHODS)
def test_shipped_checkpoints(method):
    ck = load_checkpoint(data_path(f"race_car_{method}.pt"))
    model = feature_model_from_checkpoint(ck)
    assert ck["system"] == "race-car" and ck["method"] == method
    assert model.output_dim == 2 and model.num_features == 14 and ck["input_dim"] == 1
    assert ck["training"]["tasks"]["count"] == 14
    assert "front" in ck["prior"]["rule"] and "rear" in ck["prior"]["rule"]
    if method == "alpaca":
        ratio = ck["training"]["param_count"] / ck["training"]["mmpc_param_count"]
        assert 80 < ratio < 120


def test_mmpc_posteriors_fit_each_task(data):
    """Each task's BLR posterior (from the online prior of its tire) fits it far better than the task spread."""
    model = feature_model_from_checkpoint(data_path("race_car_mmpc.pt"))
    pairs = all_task_tire_pairs()
    for j in range(2):
        means, _ = T.task_posteriors(model, data, j)
        fit, fit_true, spread = [], [], []
        for i, t in enumerate(data["tasks"]):
            x = t["s"][:, j]
            pred = model.features.batch(x[:, None]) @ means[i]
            curves = np.array([(p.front if j == 0 else p.rear)(x) for p in pairs])
            fit.append(np.sqrt(np.mean((pred - t["F"][:, j]) ** 2)))  # vs the observed (noisy) forces
            fit_true.append(np.sqrt(np.mean((pred - curves[i]) ** 2)))  # vs the true curve (evaluation only)
            spread.append(np.sqrt(np.mean((curves[i] - curves.mean(0)) ** 2)))  # task i vs the mean task
        spread_rms = float(np.sqrt(np.mean(np.square(spread))))
        assert max(fit) < 0.5 * spread_rms, (j, fit, spread_rms)
        assert max(fit_true) < 0.25 * spread_rms, (j, fit_true, spread_rms)


@pytest.mark.slow
def test_cli_meta_train_race_car(tmp_path):
    import subprocess
    import sys
    out = tmp_path / "rc.pt"
    r = subprocess.run([sys.executable, "-m", "metampc_drake", "meta-train", "--system", "race-car", "--method",
                        "alpaca", "--features", "14", "--seed", "0", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    model = feature_model_from_checkpoint(out)
    assert model.output_dim == 2 and model.num_features == 14
    (tmp_path / "bad.npz").write_bytes(b"not a dataset")
    r = subprocess.run([sys.executable, "-m", "metampc_drake", "meta-train", "--system", "race-car",
                        "--data", str(tmp_path / "bad.npz"), "--out", str(out)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1 and r.stderr.startswith("metampc: error: cannot load dataset"), r.stderr
    assert "Traceback" not in r.stderr
