"""The MPCC's soft slip-angle bound |s_f,k|, |s_r,k| ≤ slip_max (``MpccBounds.slip_max``): its
gradients against Drake's AutoDiffXd, plans of the NLP and of the RTI within it, its rows in the
deviation form; and the mirrored tire data."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff

from metampc_drake.control.mpcc import ground_truth_mpcc
from metampc_drake.experiments.tires import mirrored
from metampc_drake.models import race_car as rc
from metampc_drake.models import tires as tr
from metampc_drake.models.track import Track

TIRES = tr.base_tire_pair()


@pytest.fixture(scope="module")
def track():
    return Track.paper()


def _random_stages(n, seed=0):
    rng = np.random.default_rng(seed)
    X = np.column_stack([rng.normal(size=(n, 3)), rng.uniform(-0.2, 3.0, n), rng.normal(0, 0.5, n),
                         rng.normal(0, 3.0, n)])
    U = np.column_stack([rng.uniform(0, 1, n), rng.uniform(-0.35, 0.35, n)])
    return X, U


def test_slip_angle_gradients_are_those_of_autodiff():
    """``slip_angle_jacobians``: the values of ``slip_angles`` and their gradient as Drake's
    AutoDiffXd propagates it through ``slip_angles`` (both sides of the v_x clamp)."""
    X, U = _random_stages(40)
    sf, sr, Jf, Jr = rc.slip_angle_jacobians(X.T, U.T)
    ref_f, ref_r = rc.slip_angles(X.T, U.T)
    np.testing.assert_array_equal(sf, ref_f)
    np.testing.assert_array_equal(sr, ref_r)
    for k in range(len(X)):
        v = InitializeAutoDiff(np.concatenate([X[k], U[k]]))[:, 0]
        af, ar = rc.slip_angles(v[:6], v[6:])
        for a, J in ((af, Jf), (ar, Jr)):
            assert isinstance(a, AutoDiffXd)
            np.testing.assert_allclose(ExtractGradient(np.array([a]))[0], J[k], rtol=1e-12, atol=1e-12)
            assert ExtractValue(np.array([a]))[0, 0] == pytest.approx((sf if J is Jf else sr)[k], abs=1e-15)


def test_slip_jacobians_vanish_outside_their_declared_support(track):
    """``SLIP_JACOBIAN_SUPPORT`` (the columns the RTI's stage form keeps): outside it the slip
    angles' AutoDiffXd gradient is exactly zero at every stage (both sides of the v_x clamp), and
    so are the program's compiled Jacobians; inside it every column is nonzero somewhere."""
    X, U = _random_stages(60, seed=5)
    seen = np.zeros((2, 8), dtype=bool)
    for k in range(len(X)):
        v = InitializeAutoDiff(np.concatenate([X[k], U[k]]))[:, 0]
        for t, a in enumerate(rc.slip_angles(v[:6], v[6:])):
            g = ExtractGradient(np.array([a]))[0]
            outside = np.setdiff1d(np.arange(8), rc.SLIP_JACOBIAN_SUPPORT[t])
            assert np.all(g[outside] == 0.0), (k, t, g)
            seen[t] |= g != 0.0
    for t, cols in enumerate(rc.SLIP_JACOBIAN_SUPPORT):
        assert seen[t, list(cols)].all() and seen[t].sum() == len(cols)
    mpcc, _ = ground_truth_mpcc(track, TIRES, horizon=len(X), solver="rti", bounds={"slip_max": 0.4})
    _, J = mpcc.model.slip_angles(X, U, jacobian=True)
    mask = np.zeros((2, 8), dtype=bool)
    for t, cols in enumerate(rc.SLIP_JACOBIAN_SUPPORT):
        mask[t, list(cols)] = True
    assert np.all(J[:, ~mask] == 0.0)
    # the RTI QP's slip rows hold exactly these columns (and their slack)
    st = mpcc.strategy.qp.structure
    r = mpcc.strategy.qp.r_slip
    for t, cols in enumerate(rc.SLIP_JACOBIAN_SUPPORT):
        assert np.all(st.row_nnz[r[:, t].ravel()] == len(cols) + 1)


def _corner_state(track, speed):
    """A car heading into the first corner fast: the unbounded plan slides beyond 0.3 rad."""
    s0 = 0.6
    p = track.position(s0)
    return np.array([p[0], p[1], float(track.heading(s0)), speed, 0.0, 0.0])


def _max_slip(mpcc, z):
    L = mpcc.layout
    s = mpcc.model.slip_angles(L.states_of(z)[:-1], L.inputs_of(z))
    return float(np.max(np.abs(s[1:]))), s  # stage 0's rear slip is the measured state's


@pytest.mark.parametrize("solver", ["snopt", "rti"])
def test_plans_keep_the_slip_bound(track, solver):
    """A cold plan into the first corner at 3 m/s: without the bound it plans slips beyond 0.3
    rad; with ``slip_max`` = 0.25 every stage's slip satisfies |s| ≤ slip_max + ε with its slack
    ε (NLP: to the feasibility tolerance; RTI after its cold iterations: to the linearization),
    and the slacks are zero once the state allows (k ≥ 1)."""
    x0 = _corner_state(track, 3.0)
    free, alpha = ground_truth_mpcc(track, TIRES, solver=solver, bounds={"slip_max": None})
    sol, z = free.solve(x0, alpha)
    assert sol.success, sol.status
    assert _max_slip(free, z)[0] > 0.3
    bounded, _ = ground_truth_mpcc(track, TIRES, solver=solver, bounds={"slip_max": 0.25})
    assert bounded.num_vars == free.num_vars + 2 * bounded.N  # the slacks ε_f,k, ε_r,k
    sol, z = bounded.solve(x0, alpha)
    assert sol.success, sol.status
    worst, s = _max_slip(bounded, z)
    eps = z[bounded.layout.islip].reshape(-1, 2)
    tol = 1e-5 if solver == "snopt" else 5e-3
    assert np.all(np.abs(s) <= 0.25 + eps + tol)
    assert worst <= 0.25 + tol
    assert np.all(eps[1:] <= tol)


def test_slip_max_is_checked_and_optional(track):
    plain, _ = ground_truth_mpcc(track, TIRES, horizon=8, solver="rti", bounds={"slip_max": None})
    assert plain.settings.bounds.slip_max is None and plain.layout.islip.size == 0
    assert plain.strategy.qp.r_slip.size == 0 and plain.strategy.qp.e_slip.size == 0
    nlp, _ = ground_truth_mpcc(track, TIRES, horizon=8, solver="snopt", bounds={"slip_max": None})
    assert nlp.program.slip_binding is None
    for bad in (0.0, -0.1, 2.0, float("nan")):
        with pytest.raises(ValueError, match="slip_max"):
            ground_truth_mpcc(track, TIRES, horizon=8, solver="rti", bounds={"slip_max": bad})


def test_the_casadi_transcription_refuses_a_slip_bound(track):
    pytest.importorskip("casadi")
    from metampc_drake.control.mpcc import MpccSettings
    from metampc_drake.bench.casadi import CasadiMpcc
    from metampc_drake.learning.pacejka import PacejkaFeatures
    with pytest.raises(ValueError, match="slip-angle bound"):
        CasadiMpcc(track, PacejkaFeatures.of(TIRES.front), PacejkaFeatures.of(TIRES.rear),
                   settings=MpccSettings().replace(solver="snopt", horizon=8, nlp={"qp_warm_start": 0}, bounds={"slip_max": 0.4}))


def test_mirrored_dataset_is_odd_and_doubled():
    rng = np.random.default_rng(1)
    data = {"info": {}, "tasks": [{"s": rng.normal(size=(5, 2)), "F": rng.normal(size=(5, 2)),
                                   "index": np.arange(5)}]}
    m = mirrored(data)
    s, F = m["tasks"][0]["s"], m["tasks"][0]["F"]
    assert s.shape == (10, 2)
    np.testing.assert_array_equal(s[5:], -s[:5])
    np.testing.assert_array_equal(F[5:], -F[:5])
    np.testing.assert_array_equal(s[:5], data["tasks"][0]["s"])
    assert "augmentation" in m["info"] and "augmentation" not in data["info"]


def test_nlp_slip_constraint_gradient_matches_finite_differences(track):
    """The NLP's slip-bound evaluator: its AutoDiff gradient against central differences of its
    values, over the states, inputs and slacks of every stage."""
    m, _ = ground_truth_mpcc(track, TIRES, solver="snopt", horizon=6, bounds={"slip_max": 0.3})
    ev = m.program.slip_binding.evaluator()
    X, U = _random_stages(6, seed=2)
    X[:, 3] = np.abs(X[:, 3]) + 0.2
    eps = np.random.default_rng(3).uniform(0, 0.1, (6, 2))
    v = np.concatenate([X.ravel(), U.ravel(), eps.ravel()])
    G = ExtractGradient(ev.Eval(InitializeAutoDiff(v)))
    h = 1e-6
    fd = np.column_stack([(ev.Eval(v + h * e) - ev.Eval(v - h * e)) / (2 * h) for e in np.eye(v.size)])
    np.testing.assert_allclose(G, fd, atol=1e-7)


def test_compiled_slips_are_the_numpy_slips_bit_for_bit(track):
    """The numba model's slips and gradients (:func:`metampc_drake.compiled.plant.slip_jacobians`)
    are the numpy model's, the same floats, on random stages on both sides of the v_x clamp (v_x
    below zero included)."""
    pytest.importorskip("numba")
    fast, _ = ground_truth_mpcc(track, TIRES, solver="rti", model_backend="numba", bounds={"slip_max": 0.3})
    slow, _ = ground_truth_mpcc(track, TIRES, solver="rti", model_backend="numpy", bounds={"slip_max": 0.3})
    N = fast.N
    X, U = _random_stages(N + 1, seed=3)
    X[::4, 3] = np.linspace(-0.3, fast.model.vx_min, X[::4].shape[0])  # at and below the clamp
    got = fast.model.slip_angles(X[:N], U[:N], jacobian=True)
    want = slow.model.slip_angles(X[:N], U[:N], jacobian=True)
    for a, b in zip(got, want):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)
