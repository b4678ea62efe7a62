"""The plant's and the track's compiled twins (compiled/race_car.py, compiled/track.py, numba)
against their numpy originals: the same floats bit for bit, so a race does not depend on the
backend (``compiled.using``)."""

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("numba")

from metampc_drake import compiled  # noqa: E402
from metampc_drake.compiled import race_car as race_car_twin  # noqa: E402
from metampc_drake.compiled import track as track_twin  # noqa: E402
from metampc_drake.models import race_car as rc  # noqa: E402
from metampc_drake.models.race_car import PAPER_PARAMS  # noqa: E402
from metampc_drake.models.tires import PacejkaTire, TirePair  # noqa: E402
from metampc_drake.models.track import Track  # noqa: E402
from float_paths import assert_same_floats  # noqa: E402

DATA = Path(__file__).parent / "data"
TIRES = TirePair(PacejkaTire(3.1, 1.2, 0.31), PacejkaTire(3.3204, 1.0617, 0.2055))
CAR = np.array([PAPER_PARAMS.m, PAPER_PARAMS.Iz, PAPER_PARAMS.lf, PAPER_PARAMS.lr,
                PAPER_PARAMS.Cm1, PAPER_PARAMS.Cm2, PAPER_PARAMS.Cr0, PAPER_PARAMS.Cr2])


