"""MPCC as a Drake MathematicalProgram (control/mpcc/)."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.symbolic import Variable

from metampc_drake.control.mpcc import (Mpcc, MpccSettings, MpccSolution, ground_truth_mpcc,
                                        linearize_track)
from metampc_drake.control.mpcc.guesses import prepare_guess
from metampc_drake.learning.pacejka import PacejkaFeatures, feature_tire, pacejka_alpha
from metampc_drake.learning.featuremap import SoRFeatures
from metampc_drake.models import race_car as rc
from metampc_drake.models import tires as tr
from metampc_drake.models.track import Track
from metampc_drake.systems.mpc_controller import MpcController

TIRES = tr.base_tire_pair()
S0 = 0.2  # on the start straight of the paper track (curvature 0 up to s ≈ 1.1 m)


@pytest.fixture(scope="module")
def track():
    return Track.paper()


def straight_state(track, vx=1.5, s=S0, offset=0.0):
    p = track.position(s) + offset * track.normal(s)
    return np.array([p[0], p[1], float(track.heading(s)), vx, 0.0, 0.0])


@pytest.fixture(scope="module")
def solved(track):
    """One SNOPT MPCC (built once for the module) and a cold solve on the straight."""
    mpcc, alpha = ground_truth_mpcc(track, TIRES, solver="snopt", horizon=20)
    x0 = straight_state(track)
    sol, z = mpcc.solve(x0, alpha)
    return mpcc, alpha, x0, sol, z


# ------------------------------------------------------------------ features and model
def test_pacejka_features_times_alpha_is_the_tire():
    tire = TIRES.rear
    phi = PacejkaFeatures.of(tire)
    s = np.linspace(-0.6, 0.6, 41)
    np.testing.assert_allclose(phi.batch(s)[:, 0] * tire.D, tire(s), rtol=0, atol=1e-15)
    for si in (-0.3, 0.0, 0.17):
        assert phi(np.array([si]))[0] * tire.D == pytest.approx(float(tire(si)), abs=1e-15)
    np.testing.assert_allclose(phi.batch_derivative(s)[:, 0] * tire.D, tire.derivative(s),
                               rtol=1e-12, atol=1e-15)
    # AutoDiffXd and symbolic inputs
    ad = phi(InitializeAutoDiff(np.array([0.1])).ravel())
    assert ExtractValue(ad).ravel()[0] * tire.D == pytest.approx(float(tire(0.1)), abs=1e-15)
    assert ExtractGradient(ad)[0, 0] * tire.D == pytest.approx(float(tire.derivative(0.1)), rel=1e-12)
    v = Variable("s")
    expr = phi(np.array([v]))[0]
    assert expr.Evaluate({v: 0.23}) * tire.D == pytest.approx(float(tire(0.23)), abs=1e-15)
    np.testing.assert_allclose(pacejka_alpha(TIRES), [TIRES.front.D, TIRES.rear.D])


def _race_car_jacobian(x, u, tires):
    z = InitializeAutoDiff(np.r_[x, u])
    f = rc.continuous_dynamics(z[:6, 0], z[6:, 0], tires)
    return ExtractValue(f).ravel(), ExtractGradient(f)


def test_model_and_jacobians_match_race_car(track):
    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=3, solver="rti")
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.normal(size=(5, 3)), rng.uniform(0.3, 3.0, 5),
                         rng.normal(0, 0.2, 5), rng.normal(0, 2.0, 5)])
    U = np.column_stack([rng.uniform(-0.1, 1.0, 5), rng.uniform(-0.35, 0.35, 5)])
    f, A, B, _ = mpcc.model.continuous(X.T, U.T, alpha)
    # the one prediction model: the plant's equations, the same values to the bit
    np.testing.assert_array_equal(f, rc.continuous_dynamics(X.T, U.T, TIRES))
    np.testing.assert_array_equal(mpcc.model.continuous(X.T, U.T, alpha, jacobian=False), f)
    for k in range(5):
        fv, J = _race_car_jacobian(X[k], U[k], TIRES)
        np.testing.assert_allclose(f[:, k], fv, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(A[k], J[:, :6], rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(B[k], J[:, 6:], rtol=1e-10, atol=1e-9)
    # one stage of the discretization is race_car.rk4_step; its Jacobian that of rk4_step
    for M in (1, 3):
        xn, S = mpcc.model.discrete(X.T, U.T, alpha, M, jacobian=True)
        np.testing.assert_allclose(xn.T, rc.rk4_step(X.T, U.T, mpcc.Ts, TIRES, n_substeps=M).T,
                                   rtol=1e-12, atol=1e-12)
        z = InitializeAutoDiff(np.r_[X[0], U[0]])
        ref = rc.rk4_step(z[:6, 0], z[6:, 0], mpcc.Ts, TIRES, n_substeps=M)
        np.testing.assert_allclose(S[0, :, :8], ExtractGradient(ref), rtol=1e-9, atol=1e-8)
    # ∂/∂α: α scales the Pacejka peaks
    h = 1e-6
    scaled = tr.TirePair(TIRES.front.scaled(1 + h), TIRES.rear)
    fd = (rc.rk4_step(X[0], U[0], mpcc.Ts, scaled, n_substeps=3)
          - rc.rk4_step(X[0], U[0], mpcc.Ts, TIRES, n_substeps=3)) / (TIRES.front.D * h)
    np.testing.assert_allclose(S[0, :, 8], fd, rtol=1e-4, atol=1e-6)


def test_learned_features_give_the_jacobian_of_their_autodiff(track):
    """With learned (SoR) features the model's analytic Jacobian equals AutoDiff through the model."""
    sor = SoRFeatures(np.linspace(-0.4, 0.4, 5)[:, None], lengthscale=0.15, outputscale=1.0)
    mpcc = Mpcc(track, sor, sor, settings=MpccSettings(horizon=3, solver="rti"))
    alpha = np.r_[np.linspace(-0.2, 0.2, 5), np.linspace(-0.15, 0.15, 5)]
    x, u = np.array([0.1, -0.2, 0.3, 1.2, 0.1, 1.5]), np.array([0.4, 0.12])
    tires = (feature_tire(sor, alpha[:5]), feature_tire(sor, alpha[5:]))
    f, A, B, G = mpcc.model.continuous(x[:, None], u[:, None], alpha)
    np.testing.assert_allclose(f[:, 0], rc.continuous_dynamics(x, u, tires), rtol=1e-12)
    ad_tires = tuple(lambda s, a=a: sor(np.array([s])) @ a for a in (alpha[:5], alpha[5:]))
    _, J = _race_car_jacobian(x, u, ad_tires)
    np.testing.assert_allclose(A[0], J[:, :6], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(B[0], J[:, 6:], rtol=1e-6, atol=1e-6)
    assert G.shape == (1, 6, 10)


def test_nlp_dynamics_constraint_gradient_matches_finite_differences(solved):
    mpcc, alpha, x0, sol, z = solved
    evaluator = mpcc.program.dynamics_binding.evaluator()
    idx = np.asarray(mpcc.prog.FindDecisionVariableIndices(mpcc.program.dynamics_binding.variables()))
    rng = np.random.default_rng(0)
    v = z[idx] + 1e-3 * rng.normal(size=len(idx))
    J = ExtractGradient(evaluator.Eval(InitializeAutoDiff(v)))
    h = 1e-6
    cols = rng.choice(len(v), 40, replace=False)
    for j in cols:
        e = np.zeros(len(v))
        e[j] = h
        fd = (evaluator.Eval(v + e) - evaluator.Eval(v - e)) / (2 * h)
        np.testing.assert_allclose(J[:, j], fd, rtol=1e-5, atol=1e-6)
    pattern = np.zeros(J.shape, bool)
    for r, c in evaluator.gradient_sparsity_pattern():
        pattern[r, c] = True
    assert np.all(J[~pattern] == 0.0)


def test_dynamics_memo_returns_the_values_of_a_fresh_evaluation(solved):
    """The one-point memo of the NLP's dynamics values: a repeated point gives the values of a
    fresh evaluation exactly (and its residual to a value-only request), a different point or
    substep count is evaluated anew."""
    mpcc, alpha, x0, sol, z = solved
    program = mpcc.program
    idx = np.asarray(mpcc.prog.FindDecisionVariableIndices(program.dynamics_binding.variables()))
    v = z[idx].copy()
    r1, J1 = program.dynamics_values(v, True)
    r2, J2 = program.dynamics_values(v.copy(), True)
    assert r2 is r1 and J2 is J1
    assert program.dynamics_values(v.copy(), False) is r1
    program.clear_memo()
    r3, J3 = program.dynamics_values(v, True)
    np.testing.assert_array_equal(r3, r1)
    np.testing.assert_array_equal(J3, J1)
    w = v.copy()
    w[3] += 1e-3
    r4, _ = program.dynamics_values(w, True)
    assert np.max(np.abs(r4 - r1)) > 1e-6
    substeps = program.substeps
    try:
        program.substeps = substeps + 1
        r5, _ = program.dynamics_values(w, True)
        assert r5 is not r4 and np.max(np.abs(r5 - r4)) > 0
    finally:
        program.substeps = substeps


# ------------------------------------------------------------------ the program
def test_protocol_attributes(solved):
    mpcc, alpha, *_ = solved
    assert (mpcc.nx, mpcc.nu, mpcc.N, mpcc.num_features) == (6, 2, 20, 2)
    assert mpcc.num_vars == mpcc.prog.num_vars()
    np.testing.assert_allclose(mpcc.safe_input(straight_state(mpcc.track)), [-0.1, 0.0])
    T_hold, d = mpcc.safe_input(straight_state(mpcc.track, vx=0.05))
    assert d == 0.0 and 0.0 < T_hold < 0.3  # no braking (reversing) at standstill


def test_step_on_straight_makes_progress_within_bounds(solved, track):
    mpcc, alpha, x0, sol, z = solved
    assert isinstance(sol, MpccSolution) and sol.success, sol.status
    assert sol.u.shape == (2,) and sol.U.shape == (20, 2) and sol.X.shape == (21, 6)
    np.testing.assert_allclose(sol.X[0], x0)
    assert sol.theta[0] == pytest.approx(S0, abs=1e-6)
    assert np.all(np.diff(sol.theta) > 0) and sol.theta[-1] - sol.theta[0] > 0.5
    assert np.all(sol.vs > 0)
    b = mpcc.bounds
    assert np.all(sol.U[:, 0] >= b.T_min - 1e-6) and np.all(sol.U[:, 0] <= b.T_max + 1e-6)
    assert np.all(np.abs(sol.U[:, 1]) <= b.delta_max + 1e-6)
    assert np.all(np.abs(np.diff(sol.U, axis=0)) <= np.array([b.dT_max, b.ddelta_max]) * mpcc.Ts + 1e-6)
    e_c, e_l = track.errors(sol.X[1:, 0], sol.X[1:, 1], sol.theta[1:])
    wl, wr = track.half_widths(sol.theta[1:])
    assert np.all(e_c <= wl - mpcc.margin + 1e-4) and np.all(-e_c <= wr - mpcc.margin + 1e-4)
    on_straight = sol.theta[1:] < 1.0  # the linearization is exact on the straight
    assert np.max(np.abs(e_l[on_straight])) < 0.01  # θ tracks the car
    assert np.all(sol.slack < 1e-6)


def test_plan_satisfies_the_discretized_dynamics(solved):
    mpcc, alpha, x0, sol, z = solved
    assert np.max(np.abs(mpcc.dynamics_residual(z))) < 1e-5
    # and that discretization is race_car.rk4_step with the true tires
    X = rc.rk4_step(sol.X[:-1].T, sol.U.T, mpcc.Ts, TIRES, n_substeps=mpcc.substeps).T
    np.testing.assert_allclose(sol.X[1:], X, atol=1e-5)


def test_program_is_built_once_and_reused(solved, track):
    mpcc, alpha, x0, sol, z = solved
    prog = mpcc.prog
    n_cost, n_con = len(prog.GetAllCosts()), len(prog.GetAllConstraints())
    guess = mpcc.shift(z)
    x1 = rc.rk4_step(x0, sol.u, mpcc.Ts, TIRES, n_substeps=4)
    sol_a, z_a = mpcc.solve(x1, alpha, guess)
    sol_b, z_b = mpcc.solve(x1, 0.7 * alpha, guess)  # 30 % less grip
    sol_c, z_c = mpcc.solve(x1 + np.array([0, 0, 0, 0.3, 0, 0]), alpha, guess)  # faster
    assert mpcc.prog is prog and mpcc.num_vars == prog.num_vars()
    assert (len(prog.GetAllCosts()), len(prog.GetAllConstraints())) == (n_cost, n_con)
    assert sol_a.success and sol_b.success and sol_c.success
    np.testing.assert_allclose(z_b[mpcc.layout.ia], 0.7 * alpha)
    assert np.max(np.abs(z_b - z_a)) > 1e-3 and np.max(np.abs(z_c - z_a)) > 1e-3
    np.testing.assert_allclose(sol_c.X[0], x1 + np.array([0, 0, 0, 0.3, 0, 0]))


def test_shift_is_a_valid_warm_start(solved, track):
    mpcc, alpha, x0, sol, z = solved
    g = mpcc.shift(z)
    X, Xg = mpcc.states_of(z), mpcc.states_of(g)
    np.testing.assert_allclose(Xg[:-1], X[1:])
    np.testing.assert_allclose(Xg[-1], mpcc.step(X[-1], sol.U[-1], alpha))
    np.testing.assert_allclose(mpcc.inputs_of(g)[:-1], sol.U[1:])
    np.testing.assert_allclose(g[mpcc.layout.iup], sol.U[0])  # the applied input → rate penalty
    th = mpcc.theta_of(g)
    np.testing.assert_allclose(th[:-1], sol.theta[1:])
    assert th[-1] == pytest.approx(sol.theta[-1] + mpcc.Ts * sol.vs[-1])
    # the shifted plan is dynamically consistent (extension by the model itself) ...
    assert np.max(np.abs(mpcc.dynamics_residual(g))) < 1e-5
    # ... and, from the state the plant reaches, warm-starts a successful solve with θ_0 and
    # u_prev taken from it
    x1 = rc.rk4_step(x0, sol.u, mpcc.Ts, TIRES, n_substeps=4)
    sol1, z1 = mpcc.solve(x1, alpha, g)
    assert sol1.success and not sol1.cold and sol1.solves == 1
    assert sol1.theta[0] == pytest.approx(sol.theta[1])
    np.testing.assert_allclose(z1[mpcc.layout.iup], sol.U[0])
    assert sol1.theta[-1] > sol.theta[-1]


def test_failure_is_reported_not_raised(track):
    # an iteration limit that stops SNOPT before it converges
    mpcc, alpha = ground_truth_mpcc(track, TIRES, solver="snopt", horizon=10, accept_feasible_iterate=False, solver_options={"Major iterations limit": 1,
                                                    "Major optimality tolerance": 1e-9}, cold={"iterations": 1})
    sol, z = mpcc.solve(straight_state(track), alpha)
    assert not sol.success and "IterationLimit" in sol.status
    assert z.shape == (mpcc.num_vars,)
    # an infeasible problem: far too fast to stay within v_max = 5 m/s
    mpcc, alpha = ground_truth_mpcc(track, TIRES, solver="snopt", horizon=10, cold={"iterations": 1})
    sol, z = mpcc.solve(straight_state(track, vx=8.0), alpha)
    assert not sol.success
    sol, z = mpcc.solve(np.full(6, np.nan), alpha)
    assert not sol.success and sol.u.shape == (2,)
    with pytest.raises(ValueError):
        mpcc.solve(straight_state(track), np.ones(3))


def test_rti_step(track):
    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=20, solver="rti")
    x0 = straight_state(track)
    sol, z = mpcc.solve(x0, alpha)
    assert sol.success, sol.status
    x1 = rc.rk4_step(x0, sol.u, mpcc.Ts, TIRES, n_substeps=4)
    sol1, z1 = mpcc.solve(x1, alpha, mpcc.shift(z))
    assert sol1.success and sol1.theta[-1] > sol1.theta[0] + 0.5
    assert sol1.dynamics_residual < 0.05
    assert np.all(np.abs(sol1.U[:, 1]) <= mpcc.bounds.delta_max + 1e-6)


