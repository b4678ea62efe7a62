"""Issue 6 (real-time MPCC): the RTI linearization, the CasADi twin of the NLP, and `metampc bench`.

No timing is asserted here; the timings live only in the bench JSON.
"""

import json
import math

import numpy as np
import pytest

from metampc_drake.control.mpcc import MpccSettings, ground_truth_mpcc
from metampc_drake.features.pacejka import PacejkaFeatures, pacejka_alpha
from metampc_drake.models import tires as tr
from metampc_drake.models.track import Track

TIRES = tr.base_tire_pair()


@pytest.fixture(scope="module")
def track():
    return Track.paper()


def _moving_state(track, s=0.3, vx=2.0):
    """A state on the centre line at racing speed (one RK4 substep per stage)."""
    return np.array([*track.position(s), float(track.heading(s)), vx, 0.02, 0.3])


def test_rti_linearization_matches_finite_differences(track):
    """Each stage's linear equality row is x_{k+1} = F(x̄, ū) + ∂F/∂[x, u]·([x, u] − [x̄, ū]),
    with ∂F checked against central differences of the discretized dynamics."""
    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=4, solver="rti")
    x0 = _moving_state(track)
    z = mpcc.cold_start(x0, alpha)
    mpcc.prepare(z, x0, float(z[mpcc.program.ith[0]]), np.zeros(2), alpha)
    mpcc.program.linearize_dynamics(z)
    X, U = mpcc.states_of(z), mpcc.inputs_of(z)
    h = 1e-6
    A_all, b_all = mpcc.program.dynamics_rows  # the rows in the plan's variables (deviation form: shifted in the program)
    for k in range(mpcc.N):
        A, b = A_all[k], b_all[k]
        np.testing.assert_allclose(A[:, 8:14], np.eye(6))
        zbar = np.r_[X[k], U[k]]
        F = lambda v: mpcc.step(v[:6], v[6:], alpha)  # noqa: E731
        J = np.column_stack([(F(zbar + h * e) - F(zbar - h * e)) / (2 * h) for e in np.eye(8)])
        np.testing.assert_allclose(-A[:, :8], J, rtol=1e-5, atol=1e-6)
        # the row holds at (x̄, ū, F(x̄, ū))
        np.testing.assert_allclose(A @ np.r_[zbar, F(zbar)], b, atol=1e-9)


def test_rti_step_from_converged_plan_stays_near_the_nlp(track):
    """From the shifted converged NLP plan, one RTI QP lands near the NLP's next optimum."""
    nlp, alpha = ground_truth_mpcc(track, TIRES, horizon=10, solver="snopt",
                                   solver_options={"Major optimality tolerance": 1e-6})
    rti, _ = ground_truth_mpcc(track, TIRES, horizon=10, solver="rti")
    x0 = _moving_state(track)
    sol, z = nlp.solve(x0, alpha, None)
    assert sol.success
    x1 = sol.X[1]
    guess = nlp.shift(z)
    s_nlp, _ = nlp.solve(x1, alpha, guess)
    s_rti, _ = rti.solve(x1, alpha, guess)
    assert s_nlp.success and s_rti.success
    assert np.max(np.abs(s_rti.u - s_nlp.u)) < 0.02  # the applied input
    assert np.max(np.abs(s_rti.U - s_nlp.U)) < 0.1  # the tail of the plan is only one QP step
    assert np.max(np.abs(s_rti.X[:, :2] - s_nlp.X[:, :2])) < 0.02  # positions, m
    # the RTI plan's true (nonlinear) cost is within 1 % of the NLP optimum
    assert abs(s_rti.cost - s_nlp.cost) < 0.01 * abs(s_nlp.cost)


