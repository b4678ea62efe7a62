"""``metampc figures``: every paper figure as a real (non-blank) PNG from a quick run, the numbers behind
them, the RMSE box plot from an evaluation summary, and clear errors for a bad --evaluate-dir."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from metampc_drake.cli import main
from metampc_drake.analysis.figures import FIGURES, FigureInputError, load_evaluation_summary


def run_cli(*args, cwd=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "metampc_drake", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def evaluation_summary(seed=0):
    """A summary.json of the shape `metampc evaluate` writes, from seeded log-normal RMSE samples."""
    rng = np.random.default_rng(seed)
    methods = {}
    for name, median in (("mmpc", 0.004), ("mmpc-gp", 0.008), ("alpaca", 0.03), ("nominal", 0.2)):
        values = np.exp(rng.normal(np.log(median), 0.3, size=40))
        q1, med, q3 = np.percentile(values, [25, 50, 75])
        iqr = q3 - q1
        methods[name] = {"median": med, "q1": q1, "q3": q3, "n": len(values),
                         "whisker_low": values[values >= q1 - 1.5 * iqr].min(),
                         "whisker_high": values[values <= q3 + 1.5 * iqr].max(), "values": values.tolist()}
    return {"methods": {k: {key: (float(v) if isinstance(v, np.floating) else v) for key, v in box.items()}
                        for k, box in methods.items()}}


def assert_real_image(path):
    import matplotlib.image as mpimg
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300, img.shape
    rgb = img[..., :3].reshape(-1, 3)
    colours = np.unique(np.round(rgb * 255).astype(np.uint8), axis=0)
    assert len(colours) > 50, f"{path.name}: only {len(colours)} distinct colours"
    # not mostly one colour: the background (the most common colour) leaves room for the plot
    _, counts = np.unique(np.round(rgb * 255).astype(np.uint8), axis=0, return_counts=True)
    assert counts.max() / len(rgb) < 0.97, f"{path.name}: {counts.max() / len(rgb):.1%} of the pixels are one colour"


@pytest.mark.slow
def test_quick_figures_all_pngs(tmp_path, capsys):
    evaluate = tmp_path / "evaluate"
    evaluate.mkdir()
    (evaluate / "summary.json").write_text(json.dumps(evaluation_summary()))
    out = tmp_path / "figs"
    assert main(["figures", "--out", str(out), "--quick", "--evaluate-dir", str(evaluate)]) == 0
    printed = capsys.readouterr().out
    assert f"{len(FIGURES)} figures in {out}" in printed
    for name, filename in FIGURES.items():
        assert (out / filename).is_file(), f"missing {filename}"
        assert_real_image(out / filename)
    manifest = json.loads((out / "figures.json").read_text())
    assert set(manifest["figures"]) == set(FIGURES) and manifest["skipped"] == {}
    numbers = manifest["numbers"]
    # the known-basis -ELBO has its minima at sigma = ±3 (paper Fig. 1c), on the quick 0.1 grid
    assert numbers["mc_neg_elbo"]["argmin_negative"] == pytest.approx(-3.0, abs=0.051)
    assert numbers["mc_neg_elbo"]["argmin_positive"] == pytest.approx(3.0, abs=0.051)
    assert numbers["mc_neg_elbo"]["paper_argmins"] == pytest.approx([-3.0, 3.0])
    # every test slope is climbed and its residual predicted to within 2 % of the peak residual (~0.1-0.26)
    assert all(steps is not None for steps in numbers["mc_trajectories"]["test_steps"].values())
    for theta1, r in numbers["mc_residuals"].items():
        assert 0 < r["residual_rmse"] < 0.005, (theta1, r)
    # the learned rear tires match the true curves over each task's slip range to 0.01 N (peaks 0.21-0.35 N)
    for row in numbers["tire_fits"]["tasks"]:
        assert row["fit_rmse_on_data_range"] < 0.01, row
    assert numbers["tire_fits"]["max_gap_to_paper_curves_N"] < 1e-3
    laps = numbers["race_laps"]
    assert set(laps) == {"ground-truth", "nominal", "mmpc", "mmpc-gp", "alpaca"}
    assert laps["ground-truth"]["completed"] and laps["ground-truth"]["rmse_vs_ground_truth"] is None
    for method in ("nominal", "mmpc", "mmpc-gp", "alpaca"):
        rmse = laps[method]["rmse_vs_ground_truth"]
        assert rmse is None or (math.isfinite(rmse) and rmse > 0)
    assert numbers["rmse_boxplot"]["mmpc"]["n"] == 40
    assert numbers["grip_change"]["grip"] == {"factor": 0.64, "start": 0.5, "end": 1.0}


def test_boxplot_skipped_without_evaluate_dir(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["figures", "--out", str(out), "--only", "rmse_boxplot"]) == 0
    printed = capsys.readouterr().out
    assert "skipped fig6_rmse_boxplot.png: no --evaluate-dir given" in printed
    assert not (out / FIGURES["rmse_boxplot"]).exists()
    manifest = json.loads((out / "figures.json").read_text())
    assert manifest["figures"] == {} and "rmse_boxplot" in manifest["skipped"]


def test_boxplot_alone_from_summary(tmp_path):
    evaluate = tmp_path / "ev"
    evaluate.mkdir()
    summary = evaluation_summary(seed=1)
    del summary["methods"]["nominal"]["whisker_low"], summary["methods"]["nominal"]["values"]  # optional keys
    (evaluate / "summary.json").write_text(json.dumps(summary))
    assert main(["figures", "--out", str(tmp_path), "--only", "rmse_boxplot", "--evaluate-dir", str(evaluate)]) == 0
    assert_real_image(tmp_path / FIGURES["rmse_boxplot"])


@pytest.mark.slow
@pytest.mark.parametrize("setup, needle", [
    ("missing", "no such directory"),
    ("empty", "no summary.json in it"),
    ("bad-json", "not valid JSON"),
    ("no-methods", "expected an object"),
    ("no-median", "method 'mmpc' has no 'median'"),
    ("nan", "method 'mmpc': 'q3' is not a finite number"),
    ("order", "expected q1 <= median <= q3"),
])
def test_bad_evaluate_dir_exits_1(tmp_path, setup, needle):
    ev = tmp_path / "ev"
    if setup != "missing":
        ev.mkdir()
    good = evaluation_summary()
    text = {"bad-json": "{not json", "no-methods": json.dumps({"runs": []})}.get(setup)
    if setup == "no-median":
        del good["methods"]["mmpc"]["median"]
    if setup == "nan":
        good["methods"]["mmpc"]["q3"] = float("nan")
    if setup == "order":
        good["methods"]["mmpc"]["q1"] = 1.0
    if setup not in ("missing", "empty"):
        (ev / "summary.json").write_text(text if text is not None else json.dumps(good))
    out = tmp_path / "figs"
    r = run_cli("figures", "--out", out, "--quick", "--evaluate-dir", ev)
    assert r.returncode == 1, r.stderr
    assert r.stderr.startswith("metampc: error: ") and needle in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()  # refused before anything was simulated or written
    with pytest.raises(FigureInputError, match="summary.json|directory|JSON|method"):
        load_evaluation_summary(ev)


@pytest.mark.slow
def test_out_is_a_file_exits_2(tmp_path):
    target = tmp_path / "figs"
    target.write_text("not a folder")
    r = run_cli("figures", "--out", target, "--only", "tire_fits")
    assert r.returncode == 2 and "exists and is not a directory" in r.stderr and "Traceback" not in r.stderr
    assert target.read_text() == "not a folder"


@pytest.mark.slow
def test_unknown_figure_name_exits_2(tmp_path):
    r = run_cli("figures", "--out", tmp_path / "figs", "--only", "fig9")
    assert r.returncode == 2 and "unknown figure 'fig9'" in r.stderr and not (tmp_path / "figs").exists()


@pytest.mark.slow
def test_help_lists_figures():
    r = run_cli("figures", "--help")
    assert r.returncode == 0 and r.stdout.startswith("usage: metampc figures")
    assert "--evaluate-dir" in r.stdout and "--quick" in r.stdout
