"""The race-car diagram (builders.build_race_diagram) and the race experiment (experiments.race,
``metampc race``): wiring, rates and log alignment, closed-loop laps with the RTI MPCC on both
tracks, determinism, failure injection, the figure helpers against independent computations, and
the command line (exit codes, JSON, messages).

Closed-loop laps use ``solver="rti"`` (one linearization and one Clarabel QP per 1/30 s step, the fast
solver).
"""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from metampc_drake.analysis import metrics
from metampc_drake.builders import RACE_CONTROL_DT, RACE_PLANT_DT, build_race_diagram
from metampc_drake.control.mpcc import ground_truth_mpcc
from metampc_drake.experiments import race as exp
from metampc_drake.experiments.race_config import RaceConfig
from metampc_drake.models import race_car as rc
from metampc_drake.models.race_car import PAPER_PARAMS
from metampc_drake.models.tires import PacejkaTire, TirePair, base_tire_pair, front_from_rear
from metampc_drake.models.track import Track
from metampc_drake.systems.mpc_controller import STATS

DATA = Path(__file__).parent / "data"
ORCA_JSON = DATA / "orca_track.json"
SOLVES, FAILURES, SUCCESS = STATS.index("solves"), STATS.index("failures"), STATS.index("success")


@pytest.fixture(scope="module")
def track():
    return Track.paper()


@pytest.fixture(scope="module")
def tires():
    return base_tire_pair(PAPER_PARAMS)


def gt_race(track, tires, seed, **kwargs):
    mpcc, alpha = exp.make_controller("ground-truth", track, tires, solver="rti")
    run = exp.simulate_race(track, tires, mpcc, alpha, laps=1, seed=seed, **kwargs)
    return mpcc, run


@pytest.fixture(scope="module")
def paper_runs(track, tires):
    """Ground-truth RTI laps of the paper track: seed 0 twice, seed 1 once."""
    mpcc, run0 = gt_race(track, tires, 0)
    _, run0b = gt_race(track, tires, 0)
    _, run1 = gt_race(track, tires, 1)
    return mpcc, run0, run0b, run1


# ----------------------------------------------------------------------------- 1. builder