def test_rti_extra_iterations_continue_the_sqp_until_the_plan_keeps_the_dynamics(track):
    """A warm RTI step whose one QP leaves the nonlinear dynamics broken by more than
    ``max_residual`` fails without extra iterations; with them the same step re-linearizes about its
    plan (the SQP continued) until the residual is below the bound, and succeeds. The residual is
    checked against the car model's own RK4 of the plan's inputs."""
    base, alpha = ground_truth_mpcc(track, TIRES, horizon=20, solver="rti", rti={"iterations": 1, "extra_iterations": 0})
    x0 = straight_state(track)
    sol, z = base.solve(x0, alpha)
    x1 = rc.rk4_step(x0, sol.u, base.Ts, TIRES, n_substeps=4)
    guess = base.shift(z)
    one, _ = base.solve(x1, 0.6 * alpha, guess)  # the grip drops: the one QP's plan is off the dynamics
    assert one.success and one.iterations == 1 and one.dynamics_residual > 0
    bound = one.dynamics_residual / 4
    for extra, ok in ((0, False), (3, True)):
        mpcc, _ = ground_truth_mpcc(track, TIRES, horizon=20, solver="rti", rti={"iterations": 1, "max_residual": bound, "extra_iterations": extra})
        mpcc.solve(x0, alpha)  # the same cold start
        step, zs = mpcc.solve(x1, 0.6 * alpha, guess)
        assert step.success is ok, (extra, step.status, step.dynamics_residual, bound)
        if ok:
            assert 1 < step.iterations <= 1 + extra and step.dynamics_residual <= bound
            X, U = mpcc.states_of(zs), mpcc.inputs_of(zs)
            low = tr.TirePair(*(tr.PacejkaTire(t.B, t.C, 0.6 * t.D) for t in (TIRES.front, TIRES.rear)))
            fine = max(np.max(np.abs(X[k + 1] - rc.rk4_step(X[k], U[k], mpcc.Ts, low, n_substeps=64)))
                       for k in range(len(U)))
            assert fine <= bound


