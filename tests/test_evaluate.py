"""Monte Carlo runner: resume without loss or duplicates, refused mismatches, identical results
per seed in-process, in a local process pool and on a Dask LocalCluster, summary statistics."""

import json
from collections import Counter

import numpy as np
import pytest

from metampc_drake.cli import main
from metampc_drake.experiments.race_config import UNSEEN_TIRE
from metampc_drake.experiments import evaluate as ev

# a short configuration: RTI, a short horizon, 1.5 s races (lap 1 unfinished: no RMSE, but every
# other figure and the path are computed from the simulated signals)
QUICK = dict(tire=UNSEEN_TIRE, time_limit=1.5, mpcc={"solver": "rti", "horizon": 10})
METHODS = ["ground-truth", "nominal", "mmpc"]


def _results(out):
    """Per-seed result files without the wall-clock solve times (the only figure not reproducible)."""
    files = {p.name: json.loads(p.read_text()) for p in sorted((out / ev.RESULTS).glob("seed_*.json"))}
    for payload in files.values():
        for fig in payload["methods"].values():
            assert fig.pop("timing").keys() == {"solve_ms", "first_solve_ms"}
    return files


@pytest.fixture(scope="module")
def config():
    return ev.make_config(METHODS, **QUICK)


@pytest.fixture(scope="module")
def straight(tmp_path_factory, config):
    """An uninterrupted 2-realization run, in-process."""
    out = tmp_path_factory.mktemp("straight")
    summary = ev.evaluate(config, 2, out, progress=False)
    return out, summary


@pytest.mark.slow
def test_uninterrupted_run_writes_one_file_per_seed_and_a_summary(straight):
    out, summary = straight
    assert sorted(_results(out)) == ["seed_000000.json", "seed_000001.json"]
    assert (out / "rmse_box.png").stat().st_size > 0
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["methods"].keys() == set(METHODS)
    for m in METHODS:
        assert on_disk["methods"][m]["n"] == 2
    assert summary["computed"] == 2
    # the two seeds are different noise realizations
    a, b = _results(out).values()
    assert a["methods"]["mmpc"]["path"]["X"] != b["methods"]["mmpc"]["path"]["X"]


@pytest.mark.slow
def test_resume_computes_only_what_is_missing_and_matches_the_uninterrupted_run(tmp_path, config, straight):
    out = tmp_path / "resumed"
    first = ev.evaluate(config, 1, out, progress=False, plot=False)
    assert first["computed"] == 1
    # a realization killed in flight leaves only a temporary file, and a damaged result file is redone
    (out / ev.RESULTS / ".seed_000001.json.999.tmp").write_text("{")
    second = ev.evaluate(config, 2, out, progress=False, plot=False)
    assert second["computed"] == 1
    assert not list((out / ev.RESULTS).glob(".*.tmp"))
    assert _results(out) == _results(straight[0])  # bit for bit, per seed
    again = ev.evaluate(config, 2, out, progress=False, plot=False)
    assert again["computed"] == 0 and again["methods"]["mmpc"]["n"] == 2


@pytest.mark.slow
def test_a_different_configuration_is_refused_and_nothing_is_lost(tmp_path, config, straight):
    out = tmp_path / "d"
    ev.evaluate(config, 1, out, progress=False, plot=False)
    before = _results(out)
    other = ev.make_config(METHODS, **dict(QUICK, mpcc={"solver": "snopt", "horizon": 10}))
    with pytest.raises(ev.EvaluationError, match="solver"):
        ev.evaluate(other, 1, out, progress=False, plot=False)
    assert _results(out) == before
    # through the CLI: exit 1 with the message
    rc = main(["evaluate", "--out", str(out), "--realizations", "1", "--methods", ",".join(METHODS),
               "--solver", "ipopt", "--set", "mpcc.horizon=10", "--set", "time_limit=1.5", "--quiet"])
    assert rc == 1


def test_recycled_map_replaces_each_worker_at_its_limit_with_tasks_queued():
    """12 tasks on 2 workers replaced after 3 tasks each: every task runs, no process runs more than
    3, and it finishes (a pool with ``max_tasks_per_child`` hangs here on Python 3.11–3.14,
    CPython gh-115634: evaluate stalled after 80 realizations on 2 workers)."""
    import os
    import threading
    pids = []
    t = threading.Thread(target=lambda: pids.extend(ev.recycled_map(os.getpid, [()] * 12, 2, 3)), daemon=True)
    t.start()
    t.join(timeout=120)
    assert not t.is_alive(), "recycled_map hung"
    counts = Counter(pids)
    assert len(pids) == 12 and max(counts.values()) <= 3 and len(counts) >= 4 and os.getpid() not in counts