def test_builder_wiring_rates_and_log_alignment(track):
    # a non-base tire, so that "the true tires" in the check below are really the plant's
    rear = PacejkaTire(3.0, 1.3, 0.24)
    true_tires = TirePair(front_from_rear(rear, PAPER_PARAMS), rear)
    mpcc, alpha = ground_truth_mpcc(track, true_tires, solver="rti", horizon=12)
    bundle = build_race_diagram(track, true_tires, mpcc, alpha, noise=True)
    d = bundle.diagram

    # named systems
    for name in ("plant", "mpcc", "alpha", "process_noise"):
        assert d.HasSubsystemNamed(name), name
    assert d.GetSubsystemByName("plant") is bundle.plant
    assert d.GetSubsystemByName("mpcc") is bundle.controller
    assert bundle.controller.problem is mpcc
    np.testing.assert_array_equal(
        d.GetSubsystemByName("alpha").get_output_port().Eval(
            d.GetSubsystemByName("alpha").CreateDefaultContext()), alpha)

    # connections: (destination system, input port) -> (source system, output port)
    conns = {(dst.get_name(), dst.get_input_port(i).get_name()):
             (src.get_name(), src.get_output_port(o).get_name())
             for (dst, i), (src, o) in d.connection_map().items()}
    expected = {
        ("mpcc", "state"): ("plant", "state"),
        ("mpcc", "alpha"): ("alpha", "y0"),
        ("plant", "u"): ("mpcc", "control"),
        ("plant", "process_noise"): ("process_noise", "output"),
        ("log_state", "data"): ("plant", "state"),
        ("log_progress", "data"): ("plant", "progress"),
        ("log_tire", "data"): ("plant", "tire"),
        ("log_u", "data"): ("mpcc", "control"),
        ("log_solve_stats", "data"): ("mpcc", "solve_stats"),
    }
    assert conns == expected
    assert set(bundle.loggers) == {"state", "progress", "tire", "u", "solve_stats"}

    assert RACE_PLANT_DT == 1 / 120 and RACE_CONTROL_DT == 1 / 30
    # periodic updates: plant at 120 Hz from t = 0, controller at 30 Hz offset by 2/3 plant step
    plant_attr = bundle.plant.GetUniquePeriodicDiscreteUpdateAttribute()
    assert plant_attr.period_sec() == pytest.approx(1 / 120, abs=1e-15)
    assert plant_attr.offset_sec() == 0.0
    ctrl_attr = bundle.controller.GetUniquePeriodicDiscreteUpdateAttribute()
    assert ctrl_attr.period_sec() == pytest.approx(1 / 30, abs=1e-15)
    assert ctrl_attr.offset_sec() == pytest.approx(1 / 180, abs=1e-15)
    assert 0 < ctrl_attr.offset_sec() < plant_attr.period_sec()

    # without noise: log alignment against an independent RK4 roll of the logged pairs
    bundle = build_race_diagram(track, true_tires, mpcc, alpha, noise=False)
    assert not bundle.diagram.HasSubsystemNamed("process_noise")
    sim = Simulator(bundle.diagram)
    ctx = sim.get_mutable_context()
    sim.Initialize()
    T_END = 0.5
    sim.AdvanceTo(T_END)
    logs = {n: lg.FindLog(ctx) for n, lg in bundle.loggers.items()}
    for name, period in (("state", 1 / 120), ("progress", 1 / 120), ("tire", 1 / 120),
                         ("u", 1 / 120), ("solve_stats", 1 / 30)):
        t = logs[name].sample_times()
        n = int(round(T_END / period)) + 1
        np.testing.assert_allclose(t, np.arange(n) * period, rtol=0, atol=1e-12, err_msg=name)
    X = logs["state"].data().T
    U = logs["u"].data().T
    n_sub = bundle.plant.n_substeps
    changes = 0
    for k in range(len(X) - 1):
        pred = rc.rk4_step(X[k], U[k], 1 / 120, true_tires, PAPER_PARAMS, n_sub)
        np.testing.assert_allclose(pred, X[k + 1], rtol=0, atol=1e-12, err_msg=f"k={k}")
        # the input is held by the controller for 4 plant steps; it changes between k=4j and 4j+1
        if k >= 1 and k % 4 != 1:
            np.testing.assert_array_equal(U[k], U[k - 1])
        if k >= 1 and k % 4 == 1 and np.max(np.abs(U[k] - U[k - 1])) > 1e-4:
            # the check discriminates: the previous input does not reproduce x_{k+1}
            wrong = rc.rk4_step(X[k], U[k - 1], 1 / 120, true_tires, PAPER_PARAMS, n_sub)
            assert np.max(np.abs(wrong - X[k + 1])) > 1e-7
            changes += 1
    assert changes >= 5
    # the car moved off the start, on the true (non-base) tires
    assert X[-1, 3] > 0.5
    # 30 Hz stats: the sample at j/30 follows the initial solve and the j periodic solves
    S = logs["solve_stats"].data().T
    np.testing.assert_array_equal(S[:, SOLVES], np.arange(1, len(S) + 1))
    assert np.all(S[:, SUCCESS] == 1.0) and np.all(S[:, FAILURES] == 0.0)


# ----------------------------------------------------------------------------- 2./3. laps

