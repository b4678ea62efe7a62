"""Race-car dynamics and tire models (metampc_drake.models.race_car / tires)."""

import math
import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from metampc_drake.models import race_car as rc
from metampc_drake.models import tires as ti
from metampc_drake.models.race_car import CarParams
from metampc_drake.models.tires import GripSchedule, PacejkaTire, TirePair

PAPER = CarParams.paper()
ORCA = CarParams.orca()
BASE = ti.base_tire_pair(PAPER)


def random_states(rng, n):
    """Plausible racing states/inputs (v_x in [0.5, 3] m/s)."""
    x = np.column_stack([
        rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-np.pi, np.pi, n),
        rng.uniform(0.5, 3.0, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-4.0, 4.0, n)])
    u = np.column_stack([rng.uniform(-0.1, 1.0, n), rng.uniform(-0.35, 0.35, n)])
    return x, u


# ------------------------------------------------------------------ parameters
def test_parameter_sets():
    assert (PAPER.m, PAPER.Iz, PAPER.lr, PAPER.lf) == (0.041, 2.78e-5, 0.033, 0.029)
    assert (PAPER.Cm1, PAPER.Cm2, PAPER.Cr0, PAPER.Cr2) == (0.2443, 0.0, 0.0358, 0.0019)
    assert (ORCA.m, ORCA.Iz, ORCA.lr, ORCA.lf) == (0.041, 2.78e-5, 0.033, 0.029)
    assert (ORCA.Cm1, ORCA.Cm2, ORCA.Cr0, ORCA.Cr2) == (0.287, 0.0545, 0.0518, 0.00035)
    t = TirePair.orca()
    assert (t.front.B, t.front.C, t.front.D) == (2.579, 1.2, 0.192)
    assert (t.rear.B, t.rear.C, t.rear.D) == (3.3852, 1.2691, 0.1737)


# ------------------------------------------------------------------ slips and tire forces
def test_slip_convention():
    vx, vy, om, delta = 2.0, 0.1, 1.5, 0.2
    x = np.array([0.0, 0.0, 0.0, vx, vy, om])
    s_f, s_r = rc.slip_angles(x, [0.5, delta], PAPER)
    assert s_f == pytest.approx(delta - math.atan((vy + om * 0.029) / vx), abs=1e-15)
    assert s_r == pytest.approx(-math.atan((vy - om * 0.033) / vx), abs=1e-15)
    # steering left from straight driving: positive front slip, force to the left, CCW yaw
    x0 = np.array([0.0, 0.0, 0.0, 2.0, 0.0, 0.0])
    s_f, s_r = rc.slip_angles(x0, [0.5, 0.1])
    assert s_f == pytest.approx(0.1) and s_r == 0.0
    dx = rc.continuous_dynamics(x0, [0.5, 0.1], BASE)
    assert dx[4] > 0 and dx[5] > 0
    # sliding to the left (v_y > 0) gives restoring (negative) forces on both axles
    F_f, F_r = rc.tire_forces([0, 0, 0, 2.0, 0.2, 0.0], [0.5, 0.0], BASE)
    assert F_f < 0 and F_r < 0


def test_zero_slip_zero_lateral_force():
    for pair in ti.all_task_tire_pairs() + [BASE, TirePair.orca()]:
        assert pair.front(0.0) == 0.0 and pair.rear(0.0) == 0.0
    # a cornering state whose slips vanish: v_y = ω l_r, δ = atan((v_y + ω l_f)/v_x)
    vx, om = 1.7, 2.5
    vy = om * PAPER.lr
    delta = math.atan2(vy + om * PAPER.lf, vx)
    x = np.array([0.3, 0.2, 0.4, vx, vy, om])
    s_f, s_r = rc.slip_angles(x, [0.3, delta])
    assert abs(s_f) < 1e-15 and abs(s_r) < 1e-15
    F_f, F_r = rc.tire_forces(x, [0.3, delta], BASE)
    assert abs(F_f) < 1e-14 and abs(F_r) < 1e-14


