"""Issue 37 item 3: what ``metampc race`` prints and writes.  numba's first compilation announced
and kept out of the solve times (checked against numba's own cache), the first solve apart from
the warm steps, the verdict and its exit status, the JSON's provenance (against hashlib and git),
the resolved configuration, and the plot's data (the path ending on the finish line, the band the
violation is measured from)."""

import hashlib
import json
import os
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

import metampc_drake
from metampc_drake.analysis.metrics import BAND_TOLERANCE_M, boundary_violation, path_to_finish, verdict
from metampc_drake.cli import main
from metampc_drake.cli import race as race_cli
from metampc_drake.models.track import Track
from metampc_drake.cli.provenance import git_commit, provenance

ROOT = Path(metampc_drake.__file__).resolve().parents[1]


def run(argv, capsys):
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    run.out = captured.out
    return code, captured.err


# ----------------------------------------------------------------------------- the verdict

def _figures(excursion_m, completed=True, p99=5.0):
    return {"max_boundary_violation_m": excursion_m, "laps_completed": 2 if completed else 1, "completed": completed,
            "solve_ms": None if p99 is None else {"p99": p99}}


def test_the_verdict_holds_the_band_to_its_tolerance_and_the_p99_to_the_period():
    tol = BAND_TOLERANCE_M
    assert verdict(_figures(tol), 2, 1 / 30)["within_band"]  # at the tolerance: within
    v = verdict(_figures(np.nextafter(tol, 1.0)), 2, 1 / 30)
    assert not v["within_band"] and not v["as_asked"] and v["band_excursion_mm"] == pytest.approx(1e3 * tol)
    v = verdict(_figures(0.0048, p99=40.0), 2, 1 / 30)
    assert (v["within_band"], v["within_period_p99"], v["as_asked"]) == (False, False, False)
    assert v["band_excursion_mm"] == pytest.approx(4.8) and v["control_period_ms"] == pytest.approx(1e3 / 30)
    v = verdict(_figures(0.0, completed=False, p99=None), 2, 1 / 30)
    assert (v["completed"], v["laps_completed"], v["within_period_p99"], v["as_asked"]) == (False, 1, None, False)
    assert verdict(_figures(0.002), 2, 1 / 30, tolerance_m=0.005)["within_band"]


@pytest.fixture
def fake_race(monkeypatch):
    """``metampc race`` with a finished race's figures in place of the race."""
    from metampc_drake.experiments import race as race_exp

    def install(excursion_m, completed=True):
        figures = {"controller": "nominal", "completed": completed, "laps_completed": 2 if completed else 0,
                   **_figures(excursion_m, completed)}

        def race(controller, config, **kw):
            return {**figures, "verdict": verdict(figures, config.laps, 1 / 30)}, {}
        monkeypatch.setattr(race_exp, "race", race)
        monkeypatch.setattr(race_cli, "print_race", lambda result, track, laps: print("summary"))
    return install


def test_a_race_completed_outside_the_band_exits_3_after_its_files(tmp_path, capsys, fake_race):
    fake_race(0.0048)
    code, err = run(["race", "--controller", "nominal", "--json", tmp_path / "r.json"], capsys)
    assert code == 3 and err.count("\n") == 1
    assert err == ("metampc race: the race completed 2/2 laps but left the band the MPCC enforces by 4.8 mm "
                   "(more than the 1 mm tolerance) (exit 3)\n")
    assert json.loads((tmp_path / "r.json").read_text())["verdict"]["within_band"] is False
    assert run.out == f"summary\nwrote {tmp_path / 'r.json'}\n"  # the files, then the summary
    fake_race(BAND_TOLERANCE_M)  # at the tolerance: within
    assert run(["race", "--controller", "nominal"], capsys) == (0, "")