EXACT_QP = {"tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9, "tol_ktratio": 1e-7,
            "iterative_refinement_enable": True}


def _launch_inputs(track, problems, steps=45):
    """Applied inputs of each problem along one closed-loop launch (N = 30, the plant driven by the
    first problem's plan, every problem solving from the same state and guess)."""
    lead = problems[0][0]
    alpha = problems[0][1]
    x = straight_state(track, vx=0.0)
    sol, z = lead.solve(x, alpha)
    out = [[] for _ in problems]
    for _ in range(steps):
        x = rc.rk4_step(x, sol.u, lead.Ts, TIRES, n_substeps=4)
        guess = lead.shift(z)
        for i, (m, a) in enumerate(problems[1:], start=1):
            si, _ = m.solve(x, a, guess)
            assert si.success, si.status
            out[i].append(si.u)
        sol, z = lead.solve(x, alpha, guess)
        assert sol.success, sol.status
        out[0].append(sol.u)
    return [np.array(o) for o in out]


def test_rti_qp_is_solved_to_its_tolerance(track):
    """The RTI's QPs at the default tolerances give the inputs of the same QPs solved to 1e-9
    (Clarabel; independent truth) within 1e-3 along a launch."""
    ref = ground_truth_mpcc(track, TIRES, horizon=30, solver="rti", solver_options=EXACT_QP, rti={"qp_solver": "clarabel"})
    dev = ground_truth_mpcc(track, TIRES, horizon=30, solver="rti")
    u_ref, u_dev = _launch_inputs(track, [ref, dev])
    assert np.max(np.abs(u_dev - u_ref)) < 1e-3, np.max(np.abs(u_dev - u_ref))


