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
    mpcc, _ = ground_truth_mpcc(track, TIRES, horizon=len(X), solver="rti", slip_max=0.4)
    _, J = mpcc.program.slip_values(X, U, jacobian=True)
    mask = np.zeros((2, 8), dtype=bool)
    for t, cols in enumerate(rc.SLIP_JACOBIAN_SUPPORT):
        mask[t, list(cols)] = True
    assert np.all(J[:, ~mask] == 0.0)
    np.testing.assert_array_equal(mpcc.program.slip_row_support[:, :8], mask.repeat(2, axis=0))


def _corner_state(track, speed):
    """A car heading into the first corner fast: the unbounded plan slides beyond 0.3 rad."""
    s0 = 0.6
    p = track.position(s0)
    return np.array([p[0], p[1], float(track.heading(s0)), speed, 0.0, 0.0])


def _max_slip(mpcc, z):
    s = mpcc.program.slip_values(mpcc.program.states_of(z), mpcc.program.inputs_of(z))
    return float(np.max(np.abs(s[1:]))), s  # stage 0's rear slip is the measured state's


@pytest.mark.parametrize("solver", ["snopt", "rti"])
def test_plans_keep_the_slip_bound(track, solver):
    """A cold plan into the first corner at 3 m/s: without the bound it plans slips beyond 0.3
    rad; with ``slip_max`` = 0.25 every stage's slip satisfies |s| ≤ slip_max + ε with its slack
    ε (NLP: to the feasibility tolerance; RTI after its cold iterations: to the linearization),
    and the slacks are zero once the state allows (k ≥ 1)."""
    x0 = _corner_state(track, 3.0)
    free, alpha = ground_truth_mpcc(track, TIRES, solver=solver)
    sol, z = free.solve(x0, alpha)
    assert sol.success, sol.status
    assert _max_slip(free, z)[0] > 0.3
    bounded, _ = ground_truth_mpcc(track, TIRES, solver=solver, slip_max=0.25)
    assert bounded.num_vars == free.num_vars + 2 * bounded.N  # the slacks ε_f,k, ε_r,k
    sol, z = bounded.solve(x0, alpha)
    assert sol.success, sol.status
    worst, s = _max_slip(bounded, z)
    eps = z[bounded.program.islip].reshape(-1, 2)
    tol = 1e-5 if solver == "snopt" else 5e-3
    assert np.all(np.abs(s) <= 0.25 + eps + tol)
    assert worst <= 0.25 + tol
    assert np.all(eps[1:] <= tol)


@pytest.mark.parametrize("slip_max", [None, 0.3])
def test_deviation_form_keeps_the_slip_rows(track, slip_max):
    """Written about any z̄, the deviation-form RTI program at Δ = z − z̄ has the constraint values
    of the plan-variable program at z, slip rows included (the shift of a varying binding)."""
    dev, alpha = ground_truth_mpcc(track, TIRES, horizon=8, solver="rti", rti_deviation=True, slip_max=slip_max)
    ref, _ = ground_truth_mpcc(track, TIRES, horizon=8, solver="rti", rti_deviation=False, slip_max=slip_max)
    x0 = _corner_state(track, 2.5)
    rng = np.random.default_rng(4)
    for m in (dev, ref):
        z = m.cold_start(x0, alpha)
        m.prepare(z, x0, float(z[m.program.ith[0]]), np.array([0.2, 0.01]), alpha)
        m.program.linearize_dynamics(z)
    assert len(dev.program.slip_rows) == (0 if slip_max is None else dev.N)
    zbar = z + 0.01 * rng.standard_normal(z.size)
    dev.program.write_deviation(zbar)
    zt = z + 0.05 * rng.standard_normal(z.size)
    for bd, br in zip(dev.prog.GetAllConstraints(), ref.prog.GetAllConstraints()):
        vd = dev.prog.EvalBinding(bd, zt - zbar) - bd.evaluator().upper_bound()
        vr = ref.prog.EvalBinding(br, zt) - br.evaluator().upper_bound()
        finite = np.isfinite(vr)
        np.testing.assert_allclose(vd[finite], vr[finite], atol=1e-9)