@pytest.mark.slow
def test_recycled_pool_workers_give_identical_results(tmp_path, config, straight, monkeypatch):
    """A worker replaced after every realization (pydrake keeps each diagram alive until its process
    ends: evaluate.REALIZATIONS_PER_WORKER) gives the same figures; one worker with more
    realizations than a process may race goes to a pool too."""
    monkeypatch.setattr(ev, "REALIZATIONS_PER_WORKER", 1)
    assert ev.engine_of(1, None, 2) == "process-pool" and ev.engine_of(1, None, 1) == "in-process"
    out = tmp_path / "recycled"
    summary = ev.evaluate(config, 2, out, workers=1, progress=False, plot=False)
    assert summary["engine"] == "process-pool"
    assert _results(out) == _results(straight[0])


@pytest.mark.slow
def test_process_pool_and_dask_local_cluster_give_identical_results(tmp_path, config, straight):
    distributed = pytest.importorskip("distributed")
    pool_out = tmp_path / "pool"
    ev.evaluate(config, 2, pool_out, workers=2, progress=False, plot=False)
    assert _results(pool_out) == _results(straight[0])
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        dask_out = tmp_path / "dask"
        summary = ev.evaluate(config, 2, dask_out, scheduler=cluster.scheduler_address, progress=False,
                              plot=False)
    assert summary["engine"] == "dask"
    assert _results(dask_out) == _results(straight[0])


def test_box_stats_against_numpy_and_tukey_whiskers():
    rng = np.random.default_rng(3)
    v = np.concatenate([rng.normal(1.0, 0.1, 200), [5.0, -3.0]])
    s = ev.box_stats(v)
    q1, med, q3 = np.quantile(v, [0.25, 0.5, 0.75])
    assert (s["q1"], s["median"], s["q3"]) == pytest.approx((q1, med, q3), rel=1e-12)
    iqr = q3 - q1
    inside = v[(v >= q1 - 1.5 * iqr) & (v <= q3 + 1.5 * iqr)]
    assert s["whisker_low"] == inside.min() and s["whisker_high"] == inside.max()
    assert s["n_outliers"] >= 2 and s["whisker_high"] < 5.0


def test_cli_rejects_unknown_methods(capsys):
    assert main(["evaluate", "--out", "x", "--methods", "mmpc,foo"]) == 2
    err = capsys.readouterr().err
    assert "foo" in err and err.count("\n") == 1


