"""The configuration a user can read and keep (issue 35 item 2): ``metampc race/evaluate
--print-config`` prints the resolved settings as TOML, ``--config`` reads them back to the same
settings (equal dataclasses), ``--set`` sets any dotted setting, with the precedence defaults <
--config < flags < --set; bad files exit 1, bad arguments exit 2, one line each; an evaluation
directory keeps the same file; the README's example, the notebooks and ``metampc race`` build the
same controller."""

import ast
import json
import re
from pathlib import Path

import pytest

from metampc_drake.cli import build_parser, main
from metampc_drake.cli.race import evaluation_settings, race_config
from metampc_drake.config.fields import SettingsError
from metampc_drake.config.toml import loads
from metampc_drake.control.mpcc import MpccSettings
from metampc_drake.experiments import evaluate as ev
from metampc_drake.experiments.evaluation_config import EvaluationConfig
from metampc_drake.experiments.race_config import RaceConfig

ROOT = Path(__file__).resolve().parents[1]


def run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def parse(*argv):
    return build_parser().parse_args([str(a) for a in argv])


@pytest.fixture
def no_work(monkeypatch):
    """Any race or evaluation is forbidden: the commands must stop before them."""
    from metampc_drake.experiments import race as exp

    def forbidden(*args, **kwargs):
        raise AssertionError("Forbidden: work started")
    monkeypatch.setattr(exp, "race", forbidden)
    monkeypatch.setattr(ev, "evaluate", forbidden)


# ----------------------------------------------------------------------------- print -> read

CHANGED = ["--laps", "3", "--seed", "7", "--grip-change", "0.64", "--tire", "3.5,1.1,0.21",
           "--set", "mpcc.rti.iterations=3", "--set", "mpcc.bounds.slip_max=none", "--set", "mpcc.horizon=12",
           "--set", "forgetting=0.999", "--set", "mpcc.weights.q_c=0.5", "--set", "mpcc.solver_options.max_iter=40"]


@pytest.mark.parametrize("argv", [[], CHANGED])
def test_race_print_config_reads_back_to_the_same_settings(tmp_path, capsys, no_work, argv):
    """What ``--print-config`` prints, ``--config`` reads back to an equal RaceConfig (its MPCC
    settings included), and printing that again gives the same text; the printed values are the
    ones asked for."""
    code, printed, err = run(["race", *argv, "--print-config"], capsys)
    assert code == 0 and err == ""
    path = tmp_path / "race.toml"
    path.write_text(printed)
    expected = race_config(parse("race", *argv))
    assert loads(printed, RaceConfig) == expected
    assert race_config(parse("race", "--config", path)) == expected
    code, again, _ = run(["race", "--config", path, "--print-config"], capsys)
    assert code == 0 and again == printed
    if argv:
        assert (expected.laps, expected.seed, expected.grip_change, expected.tire) == (3, 7, 0.64, (3.5, 1.1, 0.21))
        m = expected.mpcc
        assert (m.rti.iterations, m.bounds.slip_max, m.horizon, m.weights.q_c) == (3, None, 12, 0.5)
        assert m.solver_options == {"max_iter": 40} and expected.forgetting == 0.999
        assert m == MpccSettings(horizon=12, weights={"q_c": 0.5}, bounds={"slip_max": None}, rti={"iterations": 3},
                                 solver_options={"max_iter": 40})
    else:
        assert expected == RaceConfig()  # the defaults are the settings' declarations


def test_evaluate_print_config_reads_back(tmp_path, capsys, no_work):
    argv = ["--methods", "ground-truth,mmpc", "--realizations", "3", "--seed", "5", "--solver", "rti",
            "--set", "mpcc.horizon=10", "--set", "time_limit=1.5", "--set", f"checkpoints.mmpc={ROOT / 'x.pt'}"]
    code, printed, _ = run(["evaluate", *argv, "--print-config"], capsys)
    assert code == 0
    settings = loads(printed, EvaluationConfig)
    assert settings == evaluation_settings(parse("evaluate", *argv))
    assert (settings.methods, settings.realizations, settings.seed, settings.laps) == (("ground-truth", "mmpc"), 3, 5, 1)
    assert settings.checkpoints == {"mmpc": str(ROOT / "x.pt")} and settings.time_limit == 1.5
    (tmp_path / "e.toml").write_text(printed)
    assert run(["evaluate", "--config", tmp_path / "e.toml", "--print-config"], capsys)[1] == printed
    # the race part is a RaceConfig with the same settings (the same dotted names in both commands)
    assert settings.race_config() == RaceConfig(laps=1, seed=5, time_limit=1.5, mpcc=MpccSettings(horizon=10))


