"""Hostile and careless input on every ``metampc`` command (issue 17): one rule for the exit status
(2 a bad argument, 1 a bad file, 3 a run that did not do what was asked, 4 an unexpected error),
one line on stderr and no traceback; output paths checked before any work; only the outputs asked
for are written.  In process through ``cli.main`` (the work itself is replaced where a command
would otherwise race), every input built in the test.
"""

import json
import logging

import pytest

from metampc_drake import cli
from metampc_drake.cli import common, main
from metampc_drake.cli import race as race_cli


def run(argv, capsys):
    """(exit status, stderr) of ``metampc ARGV`` in this process; its stdout in ``run.out``."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    captured = capsys.readouterr()
    run.out = captured.out
    return code, captured.err


class Forbidden(Exception):
    pass


@pytest.fixture
def no_work(monkeypatch):
    """Any race, evaluation, mountain-car run, collection or benchmark fails the test: refusals come
    first (``figures`` checks its inputs before its runs itself).  The modules are imported before
    patching, so that none binds a patched name for good."""
    from metampc_drake.analysis import figures
    from metampc_drake.bench import runner as bench
    from metampc_drake.experiments import cart_pole as cp_exp
    from metampc_drake.experiments import evaluate as ev
    from metampc_drake.experiments import mountain_car as mc_exp
    from metampc_drake.experiments import race as race_exp
    from metampc_drake.experiments import tires

    def forbidden(*args, **kwargs):
        raise Forbidden("work started before the arguments were checked")

    for module, name in ((race_exp, "race"), (ev, "evaluate"), (mc_exp, "evaluate"), (mc_exp, "collect"),
                         (race_exp, "simulate_race"), (bench, "run_bench"), (tires, "collect_tire_data"),
                         (cp_exp, "evaluate"), (cp_exp, "collect"), (cp_exp, "CartPoleSetup")):
        monkeypatch.setattr(module, name, forbidden)


# ----------------------------------------------------------------------------- exit 2: arguments

SEED_TOO_BIG = str(2 ** 32)

BAD_ARGUMENTS = [
    # seeds: Drake's RandomGenerator is 32-bit (2**32 would repeat seed 0); negative seeds are no seed
    (["collect", "--out", "d.npz", "--seed", "-1"], "argument --seed: must be in [0, 2**32)"),
    (["meta-test", "--checkpoint", "c.pt"], "the following arguments are required: --data"),
    (["meta-train", "--out", "c.pt", "--holdout", "0.9"], "argument --holdout: must be in [0, 0.5]"),
    (["collect-tires", "--out", "d.npz", "--seed", SEED_TOO_BIG], "argument --seed: must be in [0, 2**32)"),
    (["collect-cart-pole", "--out", "d.npz", "--seed", "-1"], "argument --seed: must be in [0, 2**32)"),
    (["collect-cart-pole", "--out", "d.npz", "--tasks", "all"], "argument --tasks: invalid choice: 'all'"),
    (["cart-pole", "--tasks", "5"], "argument --tasks: held-out task indices are 0, 1 and 2, got '5'"),
    (["cart-pole", "--controllers", "mmpc,lqr"], "argument --controllers: unknown controller(s) lqr"),
    (["cart-pole", "--seeds", "0"], "argument --seeds: must be in 1..1000"),
    (["cart-pole", "--seed", str(2 ** 32 - 5), "--seeds", "10"], "uses seeds up to 4294967300, beyond 2**32 - 1"),
    (["cart-pole", "--checkpoint", "cosine=c.pt"], "--checkpoint 'cosine=c.pt': expected METHOD=CKPT"),
    (["meta-train", "--out", "c.pt", "--seed", "-1"], "argument --seed"),
    (["mountain-car", "--seed", "-5"], "argument --seed"),
    (["race", "--seed", "-1"], "--seed: seed must be in 0..4294967295, got -1"),
    (["race", "--seed", SEED_TOO_BIG], "--seed: seed must be in 0..4294967295"),
    (["evaluate", "--out", "ev", "--seed", "x"], "--seed: seed must be an integer, got 'x'"),
    (["figures", "--out", "f", "--seed", "-1"], "argument --seed"),
    (["bench", "--seed", "-1"], "argument --seed"),
    # horizons 2..200 (the MPCC needs 2; 100000 stages would allocate hundreds of GiB)
    (["race", "--set", "mpcc.horizon=100000"], "--set: mpcc.horizon must be in 2..200, got 100000"),
    (["race", "--set", "mpcc.horizon=1"], "--set: mpcc.horizon must be in 2..200"),
    (["evaluate", "--out", "ev", "--set", "mpcc.horizon=201"], "--set: mpcc.horizon must be in 2..200"),
    (["mountain-car", "--horizon", "0"], "argument --horizon"),
    (["bench", "--horizon", "100000"], "argument --horizon"),
    # counts
    (["race", "--laps", "0"], "--laps: laps must be in 1..20, got 0"),
    (["race", "--laps", "21"], "--laps: laps must be in 1..20"),
    (["race", "--laps", "two"], "--laps: laps must be an integer, got 'two'"),
    (["bench", "--laps", "50"], "argument --laps"),
    (["evaluate", "--out", "ev", "--realizations", "100001"], "--realizations: realizations must be in 1..100000"),
    (["evaluate", "--out", "ev", "--realizations", "0"], "--realizations: realizations must be in 1..100000"),
    (["mountain-car", "--realizations", "0"], "argument --realizations"),
    (["evaluate", "--out", "ev", "--workers", "100000"], "argument --workers: must be in 1.."),
    (["evaluate", "--out", "ev", "--workers", "0"], "argument --workers"),
    (["elbo-landscape", "--num", "1"], "argument --num: must be in 2..100000"),
    (["elbo-landscape", "--num", "10000000000"], "argument --num"),
    (["elbo-landscape", "--noise-std", "-1"], "argument --noise-std: must be positive"),
    (["meta-train", "--out", "c.pt", "--features", "100000"], "argument --features: must be in 1..256"),
    (["collect-tires", "--out", "d.npz", "--points", "0"], "argument --points"),
    (["diagrams", "--max-depth", "0"], "argument --max-depth"),
    # physical arguments
    (["race", "--grip-change", "0"], "--grip-change: grip_change must be > 0 and ≤ 1.5, got 0"),
    (["race", "--grip-change", "1.6"], "--grip-change: grip_change must be > 0 and ≤ 1.5"),
    (["evaluate", "--out", "ev", "--set", "grip_change=-0.5"], "--set: grip_change must be > 0 and ≤ 1.5"),
    (["race", "--set", "forgetting=0"], "--set: forgetting must be > 0 and ≤ 1, got 0"),
    (["race", "--set", "forgetting=1.01"], "--set: forgetting must be > 0 and ≤ 1"),
    (["race", "--set", "change_alarm=1"], "--set: change_alarm must be ≥ 0 and < 1, got 1"),
    (["evaluate", "--out", "ev", "--set", "change_alarm=-0.1"], "--set: change_alarm must be ≥ 0 and < 1"),
    (["race", "--tire", "1,2"], "--tire: tire must have 3 numbers, got 2"),
    (["race", "--tire=-1,1,1"], "--tire: tire must hold numbers > 0, got -1"),
    (["race", "--tire", "a,b,c"], "--tire: tire must be a number, got 'a'"),
    (["race", "--set", "mpcc.rti.band_tightening=-1"], "--set: mpcc.rti.band_tightening must be ≥ 0 and ≤ 1 m"),
    (["race", "--set", "mpcc.band=0"], "--set: mpcc.band must be > 0 m, got 0"),
    (["evaluate", "--out", "ev", "--set", "mpcc.band=nan"], "--set: mpcc.band must be a finite number"),
    (["race", "--set", "mpcc.bounds.v_max=0.1"], "--set: mpcc.bounds.v_max must be ≥ 0.5 and ≤ 20 m/s"),
    (["race", "--set", "mpcc.rti.extra_iterations=11"], "--set: mpcc.rti.extra_iterations must be in 0..10"),
    (["evaluate", "--out", "ev", "--set", "mpcc.bounds.v_max=inf"], "--set: mpcc.bounds.v_max must be a finite"),
    (["race", "--solver", "qp"], "--solver: mpcc.solver must be one of snopt, ipopt, rti, got 'qp'"),
    (["evaluate", "--out", "ev", "--methods", "mmpc,foo"], "--methods: methods: unknown name(s) 'foo'"),
    # --set itself: its form and its names
    (["race", "--set", "mpcc.horizon"], "--set 'mpcc.horizon': expected KEY=VALUE"),
    (["race", "--set", "mpcc.rti.iteration=3"], "--set: unknown setting 'mpcc.rti.iteration' (the settings here: "),
    (["evaluate", "--out", "ev", "--set", "mpcc.rti=3"], "--set: mpcc.rti is a group of settings"),
    (["race", "--set", "laps.x=3"], "--set: laps is a setting, not a group"),
    (["race", "--config", "c.toml", "--set", "nope=1"], "--set: unknown setting 'nope'"),  # before reading the file
    (["race", "--controller", "drunk"], "invalid choice: 'drunk'"),
]


@pytest.mark.parametrize("argv, needle", BAD_ARGUMENTS)
def test_bad_argument_exits_2_before_any_work(tmp_path, monkeypatch, capsys, no_work, argv, needle):
    monkeypatch.chdir(tmp_path)
    code, err = run(argv, capsys)
    assert code == 2, err
    assert needle in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # nothing written


IMPLAUSIBLE_OR_CONFLICTING = [
    # implausible physical values, refused with the reason
    (["mountain-car", "--theta1", "1e6"], "--theta1 1e+06 is implausible: |θ1| ≤ 6 (10 × the steepest training slope 0.6)"),
    (["mountain-car", "--theta1", "-6.5"], "is implausible"),
    (["race", "--tire", "100,1.0617,0.2055"], "tire: B = 100 is not within a factor 4 of the base tire's 3.3204"),
    (["race", "--tire", "3.32,1.06,1e-6"], "tire: D = 1e-06 is not within a factor 4"),
    (["evaluate", "--out", "ev", "--set", "tire=3.32,40,0.2"], "tire: C = 40"),
    # option conflicts (the rules between settings)
    (["race", "--set", "mpcc.rti.band_tightening=0.002", "--solver", "snopt"],
     "rti.band_tightening is for solver rti (got solver snopt)"),
    (["race", "--set", "mpcc.model_backend=numpy"], "rti.qp_solver riccati is compiled (numba)"),
    (["race", "--controller", "nominal", "--checkpoint", "x.pt"], "--checkpoint is for the learning controllers"),
    (["evaluate", "--out", "ev", "--set", "checkpoints=mmpc"], "--set: checkpoints must be a table of options"),
    (["evaluate", "--out", "ev", "--methods", "ground-truth,nominal", "--set", "checkpoints.mmpc=x.pt"],
     "checkpoints.mmpc: not one of the learned methods evaluated (none)"),
    (["evaluate", "--out", "ev", "--set", "laps=2"], "--set: laps must be in 1..1, got 2"),
    (["evaluate", "--out", "ev", "--seed", str(2 ** 32 - 5), "--realizations", "10"],
     "uses seeds up to 4294967300, beyond 2**32 - 1"),
    (["collect", "--out", "d.npz", "--seed", str(2 ** 32 - 2)], "with 7 tasks uses seeds up to"),
    (["elbo-landscape", "--sigma-min", "2", "--sigma-max", "1"], "--sigma-max must be greater than --sigma-min"),
    (["elbo-landscape", "--data", "d.npz", "--collect"], "--data and --collect exclude each other"),
    (["meta-train", "--out", "c.pt", "--data", "d.npz", "--collect"], "--data and --collect exclude each other"),
    (["meta-train", "--out", "c.pt", "--system", "race-car", "--method", "cosine"],
     "--system race-car supports --method"),
    (["bench", "--solvers", "rti,nope"], "unknown solver(s) nope"),
    (["bench", "--solvers", ","], "unknown solver(s) (none)"),
    (["figures", "--out", "f", "--only", "fig9"], "--only: unknown figure 'fig9'"),
]


@pytest.mark.parametrize("argv, needle", IMPLAUSIBLE_OR_CONFLICTING)
def test_implausible_value_or_conflict_exits_2_with_one_line(tmp_path, monkeypatch, capsys, no_work, argv, needle):
    monkeypatch.chdir(tmp_path)
    code, err = run(argv, capsys)
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith(f"metampc {argv[0]}: error: ") and needle in err
    assert list(tmp_path.iterdir()) == []


def test_rti_tightening_wider_than_the_track_exits_2(tmp_path, capsys, no_work):
    """The tightened band must leave room: the paper track's narrowest half width is about 0.227 m, the
    band keeps the width less 0.14 m (0.087 m) from each edge, or 0.03 m with ``--band none``, plus
    the tightening; a tightening of 0.13 m, or 0.19 m without the band, still leaves room (and
    reaches the race, here forbidden)."""
    code, err = run(["race", "--solver", "rti", "--set", "mpcc.rti.band_tightening=0.15"], capsys)
    assert code == 2 and "the band leaves no room" in err and "keeps 0.2371 m from each edge" in err, err
    code, err = run(["race", "--solver", "rti", "--set", "mpcc.band=none", "--set", "mpcc.rti.band_tightening=0.2"],
                    capsys)
    assert code == 2 and "keeps 0.2300 m from each edge" in err, err
    track = tmp_path / "narrow.json"
    track.write_text(json.dumps(_orca_circle(half_width=0.05)))
    for cmd in (["race"], ["evaluate", "--out", tmp_path / "ev"]):
        code, err = run([*cmd, *(["--track", track] if cmd == ["race"] else ["--set", f"track={track}"]), "--solver",
                         "rti", "--set", "mpcc.rti.band_tightening=0.03"], capsys)
        assert code == 2 and "leaves no room" in err and "keeps 0.0600 m" in err, err
    assert not (tmp_path / "ev").exists()
    for argv in (["--set", "mpcc.rti.band_tightening=0.13"],
                 ["--set", "mpcc.band=none", "--set", "mpcc.rti.band_tightening=0.19"]):
        code, err = run(["race", "--solver", "rti", *argv, "--controller", "ground-truth"], capsys)
        assert code == 4 and "Forbidden: work started" in err  # a tightening that leaves a band is accepted


def _orca_circle(radius=1.5, half_width=0.15, n=200):
    import numpy as np
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(a), np.sin(a)
    r_in, r_out = radius - half_width, radius + half_width
    return {"X": (radius * c).tolist(), "Y": (radius * s).tolist(), "X_i": (r_in * c).tolist(),
            "Y_i": (r_in * s).tolist(), "X_o": (r_out * c).tolist(), "Y_o": (r_out * s).tolist()}


# ----------------------------------------------------------------------------- exit 2: outputs

def _outputs(tmp_path):
    """Bad output paths, built in tmp_path: (what, path)."""
    a_file = tmp_path / "a_file"
    a_file.write_text("keep me")
    a_dir = tmp_path / "a_dir"
    a_dir.mkdir()
    return a_file, a_dir


BAD_OUTPUTS = [
    (["race", "--json", "{dir}"], "--json {dir}: is a directory"),
    (["race", "--json", "{file}/r.json"], "is not a directory"),
    (["race", "--plot", "{dir}/race.xyz"], "--plot {dir}/race.xyz: cannot write .xyz (choose one of"),
    (["race", "--plot", "{dir}/race"], "no file extension"),
    (["race", "--plot", "{dir}"], "is a directory"),
    (["race", "--meshcat-html", "{dir}"], "--meshcat-html {dir}: is a directory"),
    (["race", "--meshcat-html", "{file}/x.html"], "is not a directory"),
    (["evaluate", "--out", "{file}"], "--out {file}: exists and is not a directory"),
    (["evaluate", "--out", "{file}/ev"], "is not a directory"),
    (["evaluate", "--out", "{dir}/ev", "--json", "{dir}"], "--json {dir}: is a directory"),
    (["figures", "--out", "{file}"], "exists and is not a directory"),
    (["figures", "--out", "{dir}/f", "--json", "{file}/m.json"], "is not a directory"),
    (["diagrams", "--out", "{file}"], "exists and is not a directory"),
    (["collect", "--out", "{dir}"], "--out {dir}: is a directory"),
    (["collect-tires", "--out", "{file}/d.npz"], "is not a directory"),
    (["meta-train", "--out", "{dir}"], "--out {dir}: is a directory"),
    (["collect-cart-pole", "--out", "{dir}"], "--out {dir}: is a directory"),
    (["cart-pole", "--json", "{dir}"], "--json {dir}: is a directory"),
    (["cart-pole", "--plot", "{dir}/c.docx"], "cannot write .docx"),
    (["meta-test", "--checkpoint", "c.pt", "--data", "d.npz", "--json", "{dir}"], "--json {dir}: is a directory"),
    (["meta-test", "--checkpoint", "c.pt", "--data", "d.npz", "--plot", "{dir}/m.docx"], "cannot write .docx"),
    (["mountain-car", "--plot", "{dir}/m.docx"], "cannot write .docx"),
    (["mountain-car", "--json", "{dir}"], "is a directory"),
    (["elbo-landscape", "--plot", "{dir}/e.unknown"], "cannot write .unknown"),
    (["bench", "--json", "{dir}"], "is a directory"),
]


@pytest.mark.parametrize("argv, needle", BAD_OUTPUTS)
def test_output_that_cannot_be_written_exits_2_before_any_work(tmp_path, capsys, no_work, argv, needle):
    a_file, a_dir = _outputs(tmp_path)
    argv = [a.format(file=a_file, dir=a_dir) for a in argv]
    code, err = run(argv, capsys)
    assert code == 2, err
    assert needle.format(file=a_file, dir=a_dir) in err and err.count("\n") == 1 and "Traceback" not in err
    assert a_file.read_text() == "keep me" and list(a_dir.iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_dir", "a_file"]


def test_write_json_that_fails_leaves_no_temporary_file(tmp_path):
    """A write that fails after the check (here: the target became a directory) is an OutputError
    (exit 5) naming the option and leaves no temporary file beside it."""
    from metampc_drake.files import OutputError
    target = tmp_path / "r.json"
    target.mkdir()
    with pytest.raises(OutputError, match="cannot write --json"):
        common.write_json(target, {"a": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]


def test_missing_parent_directories_are_created_when_the_output_is_written(tmp_path):
    path = tmp_path / "new" / "deeper" / "r.json"
    common.check_output_file(path, "--json")
    assert not (tmp_path / "new").exists()  # the check creates nothing
    common.write_json(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}


# ----------------------------------------------------------------------------- exit 1: files

BAD_FILES = [
    (["cart-pole", "--controllers", "mmpc", "--checkpoint", "mmpc={garbage}"], "{garbage}"),
    (["cart-pole", "--checkpoint", "alpaca={missing}"], "checkpoint file not found: {missing}"),
    (["race", "--track", "{missing}"], "{missing}"),
    (["race", "--track", "{garbage}"], "{garbage}"),
    (["race", "--checkpoint", "{json}"], "checkpoint file {json} is not a torch checkpoint (looks like JSON)"),
    (["mountain-car", "--checkpoint", "{garbage}"], "{garbage}"),
    (["evaluate", "--out", "{tmp}/ev", "--set", "checkpoints.mmpc={garbage}"], "{garbage}"),
    (["evaluate", "--out", "{tmp}/ev", "--set", "track={garbage}"], "{garbage}"),
    (["race", "--config", "{garbage}"], "--config {garbage}: not a text file"),
    (["evaluate", "--out", "{tmp}/ev", "--config", "{json}"], "--config {json}: not valid TOML"),
    (["race", "--config", "{missing}"], "--config {missing}: cannot read it: No such file"),
    (["race", "--config", "{tmp}", "--print-config"], "--config {tmp}: cannot read it: a directory"),
    (["meta-train", "--out", "{tmp}/c.pt", "--data", "{garbage}"], "cannot load dataset {garbage}: not an .npz archive"),
    (["meta-train", "--out", "{tmp}/c.pt", "--system", "race-car", "--data", "{json}"], "not an .npz archive"),
    (["elbo-landscape", "--data", "{json}"], "cannot load dataset {json}: not an .npz archive"),
    (["meta-test", "--checkpoint", "{json}", "--data", "{garbage}"], "checkpoint file {json} is not a torch checkpoint"),
    (["meta-test", "--checkpoint", "{json}", "--data", "{missing}"], "cannot load dataset {missing}: no such file"),
    (["race", "--track", "{tmp}"], "cannot read track file"),
    (["elbo-landscape", "--data", "{missing}"], "cannot load dataset"),
    (["figures", "--out", "{tmp}/f", "--evaluate-dir", "{missing}"], "no such directory"),
]


@pytest.mark.parametrize("argv, needle", BAD_FILES)
def test_bad_input_file_exits_1_with_one_line(tmp_path, capsys, no_work, argv, needle):
    names = {"tmp": tmp_path, "missing": tmp_path / "missing.json", "garbage": tmp_path / "garbage.bin",
             "json": tmp_path / "ckpt.json"}
    names["garbage"].write_bytes(b"\x00\x01not a file of any kind\xff" * 10)
    names["json"].write_text(json.dumps({"prior": [1, 2, 3]}))
    argv = [a.format(**names) for a in argv]
    code, err = run(argv, capsys)
    assert code == 1, err
    assert err.startswith("metampc: error: ") and err.count("\n") == 1 and needle.format(**names) in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.json", "garbage.bin"]


# ----------------------------------------------------------------------------- exit 3 and 4; outputs

def _fake_race(completed, calls=None):
    def race(controller, config, *, model=None, track=None, meshcat=None, announce=None):
        if calls is not None:
            calls.append(meshcat)
        result = {"controller": controller, "completed": completed, "laps_completed": config.laps if completed else 0,
                  "verdict": {"within_band": True}}
        return result, {}
    return race


@pytest.fixture
def fake_race(monkeypatch):
    """``metampc race`` without the race: a result that did or did not complete; no plot drawn."""
    from metampc_drake.analysis import plotting
    from metampc_drake.experiments import race as race_exp
    calls, plots = [], []

    def install(completed):
        monkeypatch.setattr(race_exp, "race", _fake_race(completed, calls))
        monkeypatch.setattr(race_cli, "print_race", lambda result, track, laps: print("summary"))
        monkeypatch.setattr(plotting, "plot_race", lambda track, run, result, path: (plots.append(path),
                                                                                      open(path, "w").close()))
        return calls, plots
    return install


def test_race_that_did_not_complete_exits_3_after_writing_what_was_asked(tmp_path, capsys, fake_race):
    fake_race(completed=False)
    code, err = run(["race", "--controller", "nominal", "--json", tmp_path / "r.json"], capsys)
    assert code == 3 and "the race did not complete: 0/2 laps" in err and err.count("\n") == 1
    assert json.loads((tmp_path / "r.json").read_text())["completed"] is False
    fake_race(completed=True)
    assert run(["race", "--controller", "nominal"], capsys)[0] == 0


def test_race_writes_only_the_outputs_asked_for(tmp_path, monkeypatch, capsys, fake_race):
    """No ``out/race.json`` or ``out/race.png`` behind the user's back: the summary is printed, files
    are written only for ``--json`` / ``--plot``."""
    monkeypatch.chdir(tmp_path)
    _, plots = fake_race(completed=True)
    assert run(["race", "--controller", "nominal"], capsys)[0] == 0
    assert run.out == "summary\n"
    assert list(tmp_path.iterdir()) == [] and plots == []
    assert run(["race", "--controller", "nominal", "--plot", "p.svg"], capsys)[0] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.svg"] and plots == ["p.svg"]


class FakeMeshcat:
    """Records how it was made and what was asked of it (no server)."""

    made = []

    def __init__(self, params=None):
        FakeMeshcat.made.append(params)
        logging.getLogger("drake").info("Meshcat listening for connections at http://localhost:7000")

    def web_url(self):
        return "http://localhost:7000"

    def StartRecording(self, fps, publish):
        pass

    StopRecording = PublishRecording = lambda self: None

    def StaticHtml(self):
        return "<html>replay</html>"


def test_meshcat_html_records_on_localhost_without_announcing_a_url(tmp_path, monkeypatch, capsys, caplog,
                                                                    fake_race):
    import pydrake.geometry
    calls, _ = fake_race(completed=True)
    FakeMeshcat.made = []
    monkeypatch.setattr(pydrake.geometry, "Meshcat", FakeMeshcat)
    monkeypatch.chdir(tmp_path)
    with caplog.at_level(logging.INFO, logger="drake"):
        code, _ = run(["race", "--controller", "nominal", "--meshcat-html", "replay.html"], capsys)
    assert code == 0
    assert [p.host for p in FakeMeshcat.made] == ["localhost"] and isinstance(calls[0], FakeMeshcat)
    assert "http" not in run.out and not any("http" in r.getMessage() for r in caplog.records)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["replay.html"]  # nothing else
    assert (tmp_path / "replay.html").read_text() == "<html>replay</html>"
    # --meshcat (live) is the one that announces its URL
    monkeypatch.setattr("sys.stdin.isatty", lambda: False)
    assert run(["race", "--controller", "nominal", "--meshcat"], capsys)[0] == 0
    assert "watch the race at http://localhost:7000" in run.out and FakeMeshcat.made[-1] is None


def test_mountain_car_that_did_not_reach_the_goal_exits_3(tmp_path, monkeypatch, capsys):
    from metampc_drake.experiments import mountain_car as mc_exp

    def fake(model, theta1, **kwargs):
        return {"closed_loop": {"reached_goal": False, "max_step_ratio": None}, "realizations": [],
                "residual_rmse": 0.0, "residual_peak": 1.0, "coverage_2sigma": 1.0}
    monkeypatch.setattr(mc_exp, "evaluate", fake)
    code, err = run(["mountain-car", "--realizations", "1"], capsys)
    assert code == 3 and "did not always reach the goal" in err


def test_evaluate_with_races_that_did_not_complete_exits_3_unless_a_time_limit_stopped_them(
        tmp_path, monkeypatch, capsys):
    from metampc_drake.experiments import evaluate as ev

    def fake(config, realizations, out, **kwargs):
        entry = {"n": 1, "n_rmse": 0, "median": None, "q1": None, "q3": None, "paper": None, "solver_failures": 0,
                 "n_incomplete": 1}
        reference = {"n": 1, "n_incomplete": 1, "lap_time_s": {"median": None}}  # no lap finished: printed, no crash
        return {"methods": {"ground-truth": reference, "nominal": entry}, "wall_time_s": 1.0, "computed": 1,
                "engine": "in-process", "floors": {"ground_truth_other_noise": {"median": None}}}
    monkeypatch.setattr(ev, "evaluate", fake)
    argv = ["evaluate", "--out", tmp_path / "ev", "--methods", "ground-truth,nominal", "--realizations", "1"]
    code, err = run(argv, capsys)
    assert code == 3 and "2 race(s) did not complete lap 1" in err
    assert "ground-truth: n 1, lap 1 median none finished" in run.out
    assert run([*argv, "--set", "time_limit=1"], capsys)[0] == 0


def test_unexpected_error_is_one_line_exit_4_and_debug_shows_it(monkeypatch, capsys):
    from metampc_drake.experiments import race as race_exp

    def broken(*args, **kwargs):
        raise RuntimeError("Drake said\nsomething long")
    monkeypatch.setattr(race_exp, "race", broken)
    code, err = run(["race", "--controller", "nominal"], capsys)
    assert code == 4 and err.count("\n") == 1 and "unexpected error RuntimeError: Drake said something long" in err
    assert "METAMPC_DEBUG=1" in err
    monkeypatch.setenv("METAMPC_DEBUG", "1")
    code, err = run(["race", "--controller", "nominal"], capsys)
    assert code == 4 and "Traceback (most recent call last)" in err and "RuntimeError: Drake said" in err
    assert err.splitlines()[-1].startswith("metampc race: unexpected error RuntimeError: Drake said something long")


def test_every_subcommand_is_covered():
    """Every subcommand has cases of a bad argument and of an output it cannot write; every one that
    reads an input file has a bad-file case (a new command must join the rule)."""
    commands = set(cli.build_parser()._subparsers._group_actions[0].choices)
    assert commands == {"collect", "meta-train", "meta-test", "elbo-landscape", "mountain-car", "collect-tires",
                        "race", "evaluate", "figures", "bench", "diagrams", "collect-cart-pole", "cart-pole"}
    usage = {argv[0] for argv, _ in BAD_ARGUMENTS + IMPLAUSIBLE_OR_CONFLICTING}
    outputs = {argv[0] for argv, _ in BAD_OUTPUTS}
    files = {argv[0] for argv, _ in BAD_FILES}
    assert usage == commands and outputs == commands
    assert files == commands - {"collect", "collect-tires", "bench", "diagrams", "collect-cart-pole"}  # no file read


@pytest.mark.slow
@pytest.mark.parametrize("argv, code, needle", [
    (["race", "--seed", "-1"], 2, "--seed: seed must be in 0..4294967295"),
    (["race", "--set", "mpcc.horizon=100000"], 2, "--set: mpcc.horizon must be in 2..200"),
    (["race", "--solver", "rti", "--set", "mpcc.rti.band_tightening=0.5"], 2, "leaves no room"),
    (["race", "--track", "/dev/zero"], 1, "a character device, not a regular file"),
])
def test_a_real_interpreter_gives_the_same_status_and_no_traceback(tmp_path, argv, code, needle):
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "metampc_drake", *argv], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == code and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert list(tmp_path.iterdir()) == []
