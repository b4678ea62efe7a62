"""benchmarks/compare_runs.py: bit-for-bit comparison of two evaluate directories / bench files."""

import copy
import importlib.util
import json
import math
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location(
    "compare_runs", Path(__file__).resolve().parents[1] / "benchmarks" / "compare_runs.py")
compare_runs = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(compare_runs)


def _figures(seed: int) -> dict:
    return {"completed": True, "crashed": False, "lap_time_s": 3.6 + seed / 7.0,
            "max_boundary_violation_m": 0.0, "solver_failures": seed, "solves": 121,
            "timing": {"solve_ms": {"median": 5.3, "p95": 6.9, "p99": 18.0, "max": 585.4}},
            "rmse_vs_ground_truth": None, "rmse_vs_ground_truth_time": float("nan"),
            "path": {"X": [0.15, 0.1 / 3.0], "Y": [-1.04999, 2.0 / 3.0], "s": [0.0, 0.1],
                     "e_c": [0.0, -1.1281036910313404e-05]}}


def _write_eval(out: Path, seeds=(0, 1, 2)) -> Path:
    (out / "results").mkdir(parents=True)
    (out / "config.json").write_text(json.dumps({"methods": ["ground-truth", "mmpc"], "seed0": 0,
                                                 "tire": [3.9846, 1.274, 0.2466]}))
    for s in seeds:
        payload = {"seed": s, "methods": {"ground-truth": _figures(s), "mmpc": _figures(s + 10)}}
        (out / "results" / f"seed_{s:06d}.json").write_text(json.dumps(payload))
    (out / "summary.json").write_text(json.dumps({"methods": {"mmpc": {"median": 0.029}},
                                                  "wall_time_s": 114.6, "workers": 2,
                                                  "engine": "process-pool"}))
    return out


def _edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _run(capsys, *argv):
    code = compare_runs.main([str(a) for a in argv])
    return code, capsys.readouterr().out


def test_identical_evaluate_directories_compare_equal(tmp_path, capsys):
    a, b = _write_eval(tmp_path / "a"), _write_eval(tmp_path / "b")
    code, out = _run(capsys, "evaluate", a, b)
    assert code == 0, out
    assert "DIFFERENT" not in out and out.count("identical") == 3


def test_one_ulp_change_in_the_logged_path_is_found_and_named(tmp_path, capsys):
    a, b = _write_eval(tmp_path / "a"), _write_eval(tmp_path / "b")
    x = 2.0 / 3.0
    _edit(b / "results" / "seed_000001.json",
          lambda d: d["methods"]["mmpc"]["path"]["Y"].__setitem__(1, math.nextafter(x, 1.0)))
    code, out = _run(capsys, "evaluate", a, b)
    assert code == 1
    assert "results/seed_000001.json:methods/mmpc/path/Y[1]" in out
    assert repr(x) in out and repr(math.nextafter(x, 1.0)) in out


def test_timing_and_run_metadata_changes_are_ignored(tmp_path, capsys):
    a, b = _write_eval(tmp_path / "a"), _write_eval(tmp_path / "b")
    _edit(b / "results" / "seed_000002.json",
          lambda d: d["methods"]["ground-truth"]["timing"]["solve_ms"].update(median=9.9, max=1e3))
    _edit(b / "summary.json", lambda d: d.update(wall_time_s=50.0, workers=1, engine="in-process"))
    code, out = _run(capsys, "evaluate", a, b)
    assert code == 0, out


def test_a_missing_seed_is_a_difference(tmp_path, capsys):
    a, b = _write_eval(tmp_path / "a"), _write_eval(tmp_path / "b", seeds=(0, 2))
    code, out = _run(capsys, "evaluate", a, b)
    assert code == 1
    assert "seed_000001.json" in out and "3 vs 2 seeds" in out


def test_a_changed_config_value_is_a_difference(tmp_path, capsys):
    a, b = _write_eval(tmp_path / "a"), _write_eval(tmp_path / "b")
    _edit(b / "config.json", lambda d: d.update(seed0=1))
    code, out = _run(capsys, "evaluate", a, b)
    assert code == 1 and "config.json:seed0" in out