def test_the_rti_does_not_depend_on_where_the_track_lies(track):
    """The same race on the paper track moved by (100, 100) m: the QPs are in the deviation
    Δ = z − z̄, so the RTI plans (and the applied inputs) are the same to round-off."""
    d = track.to_dict()
    for k in ("X", "X_i", "X_o", "Y", "Y_i", "Y_o"):
        d[k] = list(np.asarray(d[k]) + 100.0)
    moved = Track.from_dict(d, name="paper+100")
    shift = np.array([100.0, 100.0, 0, 0, 0, 0])
    a, alpha = ground_truth_mpcc(track, TIRES, horizon=30, solver="rti")
    b, _ = ground_truth_mpcc(moved, TIRES, horizon=30, solver="rti")
    x = straight_state(track, vx=0.0)
    sa, za = a.solve(x, alpha)
    sb, zb = b.solve(x + shift, alpha)
    worst = 0.0
    for _ in range(20):
        worst = max(worst, float(np.max(np.abs(sa.u - sb.u))))
        x = rc.rk4_step(x, sa.u, a.Ts, TIRES, n_substeps=4)
        sa, za = a.solve(x, alpha, a.shift(za))
        sb, zb = b.solve(x + shift, alpha, b.shift(zb))
        assert sa.success and sb.success
    assert worst < 1e-4, worst


