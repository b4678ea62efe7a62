"""The analysis notebooks (notebooks/*.ipynb) execute top to bottom on a short configuration.

Each notebook's first code cell is tagged ``parameters``; the test inserts a cell right after it that
overrides those values (a small papermill-style injection), runs every cell with nbclient in a
``python3`` kernel of this interpreter, fails on any cell error, and then checks the summary JSON the
notebook wrote into ``OUT_DIR`` against an independent computation.
"""

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"


def inject_parameters(nb, overrides: dict):
    """Insert a code cell assigning ``overrides`` right after the cell tagged ``parameters``."""
    for index, cell in enumerate(nb.cells):
        if cell.cell_type == "code" and "parameters" in cell.get("metadata", {}).get("tags", []):
            break
    else:
        raise ValueError("the notebook has no code cell tagged 'parameters'")
    lines = ["# injected by tests/test_notebooks.py", *(f"{name} = {value!r}" for name, value in overrides.items()),
             "import sys as _sys; print('KERNEL_PREFIX=' + _sys.prefix)"]
    cell = nbformat.v4.new_code_cell("\n".join(lines))
    cell.metadata["tags"] = ["injected-parameters"]
    nb.cells.insert(index + 1, cell)
    return nb


def execute_notebook(name: str, overrides: dict, cwd: Path, timeout: int = 600):
    """Run notebooks/NAME with the overrides in a python3 kernel of this interpreter; the executed notebook."""
    nb = inject_parameters(nbformat.read(NOTEBOOKS / name, as_version=4), overrides)
    env = dict(os.environ)
    # the kernel imports this checkout, whatever else is installed
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    env["MPLBACKEND"] = "Agg"
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=timeout, allow_errors=False,
                                     resources={"metadata": {"path": str(cwd)}})
    client.execute(env=env)  # raises CellExecutionError on the first failing cell
    return nb


def _stdout(nb) -> str:
    return "".join(out.get("text", "") for cell in nb.cells if cell.cell_type == "code"
                   for out in cell.get("outputs", []) if out.get("output_type") == "stream")


def _kernel_prefix(nb) -> str:
    for line in _stdout(nb).splitlines():
        if line.startswith("KERNEL_PREFIX="):
            return line.split("=", 1)[1]
    raise AssertionError("the injected cell did not run")