def _states(n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        # v_x from below zero (the slip clamp active) to racing speed; spins and full lock
        x = np.array([rng.normal(), rng.normal(), 3 * rng.normal(), rng.uniform(-0.5, 4.0),
                      0.5 * rng.normal(), 4 * rng.normal()])
        yield x, np.array([rng.uniform(-0.1, 1.0), rng.uniform(-0.4, 0.4)])


@pytest.mark.parametrize("vx_min,substeps", [(rc.VX_MIN, 4), (None, 1), (0.3, 3)])
def test_compiled_rk4_step_is_the_python_float_step_bit_for_bit(vx_min, substeps):
    k = race_car_twin
    tire = np.array([TIRES.front.B, TIRES.front.C, TIRES.front.D, TIRES.rear.B, TIRES.rear.C, TIRES.rear.D])
    lo = math.nan if vx_min is None else vx_min
    for x, u in _states(3000, substeps):
        python = rc._rk4_step_floats(x, u, 1 / 120, TIRES, PAPER_PARAMS, substeps, vx_min)
        compiled = k.rk4_step(x, u[0], u[1], tire, CAR, 1 / 120, substeps, lo)
        np.testing.assert_array_equal(compiled, python)


def test_rk4_step_takes_the_compiled_path_for_pacejka_tires_only(monkeypatch):
    """Pacejka tires: the kernel (its answer, counted); any other tire callable: Python."""
    k = race_car_twin
    calls = []
    real = k.rk4_step
    monkeypatch.setattr(k, "rk4_step", lambda *a: (calls.append(1), real(*a))[1])
    x, u = next(_states(1, 7))
    a = rc.rk4_step(x, u, 1 / 120, TIRES, PAPER_PARAMS, 4)
    assert calls == [1]
    other = TirePair(lambda s: TIRES.front(s), lambda s: TIRES.rear(s))
    b = rc.rk4_step(x, u, 1 / 120, other, PAPER_PARAMS, 4)
    assert calls == [1]
    np.testing.assert_array_equal(a, b)
    # a non-finite state keeps the Python path (and its behaviour: NaN through, math errors raised)
    x_nan = x.copy()
    x_nan[4] = np.nan
    np.testing.assert_array_equal(rc.rk4_step(x_nan, u, 1 / 120, TIRES, PAPER_PARAMS, 4),
                                  rc._rk4_step_floats(x_nan, u, 1 / 120, TIRES, PAPER_PARAMS, 4, rc.VX_MIN))
    x_inf = x.copy()
    x_inf[2] = np.inf
    with pytest.raises(ValueError):
        rc._rk4_step_floats(x_inf, u, 1 / 120, TIRES, PAPER_PARAMS, 4, rc.VX_MIN)
    with pytest.raises(ValueError):
        rc.rk4_step(x_inf, u, 1 / 120, TIRES, PAPER_PARAMS, 4)
    assert calls == [1]


@pytest.mark.parametrize("which", ["paper", "orca"])
def test_compiled_projection_is_the_python_float_projection_bit_for_bit(which):
    """Random points within and beyond the band, guesses off by up to 5 cm, across the
    start/finish line, several windows: (s, e_c, e_l) the same floats."""
    tr = Track.paper() if which == "paper" else Track.from_orca_json(DATA / "orca_track.json")
    L = tr.length
    rng = np.random.default_rng(3)
    s = np.concatenate([[0.0, 1e-9, L - 1e-9, L - 1e-3], rng.uniform(-0.5, L + 0.5, 3000)])
    P = tr.position(s) + rng.uniform(-0.3, 0.3, (s.size, 1)) * tr.normal(s)
    guesses = s + rng.uniform(-0.05, 0.05, s.size)
    k = track_twin
    for i in range(s.size):
        window = (0.05, 0.3, 1.0)[i % 3]
        python = tr._project_point(float(P[i, 0]), float(P[i, 1]), float(guesses[i]), window)
        compiled = k.project_point(float(P[i, 0]), float(P[i, 1]), float(guesses[i]), window, L, *tr._kernel_data)
        assert compiled == tuple(float(v) for v in python)
        public = tr.project(float(P[i, 0]), float(P[i, 1]), s_guess=float(guesses[i]), window=window)
        assert tuple(float(v) for v in public) == compiled


@pytest.mark.parametrize("which", ["paper", "orca"])
def test_compiled_track_frames_are_the_four_methods_bit_for_bit(which):
    """Track.frames (the MPCC's track linearization reads it at every stage) against position,
    tangent and the two half widths (scipy's spline, numpy's interp): the same floats at the
    knots, at and across the start/finish line, beyond one lap and at random points."""
    tr = Track.paper() if which == "paper" else Track.from_orca_json(DATA / "orca_track.json")
    L = tr.length
    s = np.concatenate([[0.0, 1e-9, L - 1e-9, L, -1e-9, 2 * L + 0.3], tr._knots,
                        np.random.default_rng(4).uniform(-1.0, 2 * L, 5000)])
    frames = tr.frames(s)
    assert frames[0].shape == (s.size, 2) and frames[2].shape == (s.size,)
    for got, want in zip(frames, (tr.position(s), tr.tangent(s), *tr.half_widths(s))):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("which", ["paper", "orca"])
def test_compiled_errors_of_one_point_are_the_vectorized_errors_bit_for_bit(which):
    """Track.errors of one point (the controller's re-projection test, every step) against the
    vectorized errors of the same points: the same floats at the knots, across the start/finish
    line, beyond one lap and at random points off the centre line."""
    tr = Track.paper() if which == "paper" else Track.from_orca_json(DATA / "orca_track.json")
    L = tr.length
    rng = np.random.default_rng(5)
    s = np.concatenate([[0.0, 1e-9, L - 1e-9, L, -1e-9, 2 * L + 0.3], tr._knots, rng.uniform(-1.0, 2 * L, 3000)])
    P = tr.position(s) + rng.uniform(-0.3, 0.3, (s.size, 2))
    theta = s + rng.uniform(-0.2, 0.2, s.size)
    want_c, want_l = tr.errors(P[:, 0], P[:, 1], theta)
    for i in range(s.size):
        e_c, e_l = tr.errors(float(P[i, 0]), float(P[i, 1]), float(theta[i]))
        assert isinstance(e_c, np.float64) and (e_c, e_l) == (want_c[i], want_l[i])


def test_compiled_tire_observation_is_the_python_one_bit_for_bit(monkeypatch):
    """The tire estimator's measurement (slips and forces at the step midpoint) takes the compiled
    twin for float states: the same floats (``float_paths``: to round-off where numpy's atan2 is not
    the C library's) and the same rejections (low v_x, slips beyond the bound, non-finite values) as
    the numpy path, on consecutive plant steps and on random pairs."""
    from metampc_drake.systems import tire_estimator as te
    observe = te.tire_observation(PAPER_PARAMS)

    def fast(*a):
        with compiled.using("numba"):
            return observe(*a)

    def slow(*a):
        with compiled.using("numpy"):
            return observe(*a)
    rng = np.random.default_rng(5)
    pairs = []
    for x, u in _states(3000, 7):
        x1 = rc._rk4_step_floats(x, u, 1 / 120, TIRES, PAPER_PARAMS, 4, rc.VX_MIN)
        pairs.append((x, u, x1))
        pairs.append((x, u, x + 0.05 * rng.normal(size=6)))
    x, u, x1 = pairs[0]
    for bad in (np.nan, np.inf):
        pairs += [(np.r_[x[:4], bad, x[5]], u, x1), (x, np.array([u[0], bad]), x1), (x, u, np.r_[x1[:5], bad])]
    pairs.append((x, np.array([0.5, np.pi / 2]), x1))  # cos δ = 6e-17: forces of 1e16, finite
    kinds = {"accepted": 0, "rejected": 0}
    for x, u, x1 in pairs:
        a, b = fast(x, u, x1), slow(x, u, x1)
        assert (a is None) == (b is None)
        if a is None:
            kinds["rejected"] += 1
            continue
        kinds["accepted"] += 1
        assert_same_floats(a[0], b[0])
        assert_same_floats(a[1], b[1])
        assert a[0].shape == b[0].shape == (2, 1) and a[1].shape == b[1].shape == (2,)
    assert kinds["accepted"] > 1000 and kinds["rejected"] > 1000


def test_the_plants_tire_output_is_the_python_one_bit_for_bit(monkeypatch):
    """The plant's ``tire`` output (slips, Pacejka forces, grip factor: ``slips_and_forces``) takes
    the compiled twin for Pacejka tires: the same floats as slip_angles and the tire curves
    (``float_paths``), across the v_x clamp."""
    from metampc_drake.systems import race_car as plant_module
    track = Track.paper()
    outputs = []
    for backend in ("numba", "numpy"):
        monkeypatch.setattr(compiled, "_backend", backend)
        plant = plant_module.RaceCarPlant(track, PAPER_PARAMS, tires=TIRES)
        context = plant.CreateDefaultContext()
        port = plant.GetOutputPort("tire")
        values = []
        for x, u in _states(2000, 11):
            context.SetDiscreteState(plant.state_index, x)
            plant.get_input_port(0).FixValue(context, u)
            values.append(port.Eval(context).copy())
        outputs.append(np.array(values))
    assert_same_floats(outputs[0], outputs[1])
    assert np.isfinite(outputs[0]).all() and (outputs[0][:, 2] != 0).any()


def test_the_plants_update_is_the_python_float_step_bit_for_bit(monkeypatch):
    """The plant's discrete update calls the compiled RK4 step with its tires packed once: the same
    floats as rk4_step's Python float path, across the v_x clamp and with the grip factor applied
    (on the numpy backend the plant takes the Python path throughout)."""
    from metampc_drake.models.tires import GripSchedule
    from metampc_drake.systems import race_car as plant_module
    track = Track.paper()
    updates = []
    for backend in ("numba", "numpy"):
        monkeypatch.setattr(compiled, "_backend", backend)
        plant = plant_module.RaceCarPlant(track, PAPER_PARAMS, tires=TIRES, grip=GripSchedule(0.64, 0.0, 0.5))
        context = plant.CreateDefaultContext()
        assert (plant._current_tires(context)[2] is None) == (backend == "numpy")
        values = []
        for x, u in _states(1000, 12):
            plant.set_state(context, x)
            plant.get_input_port(0).FixValue(context, u)
            values.append(plant.EvalUniquePeriodicDiscreteUpdate(context).get_vector(plant.state_index).CopyToVector())
        updates.append(np.array(values))
    assert updates[0].tobytes() == updates[1].tobytes()
    assert np.isfinite(updates[0]).all()