def test_wrapped_by_mpc_controller(track):
    from pydrake.systems.analysis import Simulator

    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=15, solver="rti")
    controller = MpcController(mpcc, period=1.0 / 30.0)
    context = controller.CreateDefaultContext()
    controller.GetInputPort("state").FixValue(context, straight_state(track))
    controller.GetInputPort("alpha").FixValue(context, alpha)
    sim = Simulator(controller, context)
    sim.Initialize()  # the initialization event solves once
    sim.AdvanceTo(2.5 / 30.0)  # two periodic solves (warm)
    stats = controller.GetOutputPort("solve_stats").Eval(context)
    u = controller.GetOutputPort("control").Eval(context)
    assert stats[3] == 4 and stats[2] == 0  # solves (initialization, t = 0, 1/30, 2/30), failures
    assert -0.1 <= u[0] <= 1.0 and abs(u[1]) <= 0.35
    assert controller.GetOutputPort("plan").Eval(context).shape == (mpcc.num_vars,)


def test_mpcc_controller_periodic_update_equals_direct_solve(track):
    """One periodic update of the MPCC controller applies the first input of a direct solve of the
    same problem from the same state (cold start, both deterministic)."""
    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=15, solver="rti")
    twin, _ = ground_truth_mpcc(track, TIRES, horizon=15, solver="rti")
    x0 = straight_state(track)
    direct, _ = twin.solve(x0, alpha, None)
    controller = MpcController(mpcc, period=1.0 / 30.0)
    context = controller.CreateDefaultContext()
    controller.GetInputPort("state").FixValue(context, x0)
    controller.GetInputPort("alpha").FixValue(context, alpha)
    context.SetDiscreteState(controller.EvalUniquePeriodicDiscreteUpdate(context))
    np.testing.assert_allclose(controller.GetOutputPort("control").Eval(context), direct.u, atol=1e-9)
    assert direct.success and direct.u[0] > 0  # accelerating along the straight


