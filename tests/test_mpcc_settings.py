"""The configuration (config/fields.py, config/toml.py, control/mpcc/settings.py,
experiments/race_config.py): the library's defaults are the product's, groups change by dicts and
dotted paths, every value is checked once with a message naming it, and a configuration printed as
TOML reads back to the same configuration."""

import dataclasses

import pytest

from metampc_drake.config import toml
from metampc_drake.config.fields import SettingsError, describe
from metampc_drake.control.mpcc import (DEFAULT_QP_WARM_START, ColdStart, MpccSettings, MpccWeights, NlpOptions,
                                        RtiOptions)
from metampc_drake.control.mpcc.settings import default_qp_solver
from metampc_drake.compiled import default_backend
from metampc_drake.experiments.race_config import UNSEEN_TIRE, RaceConfig
from metampc_drake.models.track import Track


def test_the_library_defaults_are_the_races():
    """``MpccSettings()`` is what ``metampc race`` runs: the RTI with 2 QPs a step (+2 while a plan
    breaks the dynamics), Liniger's band (0.14 m) and speed bound (3.5 m/s), the 0.4 rad slip bound,
    the fastest QP solver and model backend installed; ``RaceConfig()`` holds exactly those settings."""
    s = MpccSettings()
    assert (s.solver, s.horizon, s.Ts, s.band, s.edge_margin) == ("rti", 25, 1 / 30, 0.14, 0.03)
    assert (s.rti.iterations, s.rti.extra_iterations, s.bounds.v_max, s.bounds.slip_max) == (2, 2, 3.5, 0.4)
    assert s.rti.qp_solver == default_qp_solver() and s.model_backend == default_backend()
    assert RaceConfig().mpcc == s and RaceConfig().tire == UNSEEN_TIRE and RaceConfig().laps == 2
    assert s.qp_warm_start == 0 and s.replace(solver="snopt").qp_warm_start == DEFAULT_QP_WARM_START
    # the band on the paper track: 0.14 m about the centre line is ≈ 0.087 m from each edge
    track = Track.paper()
    assert s.edge_distance(track) == pytest.approx(track.narrowest_half_width() - 0.14)
    assert s.replace(band=None).edge_distance(track) == 0.03


def test_groups_change_by_dicts_and_dotted_paths():
    s = MpccSettings().replace(horizon=30, rti={"band_tightening": 0.001, "cold_iterations": 7}, cold={"iterations": 2},
                               nlp={"qp_warm_start": 0, "warm_major_iterations": (5,)}, weights=MpccWeights(q_c=1.0))
    assert (s.horizon, s.weights.q_c) == (30, 1.0)
    assert s.rti == RtiOptions(band_tightening=0.001, cold_iterations=7)
    assert s.cold == ColdStart(iterations=2)
    assert s.nlp == NlpOptions(qp_warm_start=0, warm_major_iterations=(5,))
    t = s.replace(rti={"iterations": 3})  # the rest of the group kept
    assert (t.rti.iterations, t.rti.band_tightening, t.rti.cold_iterations) == (3, 0.001, 7)
    u = s.set("rti.iterations", "4").set("bounds.slip_max", "none").set("rti.step_u", "0.2,0.01").set("band", "0.1")
    assert (u.rti.iterations, u.bounds.slip_max, u.rti.step_u, u.band) == (4, None, (0.2, 0.01), 0.1)
    assert u.get("rti.iterations") == 4
    assert MpccSettings(rti={"qp_solver": "clarabel"}).rti.qp_solver == "clarabel"  # a dict in the constructor
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.horizon = 3
    with pytest.raises(TypeError, match="no setting 'rti_iterations'"):
        MpccSettings().replace(rti_iterations=1)  # the flat names are gone: one name per setting