def test_an_input_that_is_not_a_run_exits_2(tmp_path, capsys):
    a = _write_eval(tmp_path / "a")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as e:
        compare_runs.main(["evaluate", str(a), str(tmp_path / "empty")])
    assert e.value.code == 2 and "not a metampc evaluate --out directory" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(SystemExit) as e:
        compare_runs.main(["bench", str(tmp_path / "bad.json"), str(tmp_path / "bad.json")])
    assert e.value.code == 2 and "compare_runs.py: error:" in capsys.readouterr().err


@pytest.mark.parametrize("u, v, same", [
    (float("nan"), float("nan"), True), (None, None, True), (0.1, 0.1, True),
    (0.0, -0.0, False), (1, 1.0, False), (True, 1, False), (None, 0.0, False),
    (float("nan"), None, False),
])
def test_scalars_are_equal_only_when_identical(u, v, same):
    diffs = compare_runs.Differences()
    compare_runs.compare({"x": [u]}, {"x": [v]}, "", diffs)
    assert (diffs.count == 0) == same


_BENCH = {
    "config": {"N": 30, "Ts_s": 1.0 / 30.0, "seed": 0},
    "mpcc": {"snopt": {"median_ms": 33.6, "p95_ms": 37.0, "p99_ms": 50.3, "max_ms": 100.7,
                       "lap_time_s": 3.892500738384472, "lap_times_s": [3.892500738384472],
                       "completed": True, "failures": 0, "max_boundary_violation_m": 0.0,
                       "cold_start_ms": 900.0, "control_steps": 117, "simulated_s": 3.9,
                       "wall_s": 11.8, "initialize_wall_s": 1.0, "advance_wall_s": 10.8},
             "rti": {"median_ms": 4.3, "lap_time_s": 3.66, "lap_times_s": [3.66], "failures": 2,
                     "control_steps": 110, "max_boundary_violation_m": 0.001, "wall_s": 2.0}},
    "real_time_factor": {"snopt": 0.33, "rti": 1.9},
    "real_time_factor_after_initialize": {"snopt": 0.93, "rti": 2.0},
    "lap_time_vs_converged": {"snopt": 0.001, "rti": None},
    "snopt_speedup_vs_casadi_ipopt": None, "blr_update_us": 12.5,
    "meta_train_s": {"mmpc": 30.0}, "machine": {"load_average": [1.8, 0.9, 0.4]},
}


def _write_bench(path: Path, change=None) -> Path:
    data = copy.deepcopy(_BENCH)
    if change:
        change(data)
    path.write_text(json.dumps(data))
    return path


def test_bench_files_differ_only_in_times_compare_equal(tmp_path, capsys):
    a = _write_bench(tmp_path / "a.json")

    def retime(d):
        for r in d["mpcc"].values():
            for k in list(r):
                if k.endswith("_ms") or "wall" in k:
                    r[k] *= 2.0
        d["real_time_factor"]["snopt"] = 0.1
        d["real_time_factor_after_initialize"]["rti"] = 0.5
        d.update(blr_update_us=20.0, meta_train_s={"mmpc": 31.0}, machine={"load_average": [3.0]})
    b = _write_bench(tmp_path / "b.json", retime)
    code, out = _run(capsys, "bench", a, b)
    assert code == 0, out
    assert "identical" in out and "2 solvers" in out


@pytest.mark.parametrize("field, value", [("lap_time_s", math.nextafter(3.892500738384472, 4.0)),
                                          ("failures", 1), ("control_steps", 118)])
def test_bench_lap_failure_and_step_changes_are_found(tmp_path, capsys, field, value):
    a = _write_bench(tmp_path / "a.json")
    b = _write_bench(tmp_path / "b.json", lambda d: d["mpcc"]["snopt"].update({field: value}))
    code, out = _run(capsys, "bench", a, b)
    assert code == 1
    assert f"mpcc/snopt/{field}" in out