def test_a_file_may_hold_some_settings_and_relative_paths_resolve(tmp_path, capsys, monkeypatch, no_work):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.toml").write_text('track = "t.json"\n[mpcc.rti]\niterations = 1\n')
    config = race_config(parse("race", "--config", "c.toml"))
    assert config == RaceConfig(track=str(tmp_path / "t.json"), mpcc=MpccSettings(rti={"iterations": 1}))


# ----------------------------------------------------------------------------- precedence

def test_precedence_defaults_config_flags_set(tmp_path, no_work):
    """defaults < --config < the everyday flags < --set, setting by setting."""
    path = tmp_path / "c.toml"
    path.write_text("laps = 3\nseed = 5\n[mpcc]\nsolver = \"snopt\"\n[mpcc.rti]\niterations = 3\n")
    default = RaceConfig()
    assert (default.laps, default.seed, default.mpcc.solver, default.mpcc.rti.iterations) == (2, 0, "rti", 2)
    c = race_config(parse("race", "--config", path))
    assert (c.laps, c.seed, c.mpcc.solver, c.mpcc.rti.iterations) == (3, 5, "snopt", 3)
    c = race_config(parse("race", "--config", path, "--laps", "4", "--solver", "ipopt"))
    assert (c.laps, c.seed, c.mpcc.solver, c.mpcc.rti.iterations) == (4, 5, "ipopt", 3)
    c = race_config(parse("race", "--set", "laps=6", "--config", path, "--laps", "4", "--set", "mpcc.solver=rti"))
    assert (c.laps, c.seed, c.mpcc.solver, c.mpcc.rti.iterations) == (6, 5, "rti", 3)  # --set wins, wherever written
    c = race_config(parse("race", "--set", "laps=6", "--set", "laps=7"))
    assert c.laps == 7  # the last --set of a setting wins
    assert race_config(parse("race", "--laps", "4")) == default.replace(laps=4)


def test_the_rules_between_settings_are_checked_on_the_result(no_work):
    """``--set`` in any order: the numpy backend with the Riccati QP (compiled) is refused, with
    PIQP it is not, whichever is written first (Settings.update checks the rules once)."""
    pytest.importorskip("piqp")
    for argv in (["--set", "mpcc.model_backend=numpy", "--set", "mpcc.rti.qp_solver=piqp"],
                 ["--set", "mpcc.rti.qp_solver=piqp", "--set", "mpcc.model_backend=numpy"]):
        m = race_config(parse("race", *argv)).mpcc
        assert (m.model_backend, m.rti.qp_solver) == ("numpy", "piqp")
    base = MpccSettings()
    with pytest.raises(SettingsError):  # one at a time, the first is refused
        base.set("model_backend", "numpy").set("rti.qp_solver", "piqp")
    assert base.update([("model_backend", "numpy"), ("rti.qp_solver", "piqp")]) == \
        base.replace(model_backend="numpy", rti={"qp_solver": "piqp"})


# ----------------------------------------------------------------------------- bad input

BAD_FILES = [
    ("laps = \n", "not valid TOML: Invalid value (at line 1, column 8)"),
    ("[mpcc.rti]\niteration = 3\n", "unknown setting 'mpcc.rti.iteration' (the settings here: band_tightening"),
    ("[mpcc.rti]\niterations = 0\n", "mpcc.rti.iterations must be in 1..10, got 0"),
    ("[mpcc.bounds]\nv_max = 100.0\n", "mpcc.bounds.v_max must be ≥ 0.5 and ≤ 20 m/s, got 100"),
    ("laps = \"two\"\n", "laps must be an integer, got 'two'"),
    ("mpcc = 3\n", "mpcc must be a table of MpccSettings settings, got 3"),
    ("[mpcc]\nsolver = \"snopt\"\n[mpcc.rti]\nband_tightening = 0.01\n", "rti.band_tightening is for solver rti"),
    ("tire = [100.0, 1.0, 0.2]\n", "tire: B = 100 is not within a factor 4"),
]


@pytest.mark.parametrize("text, needle", BAD_FILES)
@pytest.mark.parametrize("command", [["race"], ["evaluate", "--out", "ev"]])
def test_a_bad_file_exits_1_with_one_line_naming_it(tmp_path, capsys, monkeypatch, no_work, command, text, needle):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.toml").write_text(text)
    code, out, err = run([*command, "--config", "c.toml"], capsys)
    assert code == 1 and out == "", err
    assert err.count("\n") == 1 and err.startswith("metampc: error: --config c.toml: ") and needle in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.toml"]  # nothing written