def test_the_verdict_line_says_each_part(capsys):
    line = race_cli.verdict_line(verdict(_figures(0.0048, p99=40.0), 2, 1 / 30))
    assert line == ("verdict: 2/2 laps completed; OUTSIDE the band (4.8 mm beyond it, more than the 1 mm tolerance); "
                    "OVER the 33.3 ms control period at p99 (40.0 ms: on this machine, now)")
    line = race_cli.verdict_line(verdict(_figures(0.0, completed=False), 2, 1 / 30))
    assert line == ("verdict: 1/2 laps completed (NOT all); within the band (0.0 mm beyond it, tolerance 1 mm); "
                    "within the 33.3 ms control period at p99 (5.0 ms)")


# ----------------------------------------------------------------------------- the plot's data

def _centre_run(track, s_cum, offset=0.0):
    """A logged run whose car drives the centre line (``offset`` m to the left) at the cumulative
    progress ``s_cum``, at 2 m/s."""
    s = np.mod(s_cum, track.length)
    p = track.position(s) + offset * track.normal(s)
    state = np.zeros((len(s), 6))
    state[:, :2], state[:, 3] = p, 2.0
    return {"state": state, "progress": np.column_stack([s, s_cum])}


def test_the_path_ends_where_it_crosses_the_finish_line():
    track = Track.paper()
    L = track.length
    s_cum = np.arange(0.0, 2 * L + 0.4, 0.0137)  # samples continue 0.4 m past the finish of 2 laps
    run = _centre_run(track, s_cum, offset=0.05)
    path = path_to_finish(run, L, 2)
    before = int(np.count_nonzero(s_cum < 2 * L))
    assert len(path["X"]) == before + 1 and path["s"][-1] == 2 * L and np.all(path["s"][:-1] < 2 * L)
    end = np.array([path["X"][-1], path["Y"][-1]])
    s_end, e_c, _ = track.project(*end)
    assert min(s_end, L - s_end) < 1e-3 and e_c == pytest.approx(0.05, abs=1e-3)  # on the finish line
    assert np.array_equal(path["X"][:-1], run["state"][:before, 0])  # the samples themselves before it
    lap = path_to_finish(run, L, 1)
    assert lap["s"][-1] == L and len(lap["X"]) == int(np.count_nonzero(s_cum < L)) + 1
    unfinished = path_to_finish(run, L, 3)  # not finished: every sample
    assert len(unfinished["X"]) == len(s_cum)


def test_the_plot_draws_the_band_the_violation_is_measured_from():
    from metampc_drake.analysis.plotting import race_plot_data
    track = Track.paper()
    margin = 0.0871
    s_cum = np.linspace(0.0, 1.2 * track.length, 500)
    result = {"verdict": {"laps": 1}, "margin_m": margin}
    data = race_plot_data(track, {**_centre_run(track, s_cum), "reference": _centre_run(track, s_cum)}, result,
                          points=200)
    assert data["path"]["s"][-1] == track.length and data["reference"]["s"][-1] == track.length
    for side, edge in zip((1.0, -1.0), data["band"]):
        s = np.array([track.project(x, y)[0] for x, y in edge[:-1]])
        on = boundary_violation(track, np.column_stack([edge[:-1], np.zeros((len(s), 4))]), s, margin)
        assert np.max(on) < 1e-6  # on the band: nothing beyond it
        out = edge[:-1] + side * 1e-3 * track.normal(s)  # 1 mm outside
        beyond = boundary_violation(track, np.column_stack([out, np.zeros((len(s), 4))]), s, margin)
        assert np.allclose(beyond, 1e-3, atol=1e-6)
    assert np.allclose(data["finish"], np.array([e[0] for e in data["edges"]]))


# ----------------------------------------------------------------------------- the warm-up

def test_a_warm_up_race_leaves_the_timed_race_unchanged():
    from metampc_drake.experiments import race as exp
    from metampc_drake.experiments.race_config import RaceConfig
    config = RaceConfig(laps=1, time_limit=0.2, mpcc={"horizon": 10})
    track, tires = config.load_track(), config.plant_tires()
    first, _ = exp.run_controller("ground-truth", config, track, tires)
    record = exp.warm_up("ground-truth", config, track, tires)
    again, _ = exp.run_controller("ground-truth", config, track, tires)
    for key in ("state", "progress", "u"):
        assert np.array_equal(first[key], again[key]), key
    modules = exp.kernel_modules(config.mpcc, False)
    assert record["backend"] == config.mpcc.model_backend and (record["warm_up_s"] is None) == (not modules)