@pytest.mark.parametrize("name", ["mountain_car.ipynb", "race_car.ipynb", "monte_carlo.ipynb", "cart_pole.ipynb"])
def test_notebook_is_committed_clean(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert "parameters" in code[0].metadata.get("tags", []), "the first code cell must be tagged 'parameters'"
    for cell in code:
        assert cell.get("outputs") == [] and cell.get("execution_count") is None, "commit notebooks without outputs"


@pytest.mark.slow
def test_mountain_car_notebook(tmp_path):
    nb = execute_notebook("mountain_car.ipynb", {"THETA1": 1.3, "SEED": 3, "MAX_STEPS": 40,
                                                 "OUT_DIR": str(tmp_path)}, tmp_path)
    assert Path(_kernel_prefix(nb)).resolve() == Path(sys.prefix).resolve()
    summary = json.loads((tmp_path / "mountain_car_summary.json").read_text())
    # independent path: the experiments module simulates the same diagram with the same seed
    from metampc_drake.cli import data_path
    from metampc_drake.experiments import mountain_car as exp
    from metampc_drake.learning.checkpoint import feature_model_from_checkpoint, load_checkpoint
    model = feature_model_from_checkpoint(load_checkpoint(data_path("mountain_car_mmpc.pt")))
    run = exp.simulate(1.3, model, learn=True, seed=3, max_steps=40)
    assert summary["reached_goal"] and summary["steps"] == run["steps"]
    # the notebook's one-step-ahead figures, recomputed here from the experiment's logged arrays
    X, y = exp.transitions(run)
    Phi = model.features.batch(X)
    E = model.num_features
    mean = np.einsum("ke,ke->k", Phi, run["alpha_mean"])
    std = np.sqrt(np.einsum("ki,kij,kj->k", Phi, run["alpha_cov"].reshape(-1, E, E), Phi) + model.noise_var[0])
    assert math.isclose(summary["residual_rmse_online"], float(np.sqrt(np.mean((mean - y) ** 2))), rel_tol=1e-9)
    assert math.isclose(summary["coverage_2sigma_online"], float(np.mean(np.abs(y - mean) <= 2 * std)), rel_tol=1e-9)
    assert math.isclose(summary["residual_peak"], float(np.max(np.abs(y))), rel_tol=1e-12)
    # the final BLR posterior explains the steep slope's residual to within 2 % of its peak, better than online
    assert 0 < summary["residual_rmse_final"] < 0.02 * summary["residual_peak"]
    assert summary["residual_rmse_final"] < summary["residual_rmse_online"]
    assert summary["solver_failures"] == int(run["solve_stats"][-1, 2])


@pytest.mark.slow
def test_race_car_notebook(tmp_path):
    nb = execute_notebook("race_car.ipynb", {"LAPS": 1, "TIME_LIMIT": 1.5, "SOLVER": "rti", "SEED": 0,
                                             "OUT_DIR": str(tmp_path)}, tmp_path)
    assert Path(_kernel_prefix(nb)).resolve() == Path(sys.prefix).resolve()
    summary = json.loads((tmp_path / "race_car_summary.json").read_text())
    assert summary["simulated_s"] == pytest.approx(1.5)
    assert summary["laps_completed"] == 0 and summary["rmse_vs_ground_truth_first_lap"] is None
    # independent path: experiments.race simulates the same diagram (same seed, same time limit)
    from metampc_drake.cli import data_path
    from metampc_drake.experiments.race_config import UNSEEN_TIRE
    from metampc_drake.analysis import metrics
    from metampc_drake.experiments import race as exp
    from metampc_drake.learning.checkpoint import feature_model_from_checkpoint, load_checkpoint
    from metampc_drake.models.race_car import PAPER_PARAMS
    from metampc_drake.models.tires import PacejkaTire, TirePair, front_from_rear
    from metampc_drake.models.track import Track
    track, rear = Track.paper(), PacejkaTire(*UNSEEN_TIRE)
    tires = TirePair(front_from_rear(rear, PAPER_PARAMS), rear)
    model = feature_model_from_checkpoint(load_checkpoint(data_path("race_car_mmpc.pt")))
    mpcc, alpha = exp.make_controller("mmpc", track, tires, solver="rti", model=model)
    run = exp.simulate_race(track, tires, mpcc, alpha, laps=1, seed=0, time_limit=1.5, tire_model=model)
    fig = metrics.figures(run, track, 1, mpcc.margin)
    assert summary["solves"] == fig["solves"] > 0
    assert summary["solver_failures"] == fig["solver_failures"]
    assert summary["max_boundary_violation_m"] == pytest.approx(fig["max_boundary_violation_m"], rel=1e-9, abs=1e-12)
    assert summary["peak_speed"] == pytest.approx(fig["peak_speed"], rel=1e-9)
    assert summary["estimator_updates"] == int(run["estimator_stats"][-1, 0]) > 0
    # online BLR improves on the meta-learned prior at the slips the car visited, for both tires
    for tire in ("front", "rear"):
        assert math.isfinite(summary["tire_rmse_N"][tire])
        assert summary["tire_rmse_N"][tire] < summary["tire_rmse_prior_N"][tire]
    assert 0 < summary["rmse_vs_ground_truth_common_time"] < 0.5


@pytest.mark.slow
def test_monte_carlo_notebook_reads_an_evaluation_and_agrees_with_its_summary(tmp_path):
    from metampc_drake.experiments.race_config import UNSEEN_TIRE
    from metampc_drake.experiments import evaluate as ev
    methods = ["ground-truth", "nominal", "mmpc"]
    config = ev.make_config(methods, tire=UNSEEN_TIRE, mpcc={"solver": "rti", "horizon": 12})
    summary = ev.evaluate(config, 2, tmp_path / "eval", progress=False, plot=False)
    nb = execute_notebook("monte_carlo.ipynb", {"EVAL_DIR": str(tmp_path / "eval"),
                                                "OUT_DIR": str(tmp_path / "nb")}, tmp_path)
    assert _kernel_prefix(nb) == sys.prefix
    out = json.loads((tmp_path / "nb" / "summary.json").read_text())
    assert out["realizations"] == 2
    for m in ("nominal", "mmpc"):
        assert out["methods"][m]["n_rmse"] == summary["methods"][m]["n_rmse"] == 2
        assert out["methods"][m]["rmse_median"] == summary["methods"][m]["median"]
        assert out["methods"][m]["solver_failures"] == summary["methods"][m]["solver_failures"]
    assert out["methods"]["mmpc"]["rmse_median"] < out["methods"]["nominal"]["rmse_median"]


@pytest.mark.slow
def test_cart_pole_notebook(tmp_path):
    nb = execute_notebook("cart_pole.ipynb", {"TASK": 0, "SEED": 2, "DURATION": 3.0, "OUT_DIR": str(tmp_path)},
                          tmp_path)
    assert Path(_kernel_prefix(nb)).resolve() == Path(sys.prefix).resolve()
    summary = json.loads((tmp_path / "cart_pole_summary.json").read_text())
    # independent path: the experiment runs the same diagram with the same seed
    from metampc_drake.data import data_path
    from metampc_drake.experiments import cart_pole as cp
    from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
    model = feature_model_from_checkpoint(data_path("cart_pole_mmpc.pt"))
    setup = cp.CartPoleSetup()
    run = cp.closed_loop(setup, "mmpc", cp.TEST_TASKS[0], 2, model, duration=3.0)
    assert summary["time_to_balance"] == run["time_to_balance"] < 3.0
    assert summary["solver_failures"] == run["failures"]
    # the notebook's one-step predictions, recomputed from the experiment's logs: each step's
    # estimate is the batch posterior of the measurements before it (the BLR estimator's math)
    from metampc_drake.learning import blr
    residual = setup.residual.with_features(model.features)
    Z, Y = residual.measurements(run["x"], run["u"])
    Phi = model.features.batch(Z)
    pred = np.empty_like(Y)
    for k in range(len(Y)):
        for d in range(2):
            mean, _ = blr.batch_posterior(model.prior_mean[d], model.prior_cov[d], model.noise_var[d], Phi[:k], Y[:k, d])
            pred[k, d] = Phi[k] @ mean
    assert math.isclose(summary["residual_rmse_online"], float(np.sqrt(np.mean((pred - Y) ** 2))), rel_tol=1e-6)
    assert summary["residual_rmse_online"] < summary["residual_rmse_prior"] < summary["residual_rmse_zero"]