def test_mirror_symmetry():
    rng = np.random.default_rng(1)
    x, u = random_states(rng, 50)
    M = np.array([1, -1, -1, 1, -1, -1.0])
    for pair, params in ((BASE, PAPER), (TirePair.orca(), ORCA)):
        for xi, ui in zip(x, u):
            f = rc.continuous_dynamics(xi, ui, pair, params)
            fm = rc.continuous_dynamics(M * xi, ui * np.array([1, -1.0]), pair, params)
            np.testing.assert_allclose(fm, M * f, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("params", [PAPER, ORCA], ids=["paper", "orca"])
def test_straight_line_acceleration_is_drivetrain(params):
    rng = np.random.default_rng(2)
    for _ in range(20):
        v, T, psi = rng.uniform(0.1, 3.5), rng.uniform(-0.1, 1.0), rng.uniform(-3, 3)
        x = np.array([0.1, -0.2, psi, v, 0.0, 0.0])
        f = rc.continuous_dynamics(x, [T, 0.0], BASE, params)
        if params is PAPER:  # F_x = C_m T - C_r - C_d v^2
            Fx = 0.2443 * T - 0.0358 - 0.0019 * v ** 2
        else:  # F_x = (Cm1 - Cm2 v) T - Cr0 - Cr2 v^2
            Fx = (0.287 - 0.0545 * v) * T - 0.0518 - 0.00035 * v ** 2
        np.testing.assert_allclose(f[3], Fx / 0.041, rtol=1e-14, atol=1e-15)
        assert f[4] == 0.0 and f[5] == 0.0 and f[2] == 0.0
        np.testing.assert_allclose(f[:2], [v * math.cos(psi), v * math.sin(psi)], rtol=1e-15)


def test_pluggable_tire_callables():
    """Any (front, rear) callables slip -> force are used as the tire forces."""
    kf, kr = 0.9, 0.7
    x = np.array([0, 0, 0, 1.5, 0.05, 1.0])
    u = np.array([0.3, 0.1])
    f = rc.continuous_dynamics(x, u, (lambda s: kf * s, lambda s: kr * s))
    s_f = 0.1 - math.atan2(0.05 + 1.0 * 0.029, 1.5)
    s_r = -math.atan2(0.05 - 1.0 * 0.033, 1.5)
    Ff, Fr = kf * s_f, kr * s_r
    assert f[4] == pytest.approx((Fr + Ff * math.cos(0.1) - 0.041 * 1.5 * 1.0) / 0.041, rel=1e-13)
    assert f[5] == pytest.approx((Ff * 0.029 * math.cos(0.1) - Fr * 0.033) / 2.78e-5, rel=1e-13)


def test_batched_evaluation_matches_loop():
    rng = np.random.default_rng(3)
    x, u = random_states(rng, 30)
    fb = rc.continuous_dynamics(x.T, u.T, BASE)
    assert fb.shape == (6, 30)
    for k in range(30):
        np.testing.assert_allclose(fb[:, k], rc.continuous_dynamics(x[k], u[k], BASE), rtol=1e-14)


def test_low_speed_handling():
    u = np.array([0.2, 0.1])
    for vx in (0.0, -0.3, 1e-9):
        x = np.array([0, 0, 0, vx, 0.02, 0.5])
        f = rc.continuous_dynamics(x, u, BASE)
        assert np.all(np.isfinite(f))
        s_f, s_r = rc.slip_angles(x, u)
        assert s_f == pytest.approx(0.1 - math.atan2(0.02 + 0.5 * 0.029, rc.VX_MIN), abs=1e-15)
        assert s_r == pytest.approx(-math.atan2(0.02 - 0.5 * 0.033, rc.VX_MIN), abs=1e-15)
    # above the threshold the clamp changes nothing
    x = np.array([0, 0, 0, 1.2, 0.02, 0.5])
    np.testing.assert_array_equal(rc.continuous_dynamics(x, u, BASE),
                                  rc.continuous_dynamics(x, u, BASE, vx_min=None))


# ------------------------------------------------------------------ integration
def _reference(x0, u, tf, pair):
    sol = solve_ivp(lambda t, z: rc.continuous_dynamics(z, u, pair), (0.0, tf), x0,
                    method="DOP853", rtol=1e-13, atol=1e-13)
    return sol.y[:, -1]


def test_rk4_against_fine_reference_and_order():
    x0 = np.array([0.2, -0.1, 0.3, 1.8, 0.05, 1.5])
    u = np.array([0.6, 0.25])
    tf = 0.1
    ref = _reference(x0, u, tf, BASE)
    ns = [4, 8, 16, 32]
    errs = [np.max(np.abs(rc.rk4_step(x0, u, tf, BASE, n_substeps=n) - ref)) for n in ns]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.6) & (orders < 4.4)), (errs, orders)
    # one 120 Hz model step is accurate
    dt = 1.0 / 120.0
    e = np.max(np.abs(rc.rk4_step(x0, u, dt, BASE) - _reference(x0, u, dt, BASE)))
    assert e < 5e-6