def test_a_bad_set_exits_2_before_the_file_is_read(tmp_path, capsys, no_work):
    code, _, err = run(["race", "--config", tmp_path / "missing.toml", "--set", "mpcc.rti.iteration=3"], capsys)
    assert code == 2 and err.count("\n") == 1 and "--set: unknown setting 'mpcc.rti.iteration'" in err
    code, _, err = run(["race", "--config", tmp_path / "missing.toml", "--set", "mpcc.rti.iterations=11"], capsys)
    assert code == 2 and "--set: mpcc.rti.iterations must be in 1..10, got 11" in err
    code, _, err = run(["race", "--config", tmp_path / "missing.toml"], capsys)
    assert code == 1 and "cannot read it: No such file" in err


def test_the_config_file_is_an_input_no_output_may_overwrite(tmp_path, capsys, no_work):
    path = tmp_path / "c.toml"
    path.write_text("laps = 1\n")
    code, _, err = run(["race", "--config", path, "--json", path], capsys)
    assert code == 2 and f"--json {path}: is the input --config {path} (the same file)" in err
    assert path.read_text() == "laps = 1\n"


# ----------------------------------------------------------------------------- evaluation directories

def test_an_evaluation_directory_keeps_the_printed_configuration(tmp_path, capsys, monkeypatch):
    """``DIR/config.toml`` is the text ``evaluate --print-config`` prints for the same arguments;
    ``--config DIR/config.toml --out DIR`` resumes it (the same config.json, realizations
    included); other settings are refused by their dotted names and nothing is lost."""
    argv = ["--methods", "ground-truth,nominal", "--realizations", "2", "--set", "mpcc.horizon=10",
            "--set", "time_limit=0.5"]
    printed = run(["evaluate", *argv, "--print-config"], capsys)[1]
    settings = loads(printed, EvaluationConfig)
    config = ev.evaluation_config(settings.methods, settings.race_config(), settings.checkpoints)
    out = ev.prepare_directory(tmp_path / "ev", config, settings.realizations)
    assert (out / "config.toml").read_text() == printed
    assert json.loads((out / "config.json").read_text()) == config
    assert ev.settings_of(config, 2) == settings
    calls = []

    def fake(config, realizations, out, **kwargs):
        calls.append((config, realizations))
        ev.prepare_directory(out, config, realizations)
        return {"methods": {}, "floors": {"ground_truth_other_noise": {"median": None}}, "wall_time_s": 0.0,
                "computed": 0, "engine": "in-process"}
    monkeypatch.setattr(ev, "evaluate", fake)
    code, _, err = run(["evaluate", "--config", out / "config.toml", "--out", out, "--quiet"], capsys)
    assert code == 0, err
    assert calls == [(config, 2)]
    # more realizations: allowed (how many, not what), and the file records them
    assert run(["evaluate", "--config", out / "config.toml", "--out", out, "--realizations", "3"], capsys)[0] == 0
    assert loads((out / "config.toml").read_text(), EvaluationConfig) == settings.replace(realizations=3)
    # other settings: refused naming them, the directory untouched
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    code, _, err = run(["evaluate", "--config", out / "config.toml", "--out", out, "--set", "mpcc.rti.iterations=1",
                        "--seed", "3"], capsys)
    assert code == 1 and err.count("\n") == 1
    assert "holds an evaluation with other settings (mpcc.rti.iterations, seed)" in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_config_toml_is_written_from_config_json(tmp_path):
    """``config.json`` is the directory's record (hashes and all): ``config.toml`` is written from
    it, a missing or edited one rewritten; ``prepare_directory`` without a count writes none."""
    settings = EvaluationConfig(methods=("ground-truth",), realizations=1, mpcc=MpccSettings(horizon=10))
    config = ev.evaluation_config(settings.methods, settings.race_config(), settings.checkpoints)
    out = ev.prepare_directory(tmp_path / "ev", config)
    assert not (out / "config.toml").exists()
    ev.prepare_directory(out, config, 1)
    text = (out / "config.toml").read_text()
    assert loads(text, EvaluationConfig) == settings
    (out / "config.toml").write_text("[mpcc]\nhorizon = 0\n")
    ev.prepare_directory(out, config, 1)
    assert (out / "config.toml").read_text() == text


# ----------------------------------------------------------------------------- one controller

class _Built(Exception):
    pass


def _record_settings(monkeypatch):
    """``experiments.race.Mpcc`` replaced by a recorder of its settings (nothing is built)."""
    from metampc_drake.experiments import race as exp
    seen = []

    class Recorder:
        def __init__(self, track, front, rear, *, params, settings):
            seen.append(settings)
            raise _Built
    monkeypatch.setattr(exp, "Mpcc", Recorder)
    return seen