def check_clean_lap(run, track, mpcc, t_range):
    fig = metrics.figures(run, track, 1, mpcc.margin)
    assert fig["completed"] and fig["laps_completed"] == 1
    assert run["progress"][-1, 1] >= track.length
    (lap,) = fig["lap_times"]
    # independent crossing time of s_cum = L on the (monotone over the lap) 120 Hz progress log
    s_cum = run["progress"][:, 1]
    i = int(np.flatnonzero(s_cum >= track.length)[0])
    assert np.all(np.diff(s_cum[: i + 1]) > -1e-9)
    assert lap == pytest.approx(np.interp(track.length, s_cum[: i + 1], run["t"][: i + 1]), abs=1e-9)
    assert t_range[0] <= lap <= t_range[1]
    assert fig["max_boundary_violation_m"] <= 0.01
    assert fig["solver_failures"] == 0
    # initial solve + one per 1/30 s; the run ends on a 1/30 s sample after that sample's solve
    assert fig["solves"] == len(run["t_control"])
    assert 1.0 < fig["peak_speed"] < 5.5  # v_x ≤ 5 m/s in the MPCC
    return fig


@pytest.mark.slow
def test_ground_truth_lap_on_paper_track(paper_runs, track):
    mpcc, run0, _, _ = paper_runs
    check_clean_lap(run0, track, mpcc, (2.5, 6.0))
    # the stop rule: the simulation ends in the 0.5 s chunk in which the lap is completed
    fig = metrics.figures(run0, track, 1, mpcc.margin)
    assert fig["simulated_s"] - fig["lap_times"][0] <= 0.5 + 1e-9
    assert run0["state"].shape == (len(run0["t"]), 6)


@pytest.mark.slow
def test_same_seed_is_bit_identical_other_seed_differs(paper_runs):
    _, run0, run0b, run1 = paper_runs
    for key in ("state", "progress", "u", "tire"):
        np.testing.assert_array_equal(run0[key], run0b[key], err_msg=key)
    np.testing.assert_array_equal(run0["t"], run0b["t"])
    n = min(len(run0["state"]), len(run1["state"]))
    assert n > 100
    assert not np.array_equal(run0["state"][:n], run1["state"][:n])
    # the difference is the noise, not a different start: identical initial state
    np.testing.assert_array_equal(run0["state"][0], run1["state"][0])
    assert np.max(np.abs(run0["state"][1:n, 3:] - run1["state"][1:n, 3:])) > 1e-3


def test_monte_carlo_logs_are_the_full_logs_of_the_same_race(track, tires):
    """``full_logs=False`` (evaluate) leaves out the tire, estimate and plan logs and changes no
    logged signal of the race: a learning controller, 1 s."""
    from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
    from metampc_drake.data import SHIPPED, data_path
    model = feature_model_from_checkpoint(data_path(SHIPPED["race-car"]["mmpc"]))
    runs = []
    for full in (True, False):
        mpcc, alpha = exp.make_controller("mmpc", track, tires, solver="rti", model=model)
        runs.append(exp.simulate_race(track, tires, mpcc, alpha, laps=1, seed=2, time_limit=1.0,
                                      tire_model=model, full_logs=full))
    full, lean = runs
    assert {"tire", "alpha_mean", "plan"} <= set(full) and not {"tire", "alpha_mean", "plan"} & set(lean)
    for key in ("state", "progress", "u", "t", "t_control", "estimator_stats"):
        np.testing.assert_array_equal(full[key], lean[key], err_msg=key)
    np.testing.assert_array_equal(full["solve_stats"][:, 1:], lean["solve_stats"][:, 1:])  # col 0: wall ms


@pytest.mark.slow
def test_ground_truth_lap_on_orca_track(tires):
    orca = Track.from_orca_json(ORCA_JSON)
    assert orca.length == pytest.approx(17.85, abs=0.05)
    mpcc, run = gt_race(orca, tires, 0)
    check_clean_lap(run, orca, mpcc, (3.0, 12.0))


# ----------------------------------------------------------------------------- 4. failures