def test_one_state_float_step_equals_the_array_code():
    """rk4_step of one float state (the plant's call, a plain-float fast path) equals the same
    step done by the generic array code on a (6, 1) batch, to round-off, also at low speed,
    without the clamp, with a tuple of tire callables and with several substeps."""
    rng = np.random.default_rng(8)
    x, u = random_states(rng, 200)
    x[:20, 3] = rng.uniform(-0.2, 0.05, 20)  # below the slip clamp
    pair = (BASE.front, BASE.rear.scaled(0.7))
    for k in range(200):
        for tires, n, vx_min in ((BASE, 4, rc.VX_MIN), (pair, 1, rc.VX_MIN), (BASE, 3, None)):
            if vx_min is None and x[k, 3] <= 0.0:
                continue
            fast = rc.rk4_step(x[k], u[k], 1.0 / 120.0, tires, PAPER, n, vx_min)
            ref = rc.rk4_step(x[k][:, None], u[k][:, None], 1.0 / 120.0, tires, PAPER, n, vx_min)[:, 0]
            assert fast.shape == (6,) and fast.dtype == np.float64
            np.testing.assert_allclose(fast, ref, rtol=1e-13, atol=1e-15)


def test_bicycle_jacobian_matches_autodiff_and_force_sensitivities():
    """bicycle_dynamics is continuous_dynamics (the same values, to the bit); its Jacobian equals
    AutoDiffXd through continuous_dynamics (also below the slip clamp, where the clamp's
    derivative is 0), and ∂f/∂(F_f, F_r) the finite differences of the forces it is given."""
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
    rng = np.random.default_rng(11)
    x, u = random_states(rng, 30)
    x[:5, 3] = rng.uniform(-0.2, 0.04, 5)  # below the clamp
    pair = TirePair(BASE.front, BASE.rear.scaled(0.8))

    def lateral(s_f, s_r):
        return pair.front(s_f), pair.rear(s_r), pair.front.derivative(s_f), pair.rear.derivative(s_r)

    f, A, B, D = rc.bicycle_dynamics(x.T, u.T, lateral, ORCA, rc.VX_MIN, jacobian=True)
    np.testing.assert_array_equal(f, rc.continuous_dynamics(x.T, u.T, pair, ORCA))
    for k in range(len(x)):
        z = InitializeAutoDiff(np.r_[x[k], u[k]])
        ad = rc.continuous_dynamics(z[:6, 0], z[6:, 0], pair, ORCA)
        np.testing.assert_allclose(f[:, k], ExtractValue(ad).ravel(), rtol=1e-14, atol=1e-14)
        J = ExtractGradient(ad)
        np.testing.assert_allclose(A[k], J[:, :6], rtol=1e-11, atol=1e-10)
        np.testing.assert_allclose(B[k], J[:, 6:], rtol=1e-11, atol=1e-10)
    h = 1e-6
    for j in range(2):
        def shifted(s_f, s_r, j=j):
            F = [pair.front(s_f), pair.rear(s_r)]
            F[j] = F[j] + h
            return F[0], F[1]
        fd = (rc.bicycle_dynamics(x.T, u.T, shifted, ORCA) - f) / h
        np.testing.assert_allclose(D[:, :, j], fd.T, rtol=1e-6, atol=1e-6)


# ------------------------------------------------------------------ lateral inversion
def test_lateral_inversion_exact():
    rng = np.random.default_rng(4)
    x, u = random_states(rng, 40)
    for pair, params in ((BASE, PAPER), (TirePair.orca(), ORCA), (ti.task_tire_pair(6), PAPER)):
        for xi, ui in zip(x, u):
            f = rc.continuous_dynamics(xi, ui, pair, params)
            Ff, Fr = rc.lateral_forces_from_derivatives(xi, ui, f[4], f[5], params)
            Ff0, Fr0 = rc.tire_forces(xi, ui, pair, params)
            assert Ff == pytest.approx(Ff0, rel=1e-10, abs=1e-13)
            assert Fr == pytest.approx(Fr0, rel=1e-10, abs=1e-13)