# ------------------------------------------------------------------ lean NLP path (docs/mpcc.md)
def _warm_problem(track, mpcc, alpha):
    """A warm step: the measured state one period after a cold solve, the shifted plan."""
    x0 = straight_state(track, vx=2.0)
    sol, z = mpcc.solve(x0, alpha)
    assert sol.success
    return rc.rk4_step(x0, sol.u, mpcc.Ts, TIRES, n_substeps=4), mpcc.shift(z)


def test_sqp_warm_start_reaches_the_old_paths_optimum(track):
    """SNOPT from the SQP warm start (uncapped, tight tolerance) converges to the optimum that
    SNOPT from the shifted plan finds: the warm start changes the start point, not the problem."""
    opts = {"Major optimality tolerance": 1e-7}
    old, alpha = ground_truth_mpcc(track, TIRES, solver="snopt", horizon=12, solver_options=opts, nlp={"qp_warm_start": 0})
    new, _ = ground_truth_mpcc(track, TIRES, solver="snopt", horizon=12, solver_options=opts, nlp={"qp_warm_start": 2, "warm_major_iterations": ()})
    assert old.strategy.qp is None and new.strategy.qp is not None
    assert not new.strategy.qp.settings.rti.relinearize_track
    x1, guess = _warm_problem(track, old, alpha)
    a, za = old.solve(x1, alpha, guess)
    b, zb = new.solve(x1, alpha, guess)
    assert a.success and b.success, (a.status, b.status)
    np.testing.assert_allclose(new.program.linearization.theta_bar, old.program.linearization.theta_bar)  # same track linearization
    np.testing.assert_allclose(b.U, a.U, atol=1e-3)
    np.testing.assert_allclose(b.X, a.X, atol=1e-3)
    assert abs(a.cost - b.cost) < 1e-5 * max(1.0, abs(a.cost))
    assert b.iterations < a.iterations  # the QP plan is the better start