@pytest.mark.slow
def test_injected_failures_are_counted_and_fall_back_on_the_plan(track, tires):
    # the races' RTI (2 QPs, 2 more while a plan breaks the dynamics): with one QP a plan shifted
    # twice after an injected failure can fail for real late in the lap (its dynamics residual)
    mpcc, alpha = exp.make_controller("ground-truth", track, tires, solver="rti", rti={"iterations": 2, "extra_iterations": 2})
    original = mpcc.solve
    calls = []  # (injected, returned z, returned u)

    def flaky_solve(x0, alpha_, guess=None):
        sol, z = original(x0, alpha_, guess)
        injected = (len(calls) + 1) % 4 == 0 and sol.success
        calls.append((injected, np.array(z, copy=True), np.array(sol.u, copy=True), sol.success))
        if injected:
            sol = dataclasses.replace(sol, success=False)
        return sol, z

    mpcc.solve = flaky_solve
    run = exp.simulate_race(track, tires, mpcc, alpha, laps=1, seed=0)
    fig = metrics.figures(run, track, 1, mpcc.margin)
    injected = [c[0] for c in calls]
    assert all(c[3] for c in calls), "a genuine failure would make the count ambiguous"
    assert sum(injected) == len(calls) // 4 >= 20
    assert fig["completed"] and len(fig["lap_times"]) == 1
    assert fig["solver_failures"] == sum(injected)
    assert int(run["final_solve_stats"][SOLVES]) == len(calls)
    # the 30 Hz log: sample j shows call j (0 = initialization), failures cumulative
    S = run["solve_stats"]
    j = np.arange(len(S))
    np.testing.assert_array_equal(S[:, SUCCESS], [0.0 if injected[i] else 1.0 for i in j])
    np.testing.assert_array_equal(S[:, FAILURES], np.cumsum([injected[i] for i in j]))
    # applied inputs: call c ≥ 1 acts at (c−1)/30 + 1/180, i.e. from plant sample 4(c−1)+1 on;
    # an injected failure applies the next input of the previous (successful) plan
    U = run["u"]
    checked = 0
    for c in range(1, len(calls)):
        k = 4 * (c - 1) + 1
        if k >= len(U):
            break
        if injected[c]:
            np.testing.assert_array_equal(U[k], mpcc.inputs_of(calls[c - 1][1])[1])
            checked += 1
        else:
            np.testing.assert_array_equal(U[k], calls[c][2])
    assert checked >= 20


# ----------------------------------------------------------------------------- 5. metric helpers

