"""The MPCC's settings objects (control/mpcc/settings.py): flat names, validation, derived settings."""

import dataclasses

import pytest

from metampc_drake.control.mpcc import (DEFAULT_QP_WARM_START, ColdStart, MpccSettings, MpccWeights,
                                        NlpOptions, RtiOptions)


def test_make_maps_the_flat_names_onto_the_option_groups():
    s = MpccSettings.make(solver="rti", horizon=30, qp_solver="piqp", rti_tightening=0.001,
                          rti_cold_iterations=7, cold_iterations=2, qp_warm_start=0,
                          warm_major_iterations=(5,), weights=MpccWeights(q_c=1.0))
    assert (s.solver, s.horizon, s.weights.q_c) == ("rti", 30, 1.0)
    assert s.rti == RtiOptions(qp_solver="piqp", tightening=0.001, cold_iterations=7)
    assert s.cold == ColdStart(iterations=2)
    assert s.nlp == NlpOptions(qp_warm_start=0, warm_major_iterations=(5,))
    assert s.qp_warm_start == 0 and s.band_margin == pytest.approx(s.margin + 0.001)
    # replace keeps what it is not told to change; None is the default warm start
    t = s.replace(horizon=12, rti_iterations=2)
    assert (t.horizon, t.rti.iterations, t.rti.qp_solver, t.cold.iterations) == (12, 2, "piqp", 2)
    assert MpccSettings.make(qp_warm_start=None).nlp.qp_warm_start == DEFAULT_QP_WARM_START
    assert MpccSettings.make(warm_major_iterations=()).nlp.warm_major_iterations == ()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.horizon = 3
    with pytest.raises(TypeError):
        MpccSettings.make(rti_no_such_option=1)


def test_defaults_and_rti_mode():
    s = MpccSettings()
    assert (s.solver, s.horizon, s.Ts, s.margin, s.qp_warm_start) == ("snopt", 25, 1 / 30, 0.03, 2)
    assert MpccSettings.make(solver="rti").qp_warm_start == 0  # no warm-start QPs in RTI mode


def test_validation_messages():
    with pytest.raises(ValueError, match="horizon must be ≥ 2"):
        MpccSettings.make(horizon=1)
    with pytest.raises(ValueError, match="substeps must be ≥ 1"):
        MpccSettings.make(substeps=0)
    with pytest.raises(ValueError, match="unknown solver 'qp'"):
        MpccSettings.make(solver="qp")
    with pytest.raises(ValueError, match="unknown qp_solver 'gurobi'"):
        MpccSettings.make(solver="rti", qp_solver="gurobi")
    with pytest.raises(ValueError, match="rti_tightening is for solver='rti'"):
        MpccSettings.make(rti_tightening=0.001)
    for bad in (-0.001, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="rti_tightening must be a finite distance"):
            MpccSettings.make(solver="rti", rti_tightening=bad)
    for bad in ({"rti_iterations": 0}, {"rti_cold_iterations": 0}, {"rti_extra_iterations": -1}):
        with pytest.raises(ValueError, match="RTI iterations must be ≥ 1 and extra iterations ≥ 0"):
            MpccSettings.make(solver="rti", **bad)


def test_qp_settings_are_the_same_problem_as_the_nlp():
    """The lean path's QP program: the NLP's problem (weights, bounds, band, trust region, model
    settings) solved by qp_warm_start RTI QPs about the guess's track linearization."""
    s = MpccSettings.make(horizon=14, margin=0.02, trust_region=0.1, weights=MpccWeights(q_l=50.0),
                          qp_warm_start=3, solver_options={"Major optimality tolerance": 1e-4},
                          rti_step_tol=1e-3, qp_solver="piqp")
    q = s.qp_settings()
    assert q.solver == "rti" and q.solver_options is None
    for name in ("horizon", "Ts", "margin", "substeps", "max_substeps", "trust_region", "vx_min",
                 "weights", "bounds", "band_margin"):
        assert getattr(q, name) == getattr(s, name), name
    assert (q.rti.iterations, q.rti.relinearize_track, q.rti.qp_solver, q.rti.step_tol) == (3, False, "piqp", 1e-3)
