"""RaceCarPlant (metampc_drake.systems.race_car): ports, parameters, update, tires, progress."""

import math

import numpy as np
import pytest
from pydrake.common import RandomDistribution, RandomGenerator
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput, RandomSource
from scipy.integrate import solve_ivp

from metampc_drake.models import race_car as rc
from metampc_drake.models import tires as ti
from metampc_drake.models.race_car import CarParams
from metampc_drake.models.tires import GripSchedule, TirePair
from metampc_drake.models.track import Track
from metampc_drake.systems.race_car import NOISE_STD_120HZ, RaceCarPlant

PAPER = CarParams.paper()
DT = 1.0 / 120.0


@pytest.fixture(scope="module")
def track():
    return Track.paper()


@pytest.fixture(scope="module")
def plant(track):
    return RaceCarPlant(track)


def pacejka(B, C, D, s):
    """Independent Pacejka curve."""
    return D * math.sin(C * math.atan(B * s))


def slips(x, u, p=PAPER):
    """Independent slip angles (Liniger's convention, v_x > 0.05)."""
    vx, vy, om = x[3], x[4], x[5]
    return (u[1] - math.atan2(vy + om * p.lf, vx), -math.atan2(vy - om * p.lr, vx))


def cornering_state(plant, s):
    """A car at arc length s, slightly off the centre line, sliding and yawing."""
    x = plant.pose_on_track(s, v_x=1.8, e_contour=0.03)
    x[2] += 0.05
    x[4], x[5] = 0.12, 2.5
    return x