def test_lap_times_linear_interpolation():
    # hand case: L = 1, crossings of 1 at t = 1.5 and of 2 at t = 3
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    s = np.array([0.0, 0.5, 1.5, 2.0, 2.5])
    assert metrics.lap_times(t, s, 1.0, 2) == pytest.approx([1.5, 1.5], abs=1e-12)
    assert metrics.lap_times(t, s, 1.0, 3) == pytest.approx([1.5, 1.5], abs=1e-12)  # 3rd not reached
    assert metrics.lap_times(t, s, 1.0, 1) == pytest.approx([1.5], abs=1e-12)
    assert metrics.lap_times(t, s, 3.0, 1) == []
    # a backwards dip before the line: the first crossing counts
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    s = np.array([0.0, 0.9, 1.2, 0.8, 1.6, 2.4])
    assert metrics.lap_times(t, s, 1.0, 2) == pytest.approx([1.0 + 0.1 / 0.3, 4.5 - (1.0 + 0.1 / 0.3)])
    # random monotone progress: crossings from numpy's interpolation of the inverse
    rng = np.random.default_rng(7)
    t = np.cumsum(rng.uniform(0.005, 0.02, 2000))
    s = np.cumsum(rng.uniform(0.0, 0.05, 2000))
    L = 11.3
    laps = int(s[-1] // L)
    assert laps >= 3
    cross = np.r_[0.0, np.interp(L * np.arange(1, laps + 1), s, t)]
    np.testing.assert_allclose(metrics.lap_times(t, s, L, laps), np.diff(cross), rtol=0, atol=1e-9)


def test_boundary_violation_known_overshoot(track):
    margin = 0.03
    s = np.array([0.1, 1.7, 3.3, 5.0, 7.5, 10.9])
    p, n = track.position(s), track.normal(s)
    left, right = track.half_widths(s)
    assert np.all(left > 0.2) and np.all(right > 0.2)
    x = np.zeros((len(s), 6))

    def at(offset):  # offset m to the left of the centre line at s
        x[:, :2] = p + offset[:, None] * n
        return metrics.boundary_violation(track, x, s, margin)

    np.testing.assert_array_equal(at(np.zeros_like(s)), 0.0)
    d = np.array([0.001, 0.01, 0.02, 0.05, 0.1, 0.004])
    np.testing.assert_allclose(at(left - margin + d), d, rtol=0, atol=1e-9)  # beyond the left band
    np.testing.assert_allclose(at(-(right - margin + d)), d, rtol=0, atol=1e-9)  # right
    np.testing.assert_allclose(at(left + d), margin + d, rtol=0, atol=1e-9)  # beyond the edge itself
    np.testing.assert_array_equal(at(left - margin - d), 0.0)  # inside the band
    np.testing.assert_array_equal(at(-(right - margin - d)), 0.0)


def test_violation_counts_only_the_samples_of_the_race(track):
    """``max_boundary_violation_m`` is over the samples before the finish: the simulation stops at
    the end of a 0.5 s chunk, and what the car does after its last lap is not the race's."""
    L = track.length
    s = np.linspace(0.0, 1.2 * L, 200)
    p, n = track.position(np.mod(s, L)), track.normal(np.mod(s, L))
    left, _ = track.half_widths(np.mod(s, L))
    offset = np.where(s >= L, left + 0.05, 0.0)  # 5 cm beyond the edge after the finish
    x = np.zeros((len(s), 6))
    x[:, :2] = p + offset[:, None] * n
    x[:, 3] = 3.0
    run = {"state": x, "progress": np.column_stack([np.mod(s, L), s]), "t": np.arange(len(s)) / 120.0,
           "solve_stats": np.ones((len(s), 6)), "final_solve_stats": np.array([0.0, 1.0, 0.0, 50.0, 0.0, 1.0])}
    assert metrics.figures(run, track, 1, 0.03)["max_boundary_violation_m"] == 0.0
    assert metrics.figures(run, track, 2, 0.03)["max_boundary_violation_m"] == pytest.approx(0.08, abs=1e-9)


@pytest.mark.slow
def test_rmse_equal_time(paper_runs, track):
    _, run, _, _ = paper_runs
    assert metrics.rmse_equal_time(run, run, track.length) == 0.0
    shifted = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in run.items()}
    shifted["state"][:, 0] += 0.01
    assert metrics.rmse_equal_time(shifted, run, track.length) == pytest.approx(0.01, rel=1e-9)
    assert metrics.rmse_equal_time(run, shifted, track.length) == pytest.approx(0.01, rel=1e-9)
    # only the first lap counts: samples from the lap's end on are ignored
    end = int(np.flatnonzero(run["progress"][:, 1] >= track.length)[0])
    shifted["state"][end:, :2] += 100.0
    assert metrics.rmse_equal_time(shifted, run, track.length) == pytest.approx(0.01, rel=1e-9)
    # a run that never completes a lap has no first-lap RMSE
    unfinished = dict(run, progress=run["progress"] * 0.5)
    assert metrics.rmse_equal_time(unfinished, run, track.length) is None
    # at equal time steps over the shorter first lap: independent RMSE of a 3-4-5 offset
    other = dict(run, state=run["state"].copy(), progress=run["progress"].copy())
    short = end - 40
    other["progress"][short:, 1] = track.length + 1.0  # this run "finishes" earlier
    other["state"][:, 0] += 0.03
    other["state"][:, 1] += 0.04
    other["state"][short:, :2] += 5.0  # outside the shorter first lap
    assert metrics.rmse_equal_time(other, run, track.length) == pytest.approx(0.05, rel=1e-9)