def test_shipped_checkpoints_are_named_and_a_changed_checkpoint_is_refused(tmp_path):
    import shutil
    from metampc_drake.cli import SHIPPED, data_path
    config = ev.make_config(["mmpc", "alpaca"], **QUICK)
    assert config["checkpoints"]["mmpc"] == {"shipped": SHIPPED["race-car"]["mmpc"],
                                             "sha256": ev._sha256(data_path(SHIPPED["race-car"]["mmpc"]))}
    mine = tmp_path / "mine.pt"
    shutil.copy(data_path(SHIPPED["race-car"]["mmpc"]), mine)
    config = ev.make_config(["mmpc"], checkpoints={"mmpc": str(mine)}, **QUICK)
    assert config["checkpoints"]["mmpc"]["path"] == str(mine.resolve())
    mine.write_bytes(mine.read_bytes() + b"\0")
    with pytest.raises(ev.EvaluationError, match="differs"):
        ev.evaluate(config, 1, tmp_path / "out", progress=False, plot=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("changes", [{}, {"rti": {"qp_solver": "clarabel"}}, {"rti": {"band_tightening": 0.0015}},
                                     {"bounds": {"slip_max": None}},
                                     {"bounds": {"slip_max": 0.3}, "rti": {"qp_solver": "piqp", "iterations": 1}}])
def test_every_controller_and_the_reference_share_one_mpcc_configuration(monkeypatch, changes):
    """Like for like: the reference race and every compared controller get the same MPCC settings
    (QP solver, tightening, QPs per step, slip bound), which the configuration records; ``metampc race`` too."""
    from metampc_drake.control.mpcc import MpccSettings
    from metampc_drake.experiments import race as exp
    from metampc_drake.experiments.race_config import RaceConfig
    from metampc_drake.models.tires import base_tire_pair
    from metampc_drake.models.track import Track
    settings = MpccSettings(solver="rti", horizon=10).replace(**changes)
    config = ev.make_config(["ground-truth", "nominal"], **{**QUICK, "mpcc": settings})
    assert config["race"]["mpcc"] == settings.to_dict()
    built = []

    def record(track, tires, mpcc, alpha, **kwargs):
        s = mpcc.settings
        built.append((s.rti.qp_solver, s.rti.band_tightening, s.rti.iterations, s.bounds.slip_max))
        if len(built) in (2, 4):
            raise _Stop
        return real(track, tires, mpcc, alpha, **kwargs)

    real = exp.simulate_race
    monkeypatch.setattr(exp, "simulate_race", record)
    with pytest.raises(_Stop):
        ev.realization(config, 0)  # the reference race, then the nominal controller's
    want = (settings.rti.qp_solver, settings.rti.band_tightening, settings.rti.iterations, settings.bounds.slip_max)
    assert built == [want, want]
    race = RaceConfig(time_limit=0.2, mpcc=settings)
    with pytest.raises(_Stop):
        exp.race("nominal", race, track=Track.paper(), tires=base_tire_pair())  # the controller, then its reference
    assert built == [want] * 4


class _Stop(Exception):
    pass


def test_rti_settings_conflicting_with_the_solver_are_usage_errors(capsys):
    """A band tightening is the RTI's: with an NLP solver it is refused before any work (exit 2),
    in ``race`` and ``evaluate``, by the setting's own check, naming it."""
    for command in (["race"], ["evaluate", "--out", "x"]):
        assert main([*command, "--set", "mpcc.rti.band_tightening=0.001", "--solver", "snopt"]) == 2
        assert "rti.band_tightening is for solver rti" in capsys.readouterr().err


def test_rti_tightening_is_refused_for_an_nlp_solver():
    with pytest.raises(ValueError, match="rti.band_tightening is for solver rti"):
        ev.make_config(["nominal"], **{**QUICK, "mpcc": {"solver": "snopt", "rti": {"band_tightening": 0.001}}})


def test_rti_tightening_reaches_the_race_controller(monkeypatch, capsys):
    """``metampc race --set mpcc.rti.band_tightening=M`` gives the raced controller
    ``Mpcc.settings.rti.band_tightening`` = M; refused without the RTI solver and for a negative M."""
    from metampc_drake.experiments import race as exp
    built = []

    def stop(track, tires, mpcc, alpha, **kwargs):
        built.append((mpcc.settings.rti.band_tightening, mpcc.margin))
        raise _Stop

    monkeypatch.setattr(exp, "simulate_race", stop)
    assert main(["race", "--controller", "ground-truth", "--solver", "rti", "--set",
                 "mpcc.rti.band_tightening=0.0015"]) == 4
    assert "unexpected error _Stop" in capsys.readouterr().err  # (the race replaced: a "bug")
    from metampc_drake.experiments.race_config import RaceConfig
    from metampc_drake.models.track import Track
    assert built == [(0.0015, RaceConfig().mpcc.edge_distance(Track.paper()))]  # not narrowed by the tightening
    assert main(["race", "--set", "mpcc.rti.band_tightening=0.002", "--solver", "snopt"]) == 2
    assert "rti.band_tightening is for solver rti" in capsys.readouterr().err
    assert main(["race", "--solver", "rti", "--set", "mpcc.rti.band_tightening=-1"]) == 2
    assert "--set: mpcc.rti.band_tightening must be ≥ 0" in capsys.readouterr().err


def test_noise_floor_pairs_consecutive_completed_seeds():
    """``path_rmse`` is the equal-progress RMSE of two logged paths (a constant 3 mm offset is 3 mm,
    a path against itself 0); ``noise_floor`` pairs seed k+1 with seed k only when both finished."""
    s = np.linspace(0.0, 11.0, 300)
    path = {"s": s.tolist(), "e_c": (0.02 * np.sin(s)).tolist()}
    moved = {"s": (s + 0.001).tolist(), "e_c": (0.02 * np.sin(s + 0.001) + 0.003).tolist()}
    assert ev.path_rmse(path, path) == 0.0
    assert ev.path_rmse(moved, path) == pytest.approx(0.003, abs=1e-5)
    figs = {k: {"completed": True, "path": path if k % 2 else moved} for k in (0, 1, 2, 4, 5)}
    figs[5]["completed"] = False
    floors = ev.noise_floor(figs)
    assert len(floors) == 2 and floors == pytest.approx([0.003, 0.003], abs=1e-5)