# ------------------------------------------------------------------ ports and parameters
def test_ports_parameters_and_defaults(plant, track):
    assert plant.num_input_ports() == 2 and plant.num_output_ports() == 3
    assert plant.get_input_port(0).get_name() == "u"
    assert plant.GetInputPort("u").size() == 2
    assert plant.GetInputPort("process_noise").size() == 3
    assert plant.GetOutputPort("state").size() == 6
    assert plant.GetOutputPort("tire").size() == 5
    assert plant.GetOutputPort("progress").size() == 2
    # feedthrough: only u -> tire
    u, w = plant.GetInputPort("u").get_index(), plant.GetInputPort("process_noise").get_index()
    tire = plant.GetOutputPort("tire").get_index()
    assert plant.HasDirectFeedthrough(u, tire)
    assert not plant.HasDirectFeedthrough(w, tire)
    for name in ("state", "progress"):
        o = plant.GetOutputPort(name).get_index()
        assert not plant.HasDirectFeedthrough(u, o) and not plant.HasDirectFeedthrough(w, o)

    ev = plant.GetUniquePeriodicDiscreteUpdateAttribute()
    assert ev.period_sec() == pytest.approx(DT) and ev.offset_sec() == 0.0

    ctx = plant.CreateDefaultContext()
    assert ctx.num_numeric_parameter_groups() == 3
    assert ctx.num_discrete_state_groups() == 2
    base = ti.base_tire_pair(PAPER)
    np.testing.assert_array_equal(
        ctx.get_numeric_parameter(plant.tire_index).get_value(),
        [base.front.B, base.front.C, base.front.D, base.rear.B, base.rear.C, base.rear.D])
    np.testing.assert_array_equal(ctx.get_numeric_parameter(plant.grip_index).get_value(),
                                  [1.0, 0.0, 0.0])
    np.testing.assert_allclose(plant.get_noise_std(ctx), NOISE_STD_120HZ, rtol=1e-15)

    # default start: on the centre line at s = 0, along the track, creeping forward
    x = plant.GetOutputPort("state").Eval(ctx)
    np.testing.assert_allclose(x[:2], track.position(0.0), atol=1e-12)
    assert x[2] == pytest.approx(float(track.heading(0.0)), abs=1e-12)
    np.testing.assert_array_equal(x[3:], [rc.VX_MIN, 0.0, 0.0])
    np.testing.assert_array_equal(plant.GetOutputPort("progress").Eval(ctx), [0.0, 0.0])

    # helpers round-trip through the context parameters
    task = ti.task_tire_pair(4, PAPER)
    plant.set_tires(ctx, task)
    assert plant.get_tires(ctx) == task
    plant.set_grip(ctx, GripSchedule.paper())
    assert plant.get_grip(ctx) == GripSchedule.paper()
    plant.set_noise_std(ctx, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(plant.get_noise_std(ctx), [0.1, 0.2, 0.3])
    # ... and leave the defaults of other contexts alone
    ctx2 = plant.CreateDefaultContext()
    assert plant.get_tires(ctx2) == base and plant.get_grip(ctx2) == GripSchedule.none()


def test_configurable_period_substeps_and_x0(track):
    x0 = [0.5, -1.04, 0.02, 1.0, 0.01, 0.1]
    p = RaceCarPlant(track, params=CarParams.orca(), tires=TirePair.orca(), time_step=0.01,
                     offset=0.002, n_substeps=2, x0=x0)
    ev = p.GetUniquePeriodicDiscreteUpdateAttribute()
    assert ev.period_sec() == 0.01 and ev.offset_sec() == 0.002
    ctx = p.CreateDefaultContext()
    np.testing.assert_array_equal(p.get_state(ctx), x0)
    s, _, _ = track.project(0.5, -1.04)
    np.testing.assert_allclose(p.get_progress(ctx), [s, s], atol=1e-12)
    # default noise keeps the same diffusion: sigma scales with sqrt(time_step)
    np.testing.assert_allclose(p.get_noise_std(ctx),
                               np.array(NOISE_STD_120HZ) * math.sqrt(1.2), rtol=1e-14)
    u = np.array([0.4, -0.05])
    p.GetInputPort("u").FixValue(ctx, u)
    got = p.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(p.state_index).get_value()
    want = rc.rk4_step(np.array(x0), u, 0.01, TirePair.orca(), CarParams.orca(), n_substeps=2)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


# ------------------------------------------------------------------ one discrete update
def test_update_equals_rk4_plus_scaled_noise(plant, track):
    ctx = plant.CreateDefaultContext()
    task = ti.task_tire_pair(2, PAPER)
    plant.set_tires(ctx, task)
    x = cornering_state(plant, 2.0)
    plant.set_state(ctx, x)
    u = np.array([0.6, 0.15])
    w = np.array([0.7, -1.3, 2.1])
    plant.GetInputPort("u").FixValue(ctx, u)
    plant.GetInputPort("process_noise").FixValue(ctx, w)
    upd = plant.EvalUniquePeriodicDiscreteUpdate(ctx)
    got = upd.get_vector(plant.state_index).get_value()
    want = rc.rk4_step(x, u, DT, task, PAPER, n_substeps=4)
    want[3:] += np.array(NOISE_STD_120HZ) * w
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    assert not np.allclose(got[:3], x[:3])  # it moved
    # progress follows the new position (global projection as the independent truth)
    s_new, _, _ = track.project(got[0], got[1])
    s_old = plant.get_progress(ctx)[0]
    np.testing.assert_allclose(upd.get_vector(plant.progress_index).get_value(),
                               [s_new, s_old + (s_new - s_old)], atol=1e-9)
    assert s_new > s_old


def test_unconnected_noise_is_noise_free(plant, track):
    ctx = plant.CreateDefaultContext()
    x = cornering_state(plant, 2.0)
    plant.set_state(ctx, x)
    u = np.array([0.6, 0.15])
    plant.GetInputPort("u").FixValue(ctx, u)
    got = plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(plant.state_index).get_value()
    want = rc.rk4_step(x, u, DT, ti.base_tire_pair(PAPER), PAPER, n_substeps=4)
    np.testing.assert_array_equal(got, want)
    # a zero noise sample gives the same, a non-zero one does not
    plant.GetInputPort("process_noise").FixValue(ctx, np.zeros(3))
    np.testing.assert_array_equal(
        plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(plant.state_index).get_value(),
        want)
    plant.GetInputPort("process_noise").FixValue(ctx, np.ones(3))
    assert not np.allclose(
        plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(plant.state_index).get_value(),
        want)


# ------------------------------------------------------------------ tire output and grip
def test_tire_output_independent_pacejka(plant, track):
    ctx = plant.CreateDefaultContext()
    task = ti.task_tire_pair(6, PAPER)
    plant.set_tires(ctx, task)
    x = cornering_state(plant, 2.0)
    plant.set_state(ctx, x)
    u = [0.5, 0.2]
    plant.GetInputPort("u").FixValue(ctx, u)
    s_f, s_r = slips(x, u)
    Bf, Cf, Df = task.rear.B, task.rear.C, task.rear.D * PAPER.lr / PAPER.lf
    want = [s_f, s_r, pacejka(Bf, Cf, Df, s_f),
            pacejka(task.rear.B, task.rear.C, task.rear.D, s_r), 1.0]
    got = plant.GetOutputPort("tire").Eval(ctx)
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)
    assert abs(s_f) > 0.05 and abs(s_r) > 0.01  # a non-trivial operating point
    # the cached output follows parameter and input changes
    plant.set_grip(ctx, GripSchedule(0.5, 0.0, 1.0))
    np.testing.assert_allclose(plant.GetOutputPort("tire").Eval(ctx),
                               np.array(want) * [1, 1, 0.5, 0.5, 0.5], rtol=1e-13)
    plant.GetInputPort("u").FixValue(ctx, [0.5, -0.1])
    assert plant.GetOutputPort("tire").Eval(ctx)[0] == pytest.approx(slips(x, [0, -0.1])[0])


@pytest.mark.parametrize("fraction, active", [(0.25, False), (0.75, True), (0.501, True),
                                              (0.499, False)])