def test_casadi_mpcc_has_the_drake_nlp_optimum(track):
    """The CasADi + IPOPT (exact Hessian) twin converges to the optimum SNOPT finds on the
    Drake program, from the same guess."""
    pytest.importorskip("casadi")
    from metampc_drake.control.mpcc.casadi import CasadiMpcc
    snopt, alpha = ground_truth_mpcc(track, TIRES, horizon=8, solver="snopt",
                                     solver_options={"Major optimality tolerance": 1e-7},
                                     warm_major_iterations=())  # converge: no capped passes
    cas = CasadiMpcc(track, PacejkaFeatures.of(TIRES.front), PacejkaFeatures.of(TIRES.rear),
                     settings=MpccSettings.make(horizon=8, qp_warm_start=0))
    x0 = _moving_state(track)
    guess = snopt.cold_start(x0, alpha)
    a, za = snopt.solve(x0, alpha, guess)
    b, zb = cas.solve(x0, alpha, guess)
    assert b.success, b.status
    assert snopt.is_feasible(za, 1e-5) and cas.is_feasible(zb, 1e-5)
    assert abs(b.cost - snopt.cost(zb)) < 1e-8  # CasADi's objective is the Drake program's cost
    np.testing.assert_allclose(b.U, a.U, atol=1e-3)
    np.testing.assert_allclose(b.X, a.X, atol=1e-3)
    assert abs(a.cost - b.cost) < 1e-5 * max(1.0, abs(b.cost))


def test_casadi_backend_takes_the_lean_paths_qp_warm_start(track):
    """The CasADi backend is a solve strategy of the same interface as the Drake NLP: with the
    lean path's warm-start QPs (qp_warm_start=2) a warm solve starts IPOPT from the QP plan and
    reaches the optimum that it finds from the shifted plan."""
    pytest.importorskip("casadi")
    from metampc_drake.control.mpcc.casadi import CasadiMpcc
    ff, fr = PacejkaFeatures.of(TIRES.front), PacejkaFeatures.of(TIRES.rear)
    plain = CasadiMpcc(track, ff, fr, settings=MpccSettings.make(horizon=8, qp_warm_start=0))
    lean = CasadiMpcc(track, ff, fr, settings=MpccSettings.make(horizon=8, qp_warm_start=2))
    assert plain.strategy.qp is None and lean.strategy.qp is not None
    alpha = pacejka_alpha(TIRES)
    x0 = _moving_state(track)
    sol, z = plain.solve(x0, alpha)
    assert sol.success, sol.status
    guess = plain.shift(z)
    a, _ = plain.solve(sol.X[1], alpha, guess)
    b, zb = lean.solve(sol.X[1], alpha, guess)
    assert a.success and b.success, (a.status, b.status)
    assert lean.is_feasible(zb, 1e-5)
    np.testing.assert_allclose(b.U, a.U, atol=1e-3)
    np.testing.assert_allclose(b.X, a.X, atol=1e-3)
    assert abs(a.cost - b.cost) < 1e-5 * max(1.0, abs(a.cost))


@pytest.mark.slow
def test_bench_cli_smoke(tmp_path):
    from metampc_drake.cli import main
    out = tmp_path / "bench.json"
    assert main(["bench", "--steps", "3", "--horizon", "8", "--solvers", "rti,snopt,casadi_ipopt",
                 "--no-meta-train", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    for key in ("mpcc", "real_time_factor", "blr_update_us", "meta_train_s", "machine", "config"):
        assert key in d
    assert d["config"]["N"] == 8 and abs(d["config"]["horizon_s"] - 8 / 30) < 1e-12
    for s in ("rti", "snopt"):
        r = d["mpcc"][s]
        for key in ("median_ms", "p95_ms", "p99_ms", "max_ms", "lap_time_s", "failures"):
            assert key in r
        assert r["control_steps"] == 4 and r["lap_time_s"] is None  # 3 steps + initialization
        assert d["real_time_factor"][s] > 0
        # the warm closed loop alone runs faster than the whole run with the cold start
        assert d["real_time_factor_after_initialize"][s] > d["real_time_factor"][s]
        assert r["initialize_wall_s"] + r["advance_wall_s"] <= r["wall_s"]
    try:
        import casadi  # noqa: F401
        assert d["mpcc"]["casadi_ipopt"]["median_ms"] > 0
        assert d["machine"]["casadi"] == casadi.__version__
    except ImportError:
        assert "skipped" in d["mpcc"]["casadi_ipopt"]
    assert set(d["meta_train_s"]) == {"mmpc", "mmpc-gp", "alpaca"}
    assert d["blr_update_us"] > 0


def test_bench_rejects_unknown_solver(tmp_path, capsys):
    from metampc_drake.cli import main
    assert main(["bench", "--solvers", "rti,nope", "--steps", "1", "--json", str(tmp_path / "b.json")]) == 2
    assert "nope" in capsys.readouterr().err


def test_blr_update_timing_helper_runs():
    from metampc_drake.bench import time_update_us
    t = time_update_us(E=4, n=200, batches=4)
    assert t > 0 and math.isfinite(t)