def test_lateral_forces_from_consecutive_states_second_order():
    x0 = np.array([0.0, 0.0, 0.2, 1.6, 0.04, 1.2])
    u = np.array([0.5, 0.2])
    errs = []
    for dt in (4e-3, 2e-3, 1e-3):
        x1 = rc.rk4_step(x0, u, dt, BASE, n_substeps=4)
        Ff, Fr = rc.lateral_forces_from_states(x0, x1, u, dt)
        Ff0, Fr0 = rc.tire_forces(0.5 * (x0 + x1), u, BASE)
        errs.append(max(abs(Ff - Ff0), abs(Fr - Fr0)))
    assert errs[0] < 3e-3 * BASE.front.D  # 250 Hz estimator: ~0.1% of the peak force
    r = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(r > 1.7), (errs, r)


# ------------------------------------------------------------------ Drake scalar types
def test_autodiff_matches_finite_differences():
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
    rng = np.random.default_rng(5)
    x, u = random_states(rng, 5)
    for xi, ui in zip(x, u):
        z = np.concatenate([xi, ui])
        za = InitializeAutoDiff(z).ravel()
        fa = rc.continuous_dynamics(za[:6], za[6:], BASE)
        np.testing.assert_allclose(ExtractValue(fa).ravel(),
                                   rc.continuous_dynamics(xi, ui, BASE), rtol=1e-14)
        J = ExtractGradient(fa)
        h = 1e-6
        Jfd = np.column_stack([
            (rc.continuous_dynamics((z + h * e)[:6], (z + h * e)[6:], BASE)
             - rc.continuous_dynamics((z - h * e)[:6], (z - h * e)[6:], BASE)) / (2 * h)
            for e in np.eye(8)])
        np.testing.assert_allclose(J, Jfd, rtol=1e-6, atol=1e-5)
        # RK4 propagates AutoDiffXd too
        xa = rc.rk4_step(za[:6], za[6:], 1 / 120, BASE, n_substeps=2)
        np.testing.assert_allclose(ExtractValue(xa).ravel(),
                                   rc.rk4_step(xi, ui, 1 / 120, BASE, n_substeps=2), rtol=1e-14)


def test_symbolic_expression_evaluates_to_float_result():
    from pydrake.symbolic import Expression, MakeVectorVariable
    xs, us = MakeVectorVariable(6, "x"), MakeVectorVariable(2, "u")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no spurious numpy FP warnings on object arrays
        fe = rc.continuous_dynamics(xs, us, BASE)
    assert all(isinstance(e, Expression) for e in fe)
    s_f, s_r = rc.slip_angles(xs, us)
    rng = np.random.default_rng(6)
    x, u = random_states(rng, 5)
    for xi, ui in zip(x, u):
        env = dict(zip(list(xs) + list(us), np.concatenate([xi, ui])))
        val = np.array([e.Evaluate(env) for e in fe])
        np.testing.assert_allclose(val, rc.continuous_dynamics(xi, ui, BASE), rtol=1e-13,
                                   atol=1e-12)
        sf, sr = rc.slip_angles(xi, ui)
        assert s_f.Evaluate(env) == pytest.approx(sf, abs=1e-15)
        assert s_r.Evaluate(env) == pytest.approx(sr, abs=1e-15)
    # the symbolic Jacobian (what an MPCC constraint uses) matches AutoDiff
    from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff
    xi, ui = x[0], u[0]
    env = dict(zip(list(xs) + list(us), np.concatenate([xi, ui])))
    Js = np.array([[d.Evaluate(env) for d in e.Jacobian(np.concatenate([xs, us]))] for e in fe])
    za = InitializeAutoDiff(np.concatenate([xi, ui])).ravel()
    Ja = ExtractGradient(rc.continuous_dynamics(za[:6], za[6:], BASE))
    np.testing.assert_allclose(Js, Ja, rtol=1e-12, atol=1e-10)
    # mixed: numeric state, symbolic input
    fm = rc.continuous_dynamics(x[1], us, BASE)
    env_u = dict(zip(list(us), u[1]))
    np.testing.assert_allclose([e.Evaluate(env_u) if isinstance(e, Expression) else e
                                for e in fm], rc.continuous_dynamics(x[1], u[1], BASE),
                               rtol=1e-13, atol=1e-12)


def test_tire_on_drake_types():
    from pydrake.autodiffutils import AutoDiffXd
    from pydrake.symbolic import Variable
    tire = BASE.rear
    a = tire(np.array([AutoDiffXd(0.1, [1.0])], dtype=object))[0]
    assert a.value() == pytest.approx(tire(0.1), rel=1e-15)
    assert a.derivatives()[0] == pytest.approx(tire.derivative(0.1), rel=1e-13)
    v = Variable("s")
    e = tire(np.array([v + 0.0], dtype=object))[0]
    assert e.Evaluate({v: 0.07}) == pytest.approx(tire(0.07), rel=1e-15)


