"""Issue 6 (real-time MPCC): the RTI linearization, the CasADi twin of the NLP, and `metampc bench`.

No timing is asserted here; the timings live only in the bench JSON.
"""

import json
import math

import numpy as np
import pytest

from metampc_drake.bench.runner import BENCH_SETTINGS
from metampc_drake.control.mpcc import ground_truth_mpcc
from metampc_drake.learning.pacejka import PacejkaFeatures, pacejka_alpha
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
    prep = mpcc.prepare(z, x0, float(z[mpcc.layout.ith[0]]), np.zeros(2), alpha)
    F_all, S_all, _ = mpcc.strategy.linearize(z, prep.substeps)
    X, U = mpcc.states_of(z), mpcc.inputs_of(z)
    h = 1e-6
    for k in range(mpcc.N):
        zbar = np.r_[X[k], U[k]]
        F = lambda v: mpcc.model.step(v[:6], v[6:], alpha, prep.substeps)  # noqa: E731
        J = np.column_stack([(F(zbar + h * e) - F(zbar - h * e)) / (2 * h) for e in np.eye(8)])
        np.testing.assert_allclose(S_all[k], J, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(F_all[:, k], F(zbar), atol=1e-12)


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
    from metampc_drake.bench.casadi import CasadiMpcc
    snopt, alpha = ground_truth_mpcc(track, TIRES, settings=BENCH_SETTINGS, horizon=8, solver="snopt",
                                     solver_options={"Major optimality tolerance": 1e-7}, nlp={"warm_major_iterations": ()})  # converge: no capped passes
    cas = CasadiMpcc(track, PacejkaFeatures.of(TIRES.front), PacejkaFeatures.of(TIRES.rear),
                     settings=BENCH_SETTINGS.replace(solver="snopt", horizon=8, nlp={"qp_warm_start": 0}))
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
    from metampc_drake.bench.casadi import CasadiMpcc
    ff, fr = PacejkaFeatures.of(TIRES.front), PacejkaFeatures.of(TIRES.rear)
    plain = CasadiMpcc(track, ff, fr, settings=BENCH_SETTINGS.replace(solver="snopt", horizon=8, nlp={"qp_warm_start": 0}))
    lean = CasadiMpcc(track, ff, fr, settings=BENCH_SETTINGS.replace(solver="snopt", horizon=8, nlp={"qp_warm_start": 2}))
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


def test_casadi_transcription_is_the_prediction_model(track):
    """The CasADi twin's symbolic dynamics evaluate to the MPCC's prediction model (models.race_car.
    bicycle_dynamics) to round-off, also below the slip clamp."""
    ca = pytest.importorskip("casadi")
    from metampc_drake.bench.casadi import casadi_continuous
    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=4, solver="rti")
    xs, us, a = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("a", 2)
    fun = ca.Function("f", [xs, us, a], [casadi_continuous(ca, mpcc.model, xs, us, a)])
    rng = np.random.default_rng(5)
    X = np.column_stack([rng.normal(size=(20, 3)), rng.uniform(-0.1, 3.0, 20),
                         rng.normal(0, 0.2, 20), rng.normal(0, 2.0, 20)])
    U = np.column_stack([rng.uniform(-0.1, 1.0, 20), rng.uniform(-0.35, 0.35, 20)])
    f = mpcc.model.continuous(X.T, U.T, alpha, jacobian=False)
    for k in range(len(X)):
        np.testing.assert_allclose(np.asarray(fun(X[k], U[k], alpha)).ravel(), f[:, k], rtol=1e-13, atol=1e-12)


class _Recording:
    """A CasADi solver that records the arguments of every call."""

    def __init__(self, solver):
        self.solver, self.calls = solver, []

    def __call__(self, **kw):
        self.calls.append(kw)
        return self.solver(**kw)

    def stats(self):
        return self.solver.stats()


@pytest.mark.parametrize("shift", [True, False])
def test_casadi_ipopt_warm_start_reaches_the_default_optimum(track, shift):
    """IPOPT's warm start (the previous solve's multipliers, shifted or as they were, a small
    initial barrier parameter) reaches the optimum of CasADi's default IPOPT on a warm solve."""
    pytest.importorskip("casadi")
    from metampc_drake.bench.casadi import WARM_START_IPOPT_OPTIONS, CasadiMpcc
    ff, fr = PacejkaFeatures.of(TIRES.front), PacejkaFeatures.of(TIRES.rear)
    settings = BENCH_SETTINGS.replace(solver="snopt", horizon=8, nlp={"qp_warm_start": 0})
    plain = CasadiMpcc(track, ff, fr, settings=settings)
    warm = CasadiMpcc(track, ff, fr, settings=settings, casadi_options=WARM_START_IPOPT_OPTIONS,
                      shift_multipliers=shift)
    alpha = pacejka_alpha(TIRES)
    x0 = _moving_state(track)
    sol, z = plain.solve(x0, alpha)
    sw, zw = warm.solve(x0, alpha)
    assert sol.success and sw.success, (sol.status, sw.status)
    assert warm.strategy.multipliers is not None  # kept for the next solve
    lam_x, lam_g = warm.strategy.multipliers
    sx, sg = warm.strategy.shift_multipliers(lam_x, lam_g)
    N = warm.N
    np.testing.assert_array_equal(sx[warm.program.iu[:-2]], lam_x[warm.program.iu[2:]])
    np.testing.assert_array_equal(sg[:6 * (N - 1)], lam_g[6:6 * N])  # the dynamics rows
    np.testing.assert_array_equal(sg[-2:], lam_g[-2:])  # the last band row repeated
    M = int(warm.program.substeps)
    spy = warm.strategy.casadi_solvers[M] = _Recording(warm.strategy.casadi_solvers[M])
    a, _ = plain.solve(sol.X[1], alpha, plain.shift(z))
    b, zb = warm.solve(sol.X[1], alpha, warm.shift(zw))
    assert a.success and b.success, (a.status, b.status)
    assert "lam_x0" in spy.calls[0] and "lam_g0" in spy.calls[0]
    np.testing.assert_array_equal(spy.calls[0]["lam_g0"], sg if shift else lam_g)
    assert warm.is_feasible(zb, 1e-5)
    np.testing.assert_allclose(b.U, a.U, atol=1e-3)
    np.testing.assert_allclose(b.X, a.X, atol=1e-3)
    assert abs(a.cost - b.cost) < 1e-5 * max(1.0, abs(a.cost))