@pytest.mark.parametrize("path, value, message", [
    ("horizon", "1", "horizon must be in 2..200, got 1"),
    ("horizon", "2.5", "horizon must be an integer"),
    ("rti.iterations", "0", "rti.iterations must be in 1..10, got 0"),
    ("rti.extra_iterations", "-1", "rti.extra_iterations must be in 0..10"),
    ("rti.qp_solver", "gurobi", "rti.qp_solver must be one of clarabel, piqp, riccati"),
    ("rti.band_tightening", "nan", "rti.band_tightening must be a finite number"),
    ("rti.step_u", "0.3", "rti.step_u must have 2 numbers"),
    ("bounds.v_max", "30", "bounds.v_max must be ≥ 0.5 and ≤ 20 m/s, got 30"),
    ("bounds.slip_max", "0", "bounds.slip_max must be > 0"),
    ("solver", "qp", "solver must be one of snopt, ipopt, rti"),
    ("model_backend", "jax", "model_backend must be one of numpy, numba"),
    ("band", "-0.1", "band must be > 0"),
    ("rti.no_such", "1", "unknown setting 'rti.no_such'"),
    ("rti", "1", "rti is a group of settings"),
    ("horizon.x", "1", "horizon is a setting, not a group"),
    ("cautious", "true", "cautious must be a number"),
    ("rti.relinearize_track", "1", "rti.relinearize_track must be true or false"),
])
def test_every_value_is_checked_with_a_message_naming_it(path, value, message):
    with pytest.raises(SettingsError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        MpccSettings().set(path, value)


def test_rules_between_settings_name_them():
    with pytest.raises(SettingsError, match="T_min .* must be below T_max"):
        MpccSettings(bounds={"T_min": 0.5, "T_max": 0.4})
    with pytest.raises(SettingsError, match="rti.band_tightening is for solver rti"):
        MpccSettings(solver="snopt", rti={"band_tightening": 0.001})
    with pytest.raises(SettingsError, match="max_substeps .* must be at least substeps"):
        MpccSettings(substeps=8, max_substeps=4)
    with pytest.raises(SettingsError, match="tire: B = 100 is not within a factor 4"):
        RaceConfig(tire=(100.0, 1.2, 0.25))
    with pytest.raises(SettingsError, match="laps must be in 1..20, got 0"):
        RaceConfig().set("laps", "0")
    with pytest.raises(SettingsError, match="mpcc.horizon must be in 2..200"):
        RaceConfig().set("mpcc.horizon", "300")


def test_a_race_configuration_reads_back_from_its_toml():
    """Every field printed (groups as tables, None as "none", each with its doc), and the text
    read back is the same configuration; a partial file takes the defaults; bad TOML and unknown
    keys are refused with their names."""
    config = RaceConfig(track=None, grip_change=0.64, laps=3, seed=7,
                        mpcc=MpccSettings(horizon=30, band=None, solver_options={"tol": 1e-7, "max_iter": 40},
                                          rti={"iterations": 3, "step_u": (0.2, 0.04)}, bounds={"slip_max": None}))
    text = toml.dumps(config, header="metampc race --print-config")
    assert text.startswith("# metampc race --print-config\n")
    assert "[mpcc.rti]" in text and "[mpcc.bounds]" in text and 'track = "none"' in text
    assert "iterations = 3  # QPs per control step" in text
    back = toml.loads(text, RaceConfig)
    assert back == config and back.mpcc.bounds.slip_max is None and back.mpcc.solver_options == {"tol": 1e-7, "max_iter": 40}
    assert toml.dumps(back) == toml.dumps(config)
    assert toml.loads("laps = 1\n[mpcc.rti]\niterations = 1\n", RaceConfig) == RaceConfig(laps=1, mpcc={"rti": {"iterations": 1}})
    with pytest.raises(SettingsError, match="not valid TOML"):
        toml.loads("laps = = 1", RaceConfig)
    with pytest.raises(SettingsError, match="unknown setting 'mpcc.rti.iteration'"):
        toml.loads("[mpcc.rti]\niteration = 1\n", RaceConfig)
    with pytest.raises(SettingsError, match="mpcc.rti.iterations must be in 1..10"):
        toml.loads("[mpcc.rti]\niterations = 11\n", RaceConfig)


def test_every_setting_is_documented():
    rows = describe(RaceConfig)
    names = [r[0] for r in rows]
    assert "mpcc.rti.iterations" in names and "mpcc.bounds.v_max" in names and "laps" in names
    assert len(names) == len(set(names)) > 60
    assert all(doc.strip() for _, _, _, doc in rows)


def test_qp_settings_are_the_same_problem_as_the_nlp():
    """The lean path's QPs: the NLP's problem (weights, bounds, band, trust region, model settings)
    solved by qp_warm_start RTI QPs about the guess's track linearization."""
    s = MpccSettings(solver="snopt", horizon=14, edge_margin=0.02, trust_region=0.1, weights=MpccWeights(q_l=50.0),
                     nlp={"qp_warm_start": 3}, solver_options={"Major optimality tolerance": 1e-4},
                     rti={"step_tol": 1e-3, "qp_solver": "clarabel"})
    q = s.qp_settings()
    assert q.solver == "rti" and q.solver_options is None
    for name in ("horizon", "Ts", "band", "edge_margin", "substeps", "max_substeps", "trust_region", "vx_min",
                 "weights", "bounds", "model_backend"):
        assert getattr(q, name) == getattr(s, name), name
    assert (q.rti.iterations, q.rti.relinearize_track, q.rti.qp_solver, q.rti.step_tol) == (3, False, "clarabel", 1e-3)


def test_the_documented_settings_tables_are_the_code():
    """docs/mpcc.md and docs/race_car.md show the tables the fields give (generated: they cannot drift)."""
    import re
    from pathlib import Path

    from metampc_drake.config.fields import markdown_table
    docs = Path(__file__).resolve().parent.parent / "docs"
    import dataclasses

    from metampc_drake.experiments.evaluation_config import EvaluationConfig
    race = tuple(f.name for f in dataclasses.fields(RaceConfig) if f.name != "laps")  # (the race's table has them)
    for page, cls, skip in (("mpcc.md", MpccSettings, ()), ("race_car.md", RaceConfig, ("mpcc",)),
                            ("race_car.md", EvaluationConfig, race)):
        text = (docs / page).read_text()
        found = re.search(rf"<!-- settings:{cls.__name__} -->\n(.*?)<!-- /settings -->", text, re.S)
        assert found, page
        assert found.group(1) == markdown_table(cls, skip=skip), f"docs/{page}: regenerate with config.fields.markdown_table"