def test_quiet_on_objects_learns_plain_types_but_never_drake_scalars():
    """The decorator's per-type shortcut: the parameter and tire objects it has seen are
    remembered as plain, Drake scalars and containers are not, and a Drake-scalar call after
    float calls still runs quietly (no FP warning raised as an error)."""
    from pydrake.autodiffutils import AutoDiffXd
    tire = BASE.rear
    tire(0.1)
    rc.continuous_dynamics(np.zeros(6) + [0, 0, 0, 1.0, 0, 0], np.zeros(2), BASE)
    assert PacejkaTire in rc._PLAIN_TYPES and TirePair in rc._PLAIN_TYPES
    x = np.array([AutoDiffXd(v, np.eye(6)[i]) for i, v in enumerate([0, 0, 0, 1.0, 0, 0])], dtype=object)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        f = rc.continuous_dynamics(x, np.zeros(2), BASE)
    assert f[0].value() == pytest.approx(1.0)
    assert not rc._PLAIN_TYPES & {AutoDiffXd, np.ndarray, list, tuple, float}


# ------------------------------------------------------------------ tires
def test_pacejka_formula_and_peak():
    t = PacejkaTire(3.3204, 1.0617, 0.2055)
    for s in (-0.4, -0.05, 0.0, 0.1, 0.3):
        assert t(s) == pytest.approx(0.2055 * math.sin(1.0617 * math.atan(3.3204 * s)), abs=1e-16)
        h = 1e-7
        assert t.derivative(s) == pytest.approx((t(s + h) - t(s - h)) / (2 * h), rel=1e-6)
    assert t(t.peak_slip) == pytest.approx(0.2055, rel=1e-12)
    s = np.linspace(-1, 1, 11)
    np.testing.assert_allclose(t(-s), -t(s))  # odd


def test_paper_tasks_loaded():
    rears = ti.rear_task_tires()
    assert len(rears) == 7
    assert rears[0] == PacejkaTire(3.6524, 1.0617, 0.3493)
    assert rears[6] == PacejkaTire(4.3165, 1.5926, 0.3083)
    assert ti.base_rear_tire() == PacejkaTire(3.3204, 1.0617, 0.2055)


def test_front_tire_rule():
    for i, rear in enumerate(ti.rear_task_tires()):
        pair = ti.task_tire_pair(i)
        assert pair.rear == rear
        assert (pair.front.B, pair.front.C) == (rear.B, rear.C)
        # static axle load: front carries m g l_r / (l_f + l_r), rear m g l_f / (l_f + l_r)
        assert pair.front.D == pytest.approx(rear.D * 0.033 / 0.029, rel=1e-15)
    front, rear = BASE  # TirePair unpacks
    assert front.D / rear.D == pytest.approx(0.033 / 0.029)


def test_grip_schedule():
    g = GripSchedule.paper()
    assert (g.factor, g.start, g.end) == (0.64, 0.5, 1.0)
    p = np.array([0.0, 0.25, 0.4999, 0.5, 0.75, 0.9999, 1.0, 1.5, 2.2, -0.25])
    np.testing.assert_array_equal(g.factor_at_fraction(p),
                                  [1, 1, 1, 0.64, 0.64, 0.64, 1, 0.64, 1, 0.64])
    L = 11.5
    assert g.factor_at(0.3 * L, L) == 1.0
    assert g.factor_at(0.6 * L, L) == 0.64
    assert g.factor_at(L + 0.6 * L, L) == 0.64  # next lap
    wrap = GripSchedule(0.5, 0.9, 0.1)
    np.testing.assert_array_equal(wrap.factor_at_fraction([0.05, 0.5, 0.95]), [0.5, 1, 0.5])
    assert GripSchedule.none().factor_at_fraction(0.7) == 1.0
    t = g.tires_at(BASE, 0.75 * L, L)
    assert t.front.D == pytest.approx(0.64 * BASE.front.D)
    assert t.rear.D == pytest.approx(0.64 * BASE.rear.D)
    assert (t.rear.B, t.rear.C) == (BASE.rear.B, BASE.rear.C)
    assert g.tires_at(BASE, 0.25 * L, L) == BASE
    with pytest.raises(ValueError):
        GripSchedule(0.64, 0.5, 1.5)
    with pytest.raises(ValueError):
        GripSchedule(0.0, 0.5, 1.0)