def test_casadi_rti_step_from_converged_plan_stays_near_the_nlp(track):
    """The CasADi SQP-RTI: from the shifted converged plan, one QP (OSQP) lands near IPOPT's next
    optimum, as the Drake RTI does (test_rti_step_from_converged_plan_stays_near_the_nlp)."""
    pytest.importorskip("casadi")
    from metampc_drake.bench.casadi import CasadiMpcc
    from metampc_drake.bench.casadi_rti import CasadiRtiMpcc
    ff, fr = PacejkaFeatures.of(TIRES.front), PacejkaFeatures.of(TIRES.rear)
    settings = BENCH_SETTINGS.replace(solver="snopt", horizon=10, nlp={"qp_warm_start": 0})
    nlp = CasadiMpcc(track, ff, fr, settings=settings)
    rti = CasadiRtiMpcc(track, ff, fr, settings=settings)
    alpha = pacejka_alpha(TIRES)
    x0 = _moving_state(track)
    sol, z = nlp.solve(x0, alpha)
    cold, _ = rti.solve(x0, alpha)  # a cold start is IPOPT's
    assert sol.success and cold.success
    np.testing.assert_allclose(cold.U, sol.U, atol=1e-6)
    x1 = sol.X[1]
    s_nlp, _ = nlp.solve(x1, alpha, nlp.shift(z))
    s_rti, z_rti = rti.solve(x1, alpha, rti.shift(z))
    assert s_nlp.success and s_rti.success, (s_nlp.status, s_rti.status)
    assert s_rti.iterations == 1 and s_rti.solves == 1
    assert np.max(np.abs(s_rti.u - s_nlp.u)) < 0.02
    assert np.max(np.abs(s_rti.U - s_nlp.U)) < 0.1
    assert np.max(np.abs(s_rti.X[:, :2] - s_nlp.X[:, :2])) < 0.02
    assert abs(s_rti.cost - s_nlp.cost) < 0.01 * abs(s_nlp.cost)
    assert abs(s_rti.cost - rti.cost(z_rti)) < 1e-8  # its cost is the program's at the plan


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
        assert r["warm_up_wall_s"] > 0  # the untimed race before the timed one
    try:
        import casadi  # noqa: F401
        assert d["mpcc"]["casadi_ipopt"]["median_ms"] > 0
        assert d["machine"]["casadi"] == casadi.__version__
    except ImportError:
        assert "skipped" in d["mpcc"]["casadi_ipopt"]
    assert set(d["meta_train_s"]) == {"mmpc", "mmpc-gp", "alpaca"}
    assert d["blr_update_us"] > 0


@pytest.mark.slow
def test_bench_races_the_main_jobs_controller_and_the_warm_casadi_peer(tmp_path):
    """``mmpc_snopt``/``mmpc_rti`` (the main job's MMPC on the unseen tire) and ``casadi_ipopt_warm``
    carry every figure of a ground-truth entry."""
    from metampc_drake.cli import main
    from metampc_drake.experiments.race_config import UNSEEN_TIRE
    out = tmp_path / "bench.json"
    solvers = ["rti", "mmpc_snopt", "mmpc_rti", "casadi_ipopt_warm", "casadi_rti"]
    assert main(["bench", "--steps", "3", "--horizon", "8", "--solvers", ",".join(solvers),
                 "--no-meta-train", "--json", str(out)]) == 0
    d = json.loads(out.read_text())
    gt = d["mpcc"]["rti"]
    for s in ("mmpc_snopt", "mmpc_rti"):
        r = d["mpcc"][s]
        assert set(gt) <= set(r)
        assert r["controller"] == "mmpc" and r["N"] == 25  # the main job's horizon, not --horizon
        assert r["tire"]["rear"] == pytest.approx(dict(zip(("B", "C", "D"), UNSEEN_TIRE)))
        assert r["control_steps"] == 4 and r["median_ms"] > 0 and r["lap_time_s"] is None
        assert d["real_time_factor"][s] > 0 and d["real_time_factor_after_initialize"][s] > 0
        assert s not in d["lap_time_vs_converged"] and d["main_job_lap_time_vs_snopt"][s] is None
    try:
        import casadi  # noqa: F401
    except ImportError:
        assert "skipped" in d["mpcc"]["casadi_ipopt_warm"] and "skipped" in d["mpcc"]["casadi_rti"]
    else:
        for s in ("casadi_ipopt_warm", "casadi_rti"):
            r = d["mpcc"][s]
            assert set(gt) <= set(r) and r["control_steps"] == 4 and r["failures"] == 0


def test_bench_rejects_unknown_solver(tmp_path, capsys):
    from metampc_drake.cli import main
    assert main(["bench", "--solvers", "rti,nope", "--steps", "1", "--json", str(tmp_path / "b.json")]) == 2
    assert "nope" in capsys.readouterr().err


def test_blr_update_timing_helper_runs():
    from metampc_drake.bench.runner import time_update_us
    t = time_update_us(E=4, n=200, batches=4)
    assert t > 0 and math.isfinite(t)