def test_lean_snopt_is_feasible_near_optimal_and_deterministic(track):
    """Lean path (2 QPs, then SNOPT passes capped at 3 major iterations; the NLP's default, off
    with qp_warm_start=0 and in RTI mode): a feasible plan whose cost is within 1 % of the
    converged optimum, identical run to run."""
    conv, alpha = ground_truth_mpcc(track, TIRES, solver="snopt", horizon=12, solver_options={"Major optimality tolerance": 1e-7}, nlp={"qp_warm_start": 0})
    lean, _ = ground_truth_mpcc(track, TIRES, solver="snopt", horizon=12)
    assert lean.settings.qp_warm_start == 2 and lean.strategy.qp is not None
    assert lean.settings.nlp.warm_major_iterations == (3, 3, 3, 3)
    assert conv.strategy.qp is None
    ipopt = ground_truth_mpcc(track, TIRES, horizon=4, solver="ipopt")[0]
    assert ipopt.settings.qp_warm_start == 2 and ipopt.strategy.qp is not None
    assert ipopt.strategy.capped_options == []
    assert ground_truth_mpcc(track, TIRES, horizon=4, solver="rti")[0].settings.qp_warm_start == 0
    x1, guess = _warm_problem(track, conv, alpha)
    a, _ = conv.solve(x1, alpha, guess)
    b, zb = lean.solve(x1, alpha, guess)
    c, zc = lean.solve(x1, alpha, guess)
    assert a.success and b.success, (a.status, b.status)
    assert lean.is_feasible(zb)
    assert b.cost >= a.cost - 1e-6  # no better than the optimum ...
    assert b.cost - a.cost < 0.01 * abs(a.cost)  # ... and close to it
    np.testing.assert_array_equal(zb, zc)
    assert b.status == c.status and b.iterations == c.iterations


def test_lean_path_qp_taking_over_the_nlps_preparation_equals_its_own(track):
    """The lean path's QPs run from the NLP's Preparation (clipped guess, steering limits, substeps
    and track linearization computed once) give the plan of the same QPs from a preparation of
    their own: the same data and the same QP plan, to the bit."""
    lean, alpha = ground_truth_mpcc(track, TIRES, solver="snopt", horizon=12)
    x1, guess = _warm_problem(track, lean, alpha)
    L, qp = lean.layout, lean.strategy.qp
    theta0, u_prev = float(guess[L.ith[0]]), guess[L.iup]
    z = guess.copy()
    z[L.ith[0]] = theta0
    shared = lean.prepare(z, x1, theta0, u_prev, alpha)
    plans = []
    for own in (False, True):
        zq = z.copy()
        lean.model.clear_memo()
        prep = (prepare_guess(qp.settings, qp.layout, qp.model, track, zq, x1, theta0, u_prev, alpha, lean.band_margin)
                if own else shared)
        lin = prep.linearization
        data = (prep.substeps, prep.steer_limit.copy(), lin.Q, lin.b, lin.c, lin.A, lin.lb, lin.ub)
        sol, zq = qp.run(zq, cold=False, prep=prep)
        assert sol.success, sol.status
        plans.append((data, zq))
    (d1, z1), (d2, z2) = plans
    assert d1[0] == d2[0]
    for a1, a2 in zip(d1[1:], d2[1:]):
        np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(z1, z2)


def test_lean_snopt_with_learned_features(track):
    """The warm start's QP program takes the same feature maps (numpy, batch_derivative)."""
    feats = SoRFeatures(np.linspace(-0.6, 0.6, 9)[:, None], lengthscale=0.15, outputscale=1.0)
    rng = np.random.default_rng(0)
    mpcc = Mpcc(track, feats, feats, settings=MpccSettings().replace(solver="snopt", horizon=10, nlp={"qp_warm_start": 2}))
    # α: the least-squares fit of the true tires on the features
    s = np.linspace(-0.5, 0.5, 101)
    Phi = feats.batch(s[:, None])
    alpha = np.concatenate([np.linalg.lstsq(Phi, TIRES.front(s), rcond=None)[0],
                            np.linalg.lstsq(Phi, TIRES.rear(s), rcond=None)[0]])
    x1, guess = _warm_problem(track, mpcc, alpha)
    sol, z = mpcc.solve(x1 + 1e-4 * rng.standard_normal(6) * [1, 1, 0, 0, 0, 0], alpha, guess)
    assert sol.success, sol.status
    assert mpcc.is_feasible(z) and sol.dynamics_residual < 1e-5