def test_grip_schedule_scales_D(plant, track, fraction, active):
    ctx = plant.CreateDefaultContext()
    task = ti.task_tire_pair(0, PAPER)
    plant.set_tires(ctx, task)
    plant.set_grip(ctx, GripSchedule.paper())
    x = cornering_state(plant, fraction * track.length)
    plant.set_state(ctx, x)
    u = np.array([0.5, 0.1])
    plant.GetInputPort("u").FixValue(ctx, u)
    g = 0.64 if active else 1.0
    s_f, s_r = slips(x, u)
    Df = task.rear.D * PAPER.lr / PAPER.lf
    got = plant.GetOutputPort("tire").Eval(ctx)
    np.testing.assert_allclose(
        got, [s_f, s_r, g * pacejka(task.rear.B, task.rear.C, Df, s_f),
              g * pacejka(task.rear.B, task.rear.C, task.rear.D, s_r), g],
        rtol=1e-13, atol=1e-15)
    # the dynamics use the same scaled tires
    upd = plant.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector(plant.state_index).get_value()
    want = rc.rk4_step(x, u, DT, task.scaled(g), PAPER, n_substeps=4)
    np.testing.assert_allclose(upd, want, rtol=0, atol=1e-14)


# ------------------------------------------------------------------ progress and laps
def test_cumulative_progress_across_the_wrap(plant, track):
    L = track.length
    ctx = plant.CreateDefaultContext()
    sim = Simulator(plant, ctx)
    plant.GetInputPort("u").FixValue(ctx, [0.3, 0.0])
    plant.set_state(ctx, plant.pose_on_track(L - 0.05, v_x=2.0), laps=2)
    s0, c0 = plant.get_progress(ctx)
    assert s0 == pytest.approx(L - 0.05, abs=1e-9) and c0 == pytest.approx(3 * L - 0.05)
    cum = [c0]
    for k in range(1, 9):
        sim.AdvanceTo(k * DT)
        s, c = plant.get_progress(ctx)
        x = plant.get_state(ctx)
        s_true, _, _ = track.project(x[0], x[1])
        assert s == pytest.approx(float(s_true), abs=1e-9)
        assert c - s == pytest.approx(round((c - s) / L) * L, abs=1e-9)  # c ≡ s (mod L)
        cum.append(c)
    assert np.all(np.diff(cum) > 0.01)  # ~ 2 m/s * DT per step, no jump at the wrap
    assert s < 0.2 and cum[-1] > 3 * L  # wrapped: the third lap is done
    assert math.floor(cum[-1] / L) == 3
    # cumulative progress = distance driven (straight through the start line)
    assert cum[-1] - c0 == pytest.approx(np.hypot(*(x[:2] - plant.pose_on_track(L - 0.05)[:2])),
                                         abs=2e-4)


# ------------------------------------------------------------------ simulator, straight line
def test_straight_line_speed_matches_drivetrain_ode(track):
    plant = RaceCarPlant(track, tires=ti.task_tire_pair(3, PAPER), grip=GripSchedule.paper())
    T = 0.3
    builder = DiagramBuilder()
    builder.AddSystem(plant)
    src = builder.AddSystem(ConstantVectorSource([T, 0.0]))
    builder.Connect(src.get_output_port(), plant.GetInputPort("u"))
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    pctx = plant.GetMyContextFromRoot(ctx)
    x0 = plant.get_state(pctx)

    def f(t, z):  # z = [distance, v_x]
        v = z[1]
        return [v, (PAPER.Cm1 * T - PAPER.Cr0 - PAPER.Cr2 * v * v) / PAPER.m]

    times = [0.25, 0.5, 1.0]
    ref = solve_ivp(f, (0.0, 1.0), [0.0, rc.VX_MIN], t_eval=times, method="DOP853",
                    rtol=1e-12, atol=1e-14)
    for t, d_ref, v_ref in zip(times, ref.y[0], ref.y[1]):
        sim.AdvanceTo(t)
        x = plant.get_state(pctx)
        assert x[3] == pytest.approx(v_ref, abs=1e-9)
        assert np.hypot(*(x[:2] - x0[:2])) == pytest.approx(d_ref, abs=1e-9)
        np.testing.assert_array_equal(x[4:], [0.0, 0.0])  # no lateral motion at all
        assert x[2] == x0[2]
        _, c = plant.get_progress(pctx)
        assert c == pytest.approx(d_ref, abs=2e-3)  # along the (nearly straight) centre line
    assert x[3] > 0.9 and 0.4 < d_ref < 0.9  # forward, still on the start straight


def test_random_source_noise_in_a_diagram(track):
    """Fed by RandomSource the noise is reproducible per seed and of the declared size."""
    def run(seed):
        plant = RaceCarPlant(track)
        builder = DiagramBuilder()
        builder.AddSystem(plant)
        src = builder.AddSystem(ConstantVectorSource([0.5, 0.0]))
        noise = builder.AddSystem(RandomSource(RandomDistribution.kGaussian, 3, DT))
        builder.Connect(src.get_output_port(), plant.GetInputPort("u"))
        builder.Connect(noise.get_output_port(), plant.GetInputPort("process_noise"))
        log = LogVectorOutput(plant.GetOutputPort("state"), builder, DT)
        diagram = builder.Build()
        sim = Simulator(diagram)
        ctx = sim.get_mutable_context()
        diagram.SetRandomContext(ctx, RandomGenerator(seed))
        sim.AdvanceTo(0.5)
        return log.FindLog(ctx).data()

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.abs(a[4]).max() > 1e-4  # noise reached v_y ...
    assert np.abs(a[4]).max() < 0.1 and np.abs(a[5]).max() < 1.0  # ... and is small