@pytest.mark.slow
def test_rmse_equal_progress_measures_path_offsets_not_timing(paper_runs, track):
    _, run, _, _ = paper_runs
    assert metrics.rmse_equal_progress(run, run, track) == 0.0
    s = run["progress"][:, 0]
    normal = track.normal(s)
    # the same lap moved 1 cm to the left across the track: exactly 1 cm at equal progress
    moved = dict(run, state=run["state"].copy())
    moved["state"][:, :2] += 0.01 * normal
    assert metrics.rmse_equal_progress(moved, run, track) == pytest.approx(0.01, rel=1e-9)
    # the same lap driven 5 samples (42 ms) later: at equal time metres apart, at equal
    # progress nearly the same path (only the interpolation between 120 Hz samples differs)
    lag = 5
    late = {k: (np.concatenate([np.repeat(v[:1], lag, axis=0), v[:-lag]]) if k in ("state", "progress")
                else v) for k, v in run.items()}
    assert metrics.rmse_equal_time(late, run, track.length) > 0.05
    assert metrics.rmse_equal_progress(late, run, track) < 1e-3
    # a lap 1 that never ends has no figure
    assert metrics.rmse_equal_progress(dict(run, progress=run["progress"] * 0.5), run, track) is None


# ----------------------------------------------------------------------------- 6. CLI