# ----------------------------------------------------------------------------- provenance

def _write(path: Path, text: str):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_git_commit_reads_heads_refs_packed_refs_and_linked_work_trees(tmp_path):
    a, b, c = "a" * 40, "0123456789abcdef" * 2 + "01234567", "f" * 64
    main_tree = tmp_path / "clone"
    git = main_tree / ".git"
    _write(git / "HEAD", "ref: refs/heads/main\n")
    _write(git / "refs/heads/main", a + "\n")
    assert git_commit(main_tree) == a
    (git / "refs/heads/main").unlink()
    _write(git / "packed-refs", f"# pack-refs with: peeled fully-peeled sorted\n{b} refs/heads/main\n^{a}\n")
    assert git_commit(main_tree) == b
    _write(git / "HEAD", c + "\n")  # detached, SHA-256 repository
    assert git_commit(main_tree) == c
    linked = tmp_path / "wt"  # a linked work tree: its HEAD its own, its refs the main one's
    _write(linked / ".git", f"gitdir: {git / 'worktrees' / 'wt'}\n")
    _write(git / "worktrees/wt/HEAD", "ref: refs/heads/feature\n")
    _write(git / "worktrees/wt/commondir", "../..\n")
    _write(git / "refs/heads/feature", a + "\n")
    assert git_commit(linked) == a
    assert git_commit(main_tree / "sub") is None  # not a work tree's top level
    assert git_commit(tmp_path / "nowhere") is None
    _write(git / "HEAD", "garbage\n")
    assert git_commit(main_tree) is None


def test_provenance_names_the_package_and_its_libraries():
    p = provenance()
    assert p["package"] == "metampc_drake" and p["version"] == metadata.version("metampc_drake")
    assert p["versions"]["numpy"] == np.__version__ and p["versions"]["python"] == ".".join(map(str, sys.version_info[:3]))