def test_slip_rows_are_the_linearized_slip_angles(track):
    """Each stage's RTI slip rows are s̄ + J (v − v̄) of the nonlinear slips at the linearization
    point: at v = v̄ (ε = 0) the row values are the slips themselves, and a small step moves
    them as the slips move, to second order."""
    m, alpha = ground_truth_mpcc(track, TIRES, horizon=10, solver="rti", rti_deviation=False, slip_max=0.3)
    x0 = _corner_state(track, 2.5)
    z = m.cold_start(x0, alpha)
    m.prepare(z, x0, float(z[m.program.ith[0]]), np.array([0.2, 0.01]), alpha)
    m.program.linearize_dynamics(z)
    p = m.program


    def linearized(zz):  # the rows J v − ε ≤ s_max − (s̄ − J v̄) read back as s̄ + J (v − v̄) (N, 2)
        return np.stack([(r.A @ zz[r.idx])[[0, 2]] - (r.ub[[0, 2]] - 0.3) for r in p.slip_rows])

    s = p.slip_values(p.states_of(z), p.inputs_of(z))
    np.testing.assert_allclose(linearized(z), s, atol=1e-12)
    dz = np.zeros_like(z)
    dz[p.ix] = 1e-4 * np.random.default_rng(1).standard_normal(p.ix.size)
    s2 = p.slip_values(p.states_of(z + dz), p.inputs_of(z))
    assert np.max(np.abs(s2 - s)) > 1e-5
    np.testing.assert_allclose(linearized(z + dz), s2, atol=1e-7)


def test_slip_max_is_checked_and_optional(track):
    plain, _ = ground_truth_mpcc(track, TIRES, horizon=8, solver="rti")
    assert plain.settings.bounds.slip_max is None and plain.program.islip.size == 0
    assert plain.program.slip_binding is None and plain.program.slip_rows == []
    for bad in (0.0, -0.1, 2.0, float("nan")):
        with pytest.raises(ValueError, match="slip_max"):
            ground_truth_mpcc(track, TIRES, horizon=8, solver="rti", slip_max=bad)


def test_the_casadi_transcription_refuses_a_slip_bound(track):
    pytest.importorskip("casadi")
    from metampc_drake.control.mpcc import MpccSettings
    from metampc_drake.bench.casadi import CasadiMpcc
    from metampc_drake.learning.pacejka import PacejkaFeatures
    with pytest.raises(ValueError, match="slip-angle bound"):
        CasadiMpcc(track, PacejkaFeatures.of(TIRES.front), PacejkaFeatures.of(TIRES.rear),
                   settings=MpccSettings.make(horizon=8, qp_warm_start=0, slip_max=0.4))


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
    m, _ = ground_truth_mpcc(track, TIRES, horizon=6, slip_max=0.3)
    ev = m.program.slip_binding.evaluator()
    X, U = _random_stages(6, seed=2)
    X[:, 3] = np.abs(X[:, 3]) + 0.2
    eps = np.random.default_rng(3).uniform(0, 0.1, (6, 2))
    v = np.concatenate([X.ravel(), U.ravel(), eps.ravel()])
    G = ExtractGradient(ev.Eval(InitializeAutoDiff(v)))
    h = 1e-6
    fd = np.column_stack([(ev.Eval(v + h * e) - ev.Eval(v - h * e)) / (2 * h) for e in np.eye(v.size)])
    np.testing.assert_allclose(G, fd, atol=1e-7)


def test_compiled_slip_rows_are_the_numpy_rows_bit_for_bit(track, monkeypatch):
    """Where numba is installed the program's slips, gradients and linearized slip rows come from
    :mod:`metampc_drake.compiled.plant`: the same floats as the numpy path, on random
    stages on both sides of the v_x clamp (v_x below zero included)."""
    pytest.importorskip("numba")
    import metampc_drake.control.mpcc.program as program_module
    mpcc, _ = ground_truth_mpcc(track, TIRES, solver="rti", slip_max=0.3)
    p = mpcc.program
    X, U = _random_stages(p.N + 1, seed=3)
    X[::4, 3] = np.linspace(-0.3, p.model.vx_min, X[::4].shape[0])  # at and below the clamp
    U = U[:p.N]
    got = p.slip_values(X, U, jacobian=True)
    p._slip_rows_about(X, U)
    got_rows = p.slip_data
    monkeypatch.setattr(program_module, "compiled_kernels", lambda: None)
    want = p.slip_values(X, U, jacobian=True)
    p._slip_rows_about(X, U)
    for a, b in zip(got + got_rows, want + p.slip_data):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)