def run_cli(*args, cwd=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "metampc_drake", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_cli_race_json(tmp_path):
    r = run_cli("race", "--controller", "ground-truth", "--laps", "1", "--solver", "rti", "--json", "out.json",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["completed"] is True
    assert out["laps_completed"] == 1
    assert isinstance(out["lap_times"], list) and len(out["lap_times"]) == 1
    assert 2.5 <= out["lap_times"][0] <= 6.0
    assert 0.0 <= out["max_boundary_violation_m"] <= 0.01
    ms = out["solve_ms"]
    assert set(ms) == {"median", "p95", "p99", "max"}
    assert 0 < ms["median"] <= ms["p95"] <= ms["p99"] <= ms["max"]
    assert out["solver_failures"] == 0
    assert 1.0 < out["peak_speed"] < 5.5
    assert out["rmse_vs_ground_truth"] is None
    assert out["controller"] == "ground-truth" and out["solver"] == "rti" and out["seed"] == 0
    assert out["track"]["name"] == "paper"
    assert out["track"]["length_m"] == pytest.approx(Track.paper().length)
    assert out["horizon"] == 25
    assert out["plant_period_s"] == pytest.approx(1 / 120) and out["control_period_s"] == pytest.approx(1 / 30)
    assert "completed 1/1 laps" in r.stdout


def _orca():
    return json.loads(ORCA_JSON.read_text())


def _with_nan():
    d = _orca()
    d["Y_o"][17] = float("nan")
    return json.dumps(d)  # writes the NaN literal, which json.loads accepts


def _too_few():
    return json.dumps({k: v[:5] for k, v in _orca().items()})


@pytest.mark.slow
@pytest.mark.parametrize("name, content, message", [
    ("nan.json", _with_nan, "track array 'Y_o' contains NaN/inf (first at index 17)"),
    ("few.json", _too_few, "track has too few points: 5 < 10"),
    ("garbage.json", lambda: "{ this is not json", "is not valid JSON"),
    ("binary.json", lambda: b"\xff\xfe\x00\x81\x92 not utf-8", "cannot read track file"),
    ("missing.json", None, "cannot read track file"),
])
def test_cli_bad_track_exits_1(tmp_path, name, content, message):
    path = tmp_path / name
    if content is not None:
        data = content()
        if isinstance(data, bytes):
            path.write_bytes(data)
        else:
            path.write_text(data)
    r = run_cli("race", "--laps", "1", "--solver", "rti", "--track", path, "--json", "out.json",
                cwd=tmp_path)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("metampc: error: ")
    assert message in lines[0]
    assert name in lines[0]  # names the file
    assert not (tmp_path / "out.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("value, reason", [("1,2", "must have 3 numbers, got 2"), ("a,b,c", "must be a number, got 'a'"),
                                           ("1,2,-3", "must hold numbers > 0, got -3"),
                                           ("1,2,3,4", "must have 3 numbers, got 4"),
                                           ("1,nan,3", "must be a finite number, got 'nan'"),
                                           ("0,1,1", "must hold numbers > 0, got 0")])
def test_cli_bad_tire_exits_2(tmp_path, value, reason):
    r = run_cli("race", "--tire", value, "--laps", "1", "--solver", "rti", "--json", "out.json",
                cwd=tmp_path)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.startswith("metampc race: error: ") and r.stderr.count("\n") == 1  # one line, no usage
    assert f"--tire: tire {reason}" in r.stderr  # the flag and the setting it sets, and why
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_mmpc_completes_a_lap_on_an_unseen_tire():
    """Algorithm 1 in the race diagram: the shipped MMPC tire features, adapted online by the
    TireForceEstimator, drive a tire that is none of the 7 meta-training tasks around the track."""
    from metampc_drake.cli import SHIPPED, data_path
    from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
    from metampc_drake.models.tires import PacejkaTire, TirePair, all_task_tire_pairs, front_from_rear

    rear = PacejkaTire(3.9846, 1.2740, 0.2466)  # the base tire with B, C, D each × 1.2
    assert all(abs(p.rear.D - rear.D) > 1e-3 or abs(p.rear.C - rear.C) > 1e-3 for p in all_task_tire_pairs())
    tires = TirePair(front_from_rear(rear), rear)
    model = feature_model_from_checkpoint(str(data_path(SHIPPED["race-car"]["mmpc"])))
    track = Track.paper()
    result, run = exp.race("mmpc", RaceConfig(laps=1, seed=0, mpcc={"solver": "rti"}), model=model, track=track, tires=tires)
    assert result["completed"] and result["max_boundary_violation_m"] <= 0.01
    # the estimator learned: its weights moved from the prior and it accepted most 120 Hz steps
    alpha = run["alpha_mean"]
    assert np.linalg.norm(alpha[-1] - model.prior_mean.ravel()) > 1e-3
    stats = run["estimator_stats"][-1]
    assert stats[0] > 0.8 * (stats[0] + stats[1])
    # the learned rear force at the slips driven matches the true tire better than the prior does
    s = np.linspace(-0.15, 0.15, 31)
    Phi = model.features.batch(s)
    E = model.num_features
    err_learned = np.abs(Phi @ alpha[-1][E:] - rear(s)).max()
    err_prior = np.abs(Phi @ model.prior_mean[1] - rear(s)).max()
    assert err_learned < err_prior


def test_planned_force_error_evaluates_each_plan_with_its_own_weights(track):
    """``planned_force_error`` scores a plan with the tire weights it was computed with (the
    plan's α entries), not with an estimate logged later: on plans whose α is the least-squares
    fit of the true tires plus a known δ on the rear, the error is Φ(s)ᵀδ at the plan's slips to
    the fit's 0.1 mN (a garbage α log beside them changes nothing), and plans before ``t_from``
    are left out."""
    from metampc_drake.cli import SHIPPED, data_path
    from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
    model = feature_model_from_checkpoint(str(data_path(SHIPPED["race-car"]["mmpc"])))
    rear = PacejkaTire(3.9846, 1.2740, 0.2466)
    tires = TirePair(front_from_rear(rear), rear)
    mpcc, _ = exp.make_controller("mmpc", track, tires, settings=RaceConfig().mpcc, model=model)
    p, E = mpcc.layout, model.num_features
    grid = np.linspace(-0.5, 0.5, 201)
    Phi = model.features.batch(grid[:, None])
    fit = np.concatenate([np.linalg.lstsq(Phi, t(grid), rcond=None)[0] for t in (tires.front, tires.rear)])
    rng = np.random.default_rng(2)
    delta = np.zeros(2 * E)
    delta[E:] = 1e-3 * rng.normal(size=E)
    plans, expected = [], []
    for i in range(3):
        z = np.zeros(p.num_vars)
        X = np.zeros((p.N + 1, 6))
        X[:, 3], X[:, 4], X[:, 5] = rng.uniform(1.5, 3.0, p.N + 1), rng.normal(0, 0.1, p.N + 1), rng.normal(0, 1.0, p.N + 1)
        U = np.column_stack([rng.uniform(0, 1, p.N), rng.uniform(-0.2, 0.2, p.N)])
        z[p.ix], z[p.iu] = X.ravel(), U.ravel()
        z[p.ia] = fit + (i + 1) * delta
        plans.append(z)
        if i:  # the plans from t_from on
            s = mpcc.model.slip_angles(X[:p.N], U)
            expected += [np.zeros(p.N), model.features.batch(s[:, 1:2]) @ ((i + 1) * delta[E:])]
    run = {"t_control": np.array([0.0, 1 / 30, 2 / 30]), "plan": np.array(plans),
           "t_alpha": np.array([0.0, 1 / 30, 2 / 30]), "alpha_mean": np.full((3, 2 * E), 7.0)}
    got = metrics.planned_force_error(run, mpcc, model, tires, t_from=0.5 / 30)
    e = np.concatenate(expected)
    assert got["plans"] == 2
    assert got["rms_N"] == pytest.approx(np.sqrt(np.mean(e ** 2)), abs=1e-4)
    assert got["max_N"] == pytest.approx(np.max(np.abs(e)), abs=1e-4)
    assert got["max_N"] > 1e-3  # δ is visible above the fit's error


def test_a_car_that_leaves_the_track_stops_the_race_as_crashed():
    """The nominal MPCC (base-tire grip) on a plant with 30 % of it slides off the track: the race
    stops at the first check with the car beyond CRASH_DISTANCE_M, not after the 30 s lap limit."""
    from metampc_drake.models.tires import PacejkaTire, TirePair, front_from_rear
    track = Track.paper()
    rear = PacejkaTire(3.3204, 1.0617, 0.06)
    tires = TirePair(front_from_rear(rear), rear)
    mpcc, alpha = exp.make_controller("nominal", track, tires, solver="rti", horizon=10)
    run = exp.simulate_race(track, tires, mpcc, alpha, laps=1, seed=0)
    fig = metrics.figures(run, track, 1, mpcc.margin)
    assert run["crashed"] and fig["crashed"] and not fig["completed"]
    assert run["t"][-1] < exp.LAP_TIME_LIMIT_S
    off = metrics.boundary_violation(track, run["state"], run["progress"][:, 0], 0.0)
    assert off[-1] > exp.CRASH_DISTANCE_M - 0.05 and off.max() > exp.CRASH_DISTANCE_M
    checks = np.flatnonzero(np.isclose(np.mod(run["t"], 0.5), 0.0) & (run["t"] > 0))  # every 0.5 s chunk's end
    assert np.all(off[checks[:-1]] <= exp.CRASH_DISTANCE_M)  # it stopped at the first check beyond
    assert checks[-1] == len(off) - 1


@pytest.mark.slow
@pytest.mark.parametrize("changes", [{"solver": "snopt"}, {"solver": "rti"}, {"solver": "rti", "rti": {"qp_solver": "clarabel"}}])
def test_a_perfect_model_scores_zero_in_the_compared_configuration(changes):
    """Like for like: the nominal controller on a plant whose tire IS the base tire (a perfect model)
    drives its reference's lap exactly, in every configuration the races offer (the reference takes
    the same MPCC settings); the floor of every learned figure is 0."""
    base = base_tire_pair().rear
    config = RaceConfig(tire=(base.B, base.C, base.D), laps=1, mpcc=changes)
    result, run = exp.race("nominal", config, track=Track.paper())
    assert result["completed"] and result["reference"]
    assert result["rmse_vs_ground_truth"] == 0.0 and result["rmse_vs_ground_truth_time"] == 0.0
    np.testing.assert_array_equal(run["state"][:len(run["reference"]["state"])], run["reference"]["state"])