@pytest.mark.slow
def test_git_commit_is_gits(tmp_path):
    """Against git itself: this checkout (when the package runs from one), and a repository with
    a loose ref, packed refs, a detached HEAD and a linked work tree."""
    def git(*args, cwd):
        return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()
    top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=ROOT, capture_output=True, text=True)
    if top.returncode == 0 and Path(top.stdout.strip()).resolve() == ROOT:
        assert provenance()["git_commit"] == git("rev-parse", "HEAD", cwd=ROOT)
    else:
        assert provenance()["git_commit"] is None
    repo = tmp_path / "repo"
    repo.mkdir()
    env = ["-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    git("init", "-q", "-b", "main", cwd=repo)
    for i in range(2):
        (repo / "f").write_text(str(i))
        git("add", "f", cwd=repo)
        git(*env, "commit", "-qm", f"c{i}", cwd=repo)
    assert git_commit(repo) == git("rev-parse", "HEAD", cwd=repo)
    git("pack-refs", "--all", cwd=repo)
    assert not (repo / ".git/refs/heads/main").exists() and git_commit(repo) == git("rev-parse", "HEAD", cwd=repo)
    git("checkout", "-q", "--detach", "HEAD~1", cwd=repo)
    assert git_commit(repo) == git("rev-parse", "HEAD", cwd=repo)
    git("worktree", "add", "-q", "-b", "side", str(tmp_path / "side"), "main", cwd=repo)
    assert git_commit(tmp_path / "side") == git("rev-parse", "HEAD", cwd=tmp_path / "side") != git_commit(repo)


# ----------------------------------------------------------------------------- real races

@pytest.mark.slow
def test_the_race_json_records_what_made_it_and_the_plot_ends_at_the_finish(tmp_path, capsys, monkeypatch):
    """``metampc race --laps 1`` with MMPC: the JSON's provenance, checkpoint and configuration,
    the summary's figures with their units and no after-lap-1 figure, the verdict line last, and
    the plot's path ending on the finish line."""
    from metampc_drake.analysis import plotting
    from metampc_drake.data import SHIPPED, data_path
    from metampc_drake.experiments.race_config import UNSEEN_TIRE, RaceConfig
    drawn = []
    real = plotting.plot_race
    monkeypatch.setattr(plotting, "plot_race", lambda *a: (drawn.append(a), real(*a)))
    code, err = run(["race", "--laps", "1", "--json", tmp_path / "r.json", "--plot", tmp_path / "r.png"], capsys)
    assert (code, err) == (0, "")
    r = json.loads((tmp_path / "r.json").read_text())
    ckpt = data_path(SHIPPED["race-car"]["mmpc"])
    assert r["checkpoint"]["sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert r["checkpoint"]["path"] == str(ckpt.resolve())
    assert r["provenance"]["version"] == metadata.version("metampc_drake") == metampc_drake.__version__
    assert r["provenance"]["git_commit"] == git_commit(ROOT)
    config = r["config"]
    assert RaceConfig.from_dict(config).to_dict() == config  # complete: it makes the same race
    assert (config["laps"], config["seed"], tuple(config["tire"]), config["mpcc"]) == (1, 0, UNSEEN_TIRE, r["mpcc"])
    assert r["planned_force_error"] is None  # one lap: no lap after the first
    assert r["warm_solves"] == r["solves"] - 1 and r["first_solve_ms"] > 0
    assert r["verdict"] == verdict(r, 1, r["control_period_s"]) and r["verdict"]["as_asked"]
    lines = run.out.splitlines()
    assert lines[-3].startswith("verdict: 1/1 laps completed; within the band (")
    assert lines[-2:] == [f"wrote {tmp_path / 'r.json'}", f"wrote {tmp_path / 'r.png'}"]
    text = run.out
    assert "after lap 1" not in text and "tire force error" not in text
    assert f"headline: path RMSE against the ground truth's path {1e3 * r['rmse_vs_ground_truth']:.1f} mm (lap 1" in text
    assert f"peak |v| = √(v_x² + v_y²) {r['peak_speed']:.2f} m/s; peak v_x {r['peak_v_x']:.2f} m/s" in text
    assert f"solve time, {r['warm_solves']} warm steps: median {r['solve_ms']['median']:.1f} ms" in text
    assert f"first solve {r['first_solve_ms']:.1f} ms" in text
    (track, logged, result, path), = drawn
    data = plotting.race_plot_data(track, logged, result)
    end = track.project(data["path"]["X"][-1], data["path"]["Y"][-1])[0]
    assert min(end, track.length - end) < 2e-3 and data["path"]["s"][-1] == track.length
    assert np.all(np.diff(data["path"]["s"][-5:]) > 0) and data["reference"]["s"][-1] == track.length
    assert Path(path).stat().st_size > 10_000


@pytest.mark.slow
def test_a_nominal_race_completes_outside_the_band_and_exits_3(tmp_path, capsys):
    """The base tire's MPCC on the unseen tire (no learning) finishes its lap but its wrong model
    takes the car beyond the band: exit 3 with the verdict, the files written first."""
    code, err = run(["race", "--controller", "nominal", "--laps", "1", "--json", tmp_path / "r.json"], capsys)
    r = json.loads((tmp_path / "r.json").read_text())
    v = r["verdict"]
    assert r["completed"] and not v["within_band"] and v["band_excursion_mm"] > 1e3 * BAND_TOLERANCE_M
    assert v["band_excursion_mm"] == pytest.approx(1e3 * r["max_boundary_violation_m"])
    assert code == 3 and err == (f"metampc race: the race completed 1/1 laps but left the band the MPCC enforces by "
                                 f"{v['band_excursion_mm']:.1f} mm (more than the 1 mm tolerance) (exit 3)\n")
    assert "verdict: 1/1 laps completed; OUTSIDE the band" in run.out


_COLD = r"""
import json, sys
from metampc_drake.compiled import cache
names = sys.argv[1].split(",")
before = cache.cold_kernels(["guesses"])
if sys.argv[2] == "call":
    import numpy as np
    from metampc_drake.compiled import guesses
    out = np.zeros((3, 2))
    guesses.clip_guess_inputs(np.ones((3, 2)), np.ones(3), 0.0, 0.0, 0.5, 0.5, -1.0, 1.0, out)
    stats = guesses.clip_guess_inputs.stats
    print(json.dumps({"before": before, "hits": sum(stats.cache_hits.values()), "misses": sum(stats.cache_misses.values())}))
else:
    print(json.dumps({"before": before}))
"""


@pytest.mark.slow
def test_cold_kernels_are_those_numba_compiles(tmp_path):
    """In a process with an empty cache every kernel is cold and numba compiles (a cache miss); in
    the next process none is and numba loads it (a cache hit): numba's own statistics."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}

    def child(mode):
        r = subprocess.run([sys.executable, "-c", _COLD, "guesses", mode], env=env, capture_output=True, text=True,
                           timeout=300)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)
    every = ["guesses._pymax", "guesses._pymin", "guesses.clip_guess_inputs"]
    assert child("look") == {"before": every}
    assert child("call") == {"before": every, "hits": 0, "misses": 1}
    assert child("call") == {"before": [], "hits": 1, "misses": 0}


@pytest.mark.slow
def test_the_first_run_announces_the_compilation_and_keeps_it_out_of_the_solve_times(tmp_path):
    """``metampc race --laps 1`` in processes sharing an empty numba cache: the first announces
    every kernel of the race on stderr before compiling them in its warm-up, whose seconds dwarf
    every solve's; the second finds them all cached and says nothing.  (Every kernel the check
    asks for is one the race compiles: no warm cache is ever announced as cold.)"""
    from metampc_drake.compiled import cache
    from metampc_drake.control.mpcc import MpccSettings
    from metampc_drake.experiments import race as exp
    if MpccSettings().model_backend != "numba":
        pytest.skip("numba is not installed: nothing is compiled")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    kernels = len(cache.kernels(exp.kernel_modules(MpccSettings(), True)))

    def race(name):
        r = subprocess.run([sys.executable, "-m", "metampc_drake", "race", "--laps", "1", "--json", str(tmp_path / name)],
                           env=env, capture_output=True, text=True, timeout=900, cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        return r, json.loads((tmp_path / name).read_text())
    first, r1 = race("cold.json")
    lines = first.stderr.splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"metampc race: compiling {kernels} numba kernels once, about ")
    assert lines[1] == f"metampc race: compiled in {r1['compiled']['warm_up_s']:.0f} s"
    assert r1["compiled"]["cold_kernels"] == r1["compiled"]["kernels"] == kernels
    slowest_ms = max(r1["first_solve_ms"], r1["solve_ms"]["max"])
    assert 1e3 * r1["compiled"]["warm_up_s"] > 5 * slowest_ms  # the compilation is not in a solve
    second, r2 = race("warm.json")
    assert second.stderr == "" and r2["compiled"]["cold_kernels"] == 0
    for key in ("lap_times", "max_boundary_violation_m", "rmse_vs_ground_truth"):
        assert r1[key] == r2[key], key  # compiled or loaded, the same floats


def test_a_short_ground_truth_race_prints_no_figure_without_data(capsys):
    """0.2 s of the ground truth: no lap, so no lap times, no RMSE (it is the reference: said so),
    no force error; the warm steps' count is the solves but the first; the verdict last."""
    from metampc_drake.experiments import race as exp
    from metampc_drake.experiments.race_config import RaceConfig
    config = RaceConfig(laps=1, time_limit=0.2, mpcc={"horizon": 10})
    result, _ = exp.race("ground-truth", config)
    race_cli.print_race(result, config.load_track(), 1)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("ground-truth on paper (11.54 m a lap), seed 0: did NOT complete 0/1 laps [none]")
    assert lines[1] == "headline: none (the path RMSE of the other controllers is measured against this one's path)"
    assert f"solve time, {result['solves'] - 1} warm steps: " in "\n".join(lines)
    assert not any("tire force error" in line for line in lines)
    assert lines[-1].startswith("verdict: 0/1 laps completed (NOT all); within the band (0.0 mm beyond it")