def _run_until_controller(code: str, namespace: dict):
    """Execute the statements of ``code`` up to the one that builds the controller (the recorder
    stops it there)."""
    for node in ast.parse(code).body:
        try:
            exec(compile(ast.Module([node], []), "<example>", "exec"), namespace)
        except _Built:
            return
    raise AssertionError("the code builds no controller")


def test_readme_notebooks_and_metampc_race_build_the_same_controller(monkeypatch, capsys, no_work):
    """The README's Python example (parsed from README.md), race_car.ipynb and monte_carlo.ipynb
    (their cells, with their own default parameters) and ``metampc race`` (its printed
    configuration) give the MPCC equal settings."""
    seen = _record_settings(monkeypatch)
    (readme,) = re.findall(r"^```python\n(.*?)^```$", (ROOT / "README.md").read_text(encoding="utf-8"),
                           flags=re.S | re.M)
    _run_until_controller(readme, {})
    assert len(seen) == 1

    cells = [c for c in json.loads((ROOT / "notebooks" / "race_car.ipynb").read_text())["cells"]
             if c["cell_type"] == "code"]
    code = "\n".join("".join(c["source"]) for c in cells)
    code = "\n".join(line for line in code.splitlines() if not line.lstrip().startswith("%"))
    _run_until_controller(code, {})
    assert len(seen) == 2

    nb = [c for c in json.loads((ROOT / "notebooks" / "monte_carlo.ipynb").read_text())["cells"]
          if c["cell_type"] == "code"]
    made = []
    monkeypatch.setattr(ev, "evaluate", lambda config, *a, **k: made.append(config) or (_ for _ in ()).throw(_Built))
    namespace = {}
    try:
        exec("\n".join("".join(c["source"]) for c in nb[:2]).replace("%matplotlib inline", ""), namespace)
    except _Built:
        pass
    (config,) = made
    notebook_mc = ev.race_config_of(config, 0).mpcc

    capsys.readouterr()  # (what the notebooks printed)
    code, printed, _ = run(["race", "--print-config"], capsys)
    assert code == 0
    race = loads(printed, RaceConfig).mpcc
    assert seen[0] == seen[1] == notebook_mc == race == RaceConfig().mpcc
    # and the evaluation's default is the race's
    assert evaluation_settings(parse("evaluate")).race_config().mpcc == race


# ----------------------------------------------------------------------------- the settings' machinery

def test_set_reaches_a_table_of_options_and_a_list_of_names():
    m = MpccSettings().update([("solver_options.max_iter", "30"), ("solver_options.tol", "1e-6"),
                               ("solver_options.print", "true"), ("solver_options.name", "ma27")])
    assert m.solver_options == {"max_iter": 30, "tol": 1e-6, "print": True, "name": "ma27"}
    e = EvaluationConfig().update([("methods", "mmpc, ground-truth,mmpc")])
    assert e.methods == ("mmpc", "ground-truth")  # in order, once each
    with pytest.raises(SettingsError, match=r"methods: unknown name\(s\) 'lqr'"):
        EvaluationConfig().update([("methods", "mmpc,lqr")])
    with pytest.raises(SettingsError, match="unknown name"):
        EvaluationConfig(methods=())


def test_a_short_race_from_the_printed_file_has_the_same_floats(tmp_path, capsys):
    """A 0.5 s race (ground truth, RTI, N = 10) from the arguments and from the file its
    ``--print-config`` printed: the same JSON, solve times aside."""
    argv = ["--controller", "ground-truth", "--set", "time_limit=0.5", "--set", "mpcc.horizon=10"]
    printed = run(["race", *argv[:2], *argv[2:], "--print-config"], capsys)[1]
    (tmp_path / "c.toml").write_text(printed)
    results = []
    for extra in (argv, ["--controller", "ground-truth", "--config", tmp_path / "c.toml"]):
        code, _, err = run(["race", *extra, "--json", tmp_path / "r.json"], capsys)
        assert code in (0, 3), err  # (0.5 s: the laps are not completed)
        results.append(json.loads((tmp_path / "r.json").read_text()))

    def floats(result):  # (the wall-clock figures left out; the verdict's too)
        verdict = {k: v for k, v in result["verdict"].items() if k not in ("p99_ms", "within_period_p99")}
        return {**{k: v for k, v in result.items() if k not in (
            "solve_ms", "over_budget_steps", "over_budget_share", "wall_time_s", "advance_wall_s",
            "initialize_wall_s", "real_time_factor", "first_solve_ms", "first_solve_over_period", "compiled")},
            "verdict": verdict}
    assert floats(results[0]) == floats(results[1])
    assert results[0]["simulated_s"] > 0.4 and results[0]["peak_speed"] > 0.3