def test_substep_choice_is_the_smallest_stable_count(track):
    """The RK4 substeps are the smallest M in [min, max] with ρ(∂f/∂(v_x, v_y, ω)) · Ts / M ≤ 2.5
    over every stage, from each stage's eigenvalues here, on plans from a crawl (stiff: many
    substeps) to racing speed (one), with the numpy and the numba model."""
    from metampc_drake.control.mpcc import compiled
    rng = np.random.default_rng(7)
    for backend in ("numpy", "numba") if compiled.available() else ("numpy",):
        mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=10, solver="rti", model_backend=backend)
        model = mpcc.model
        seen = set()
        for vx_top in (0.05, 0.1, 0.2, 0.4, 1.0, 2.0, 4.0):
            for _ in range(20):
                X = np.tile(straight_state(track), (10, 1))
                X[:, 3] = rng.uniform(0.02, vx_top, 10)
                X[:, 4] = rng.normal(0.0, 0.1 * vx_top, 10)
                X[:, 5] = rng.normal(0.0, 1.0, 10)
                U = np.column_stack([rng.uniform(-0.1, 1.0, 10), rng.uniform(-0.3, 0.3, 10)])
                _, A, _, _ = model.continuous(X.T, U.T, alpha, True)
                rho = max(np.abs(np.linalg.eigvals(A[k, 3:, 3:])).max() for k in range(10))
                want = next((M for M in range(model.min_substeps, model.max_substeps + 1)
                             if rho * model.Ts / M <= 2.5), model.max_substeps)
                got = model.stable_substeps(X, U, alpha)
                assert got == want, (backend, vx_top, rho)
                seen.add(got)
        assert min(seen) == model.min_substeps and max(seen) > 8 and len(seen) > 3


def test_diverged_guess_is_a_counted_failure_not_an_exception(track):
    """A finite but absurd measurement (v_x = 1e150) makes the cold-start rollout overflow; the
    solve reports a failure (the controller falls back) instead of raising from the substep
    choice, which takes the stiffness of the finite stages only."""
    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=10, solver="rti")
    X = np.tile(straight_state(track, vx=1.0), (10, 1))
    U = np.zeros((10, 2))
    finite_only = mpcc.model.stable_substeps(np.delete(X, 4, axis=0), np.delete(U, 4, axis=0), alpha)
    X[4] = np.nan
    assert mpcc.model.stable_substeps(X, U, alpha) == finite_only
    x0 = straight_state(track)
    x0[3] = 1e150
    with np.errstate(all="ignore"):
        sol, _ = mpcc.solve(x0, alpha)
    assert not sol.success and np.all(np.isfinite(sol.u))


def test_rti_tightening_narrows_the_band_by_exactly_its_width(track):
    """``rti.band_tightening`` t moves both edges of every stage's linearized band inwards by t (the
    bounds of the track constraint against those of the untightened program, about the same
    θ̄), the plan keeps the narrower band; refused for the NLP solvers and for bad widths."""
    t = 0.002
    plain, alpha = ground_truth_mpcc(track, TIRES, horizon=20, solver="rti")
    tight, _ = ground_truth_mpcc(track, TIRES, horizon=20, solver="rti", rti={"band_tightening": t})
    theta_bar = np.linspace(S0, S0 + 1.5, 21)
    assert tight.band_margin == pytest.approx(plain.band_margin + t)
    lins = [linearize_track(track, m.weights, m.band_margin, theta_bar) for m in (plain, tight)]
    (A0, lb0, ub0), (A1, lb1, ub1) = ((lin.A, lin.lb, lin.ub) for lin in lins)
    np.testing.assert_array_equal(A0, A1)
    np.testing.assert_allclose(ub1[:, 0], ub0[:, 0] - t, rtol=0, atol=1e-15)
    np.testing.assert_allclose(lb1[:, 1], lb0[:, 1] + t, rtol=0, atol=1e-15)
    assert tight.margin == plain.margin  # the nominal margin, by which violation is measured
    # a car 1 cm left of the centre line: every stage of the plan keeps w - margin - t
    x0 = straight_state(track, offset=0.01)
    sol, z = tight.solve(x0, alpha)
    assert sol.success, sol.status
    e_c, _ = track.errors(sol.X[1:, 0], sol.X[1:, 1], sol.theta[1:])
    wl, wr = track.half_widths(sol.theta[1:])
    assert np.all(e_c <= wl - tight.margin - t + 1e-4) and np.all(-e_c <= wr - tight.margin - t + 1e-4)
    with pytest.raises(ValueError, match="rti.band_tightening is for solver rti"):
        ground_truth_mpcc(track, TIRES, horizon=8, solver="snopt", rti={"band_tightening": t})
    for bad in (-0.001, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="band_tightening"):
            ground_truth_mpcc(track, TIRES, horizon=8, solver="rti", rti={"band_tightening": bad})
