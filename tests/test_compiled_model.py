"""The compiled RK4 stage (``control/mpcc/compiled.py``, ``model_backend="numba"``) against the numpy
one it replaces, for every tire basis the race car ships (SoR, tanh network, Pacejka), across the
v_x clamp and the substep counts the MPCC uses; and an RTI race with it against numpy's."""

from __future__ import annotations

import numpy as np
import pytest

from metampc_drake.control.mpcc import MpccSettings, ground_truth_mpcc
from metampc_drake.control.mpcc.model import FeatureBicycle
from metampc_drake.data import SHIPPED, data_path
from metampc_drake.experiments import race as exp
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint
from metampc_drake.learning.pacejka import PacejkaFeatures
from metampc_drake.models import tires as tr
from metampc_drake.models.race_car import PAPER_PARAMS, VX_MIN
from metampc_drake.models.track import Track

pytest.importorskip("numba")


def _stages(n=30, seed=0):
    rng = np.random.default_rng(seed)
    X = np.vstack([rng.normal(size=(3, n)), rng.uniform(-0.2, 4.0, n), rng.normal(0, 0.4, n), rng.normal(0, 3, n)])
    U = np.vstack([rng.uniform(-0.1, 1.0, n), rng.uniform(-0.35, 0.35, n)])
    return X, U


def _feature_models():
    base = tr.base_tire_pair()
    yield "pacejka", PacejkaFeatures.of(base.front), PacejkaFeatures.of(base.rear), np.array([base.front.D, base.rear.D])
    for method in ("mmpc", "alpaca"):  # SoR and tanh-network features
        model = feature_model_from_checkpoint(str(data_path(SHIPPED["race-car"][method])))
        yield method, model.features, model.features, np.concatenate([model.prior_mean[0], model.prior_mean[1]])


@pytest.mark.parametrize("substeps", [1, 3, 16])
def test_the_compiled_stage_is_numpys(substeps):
    X, U = _stages()
    for name, front, rear, alpha in _feature_models():
        plain = FeatureBicycle(PAPER_PARAMS, front, rear, 1 / 30, VX_MIN, substeps, 16)
        fast = FeatureBicycle(PAPER_PARAMS, front, rear, 1 / 30, VX_MIN, substeps, 16, backend="numba")
        M = substeps
        x_ref, S_ref = plain.discrete(X, U, alpha, M, jacobian=True, wrt_alpha=False)
        x, S = fast.discrete(X, U, alpha, M, jacobian=True, wrt_alpha=False)
        assert S.shape == S_ref.shape == (X.shape[1], 6, 8), name
        np.testing.assert_allclose(x, x_ref, rtol=1e-12, atol=1e-12, err_msg=name)
        np.testing.assert_allclose(S, S_ref, rtol=1e-10, atol=1e-10 * np.abs(S_ref).max(), err_msg=name)
        # the states alone (residuals, shifts) come from the same compiled arithmetic, to the bit
        np.testing.assert_array_equal(fast.discrete(X, U, alpha, M), x)
        np.testing.assert_allclose(plain.discrete(X, U, alpha, M), x, rtol=1e-12, atol=1e-12, err_msg=name)
        # with ∂/∂α the model stays numpy's, to the bit
        np.testing.assert_array_equal(fast.discrete(X, U, alpha, M, jacobian=True)[1],
                                      plain.discrete(X, U, alpha, M, jacobian=True)[1])
        # the continuous ∂f/∂x of the substep choice, and the choice itself
        A_ref = plain.continuous(X, U, alpha, True)[1]
        np.testing.assert_allclose(fast._compiled.state_jacobians(X, U, alpha), A_ref, rtol=1e-12,
                                   atol=1e-12 * np.abs(A_ref).max(), err_msg=name)
        assert fast.stable_substeps(X.T, U.T, alpha) == plain.stable_substeps(X.T, U.T, alpha), name


def test_unknown_backend_and_missing_numba(monkeypatch):
    with pytest.raises(ValueError, match="model_backend"):
        MpccSettings(model_backend="jax")
    from metampc_drake.control.mpcc import compiled
    monkeypatch.setattr(compiled, "available", lambda: False)
    with pytest.raises(RuntimeError, match="pip install numba"):
        ground_truth_mpcc(Track.paper(), tr.base_tire_pair(), horizon=5, solver="rti", model_backend="numba")


def test_an_rti_race_with_the_compiled_model_follows_numpys():
    """The ground-truth RTI race (no noise, 1.5 s): the compiled linearization changes nothing a
    race can see (within 0.1 mm), with no failed solve."""
    track, tires = Track.paper(), tr.base_tire_pair()
    states = []
    for backend in ("numpy", "numba"):
        mpcc, alpha = ground_truth_mpcc(track, tires, horizon=20, solver="rti", model_backend=backend, bounds={"slip_max": 0.4})
        run = exp.simulate_race(track, tires, mpcc, alpha, laps=1, seed=0, noise=False, time_limit=1.5)
        assert run["final_solve_stats"][2] == 0
        states.append(run["state"])
    n = min(len(s) for s in states)
    assert np.max(np.hypot(*(states[0][:n, :2] - states[1][:n, :2]).T)) < 1e-4


def test_an_evaluation_records_the_backends():
    """The model backend and QP solver are part of an evaluation's configuration (another one is
    another configuration), and its races take them back."""
    from metampc_drake.experiments import evaluate as ev
    plain = ev.make_config(["ground-truth"], mpcc={"model_backend": "numpy", "rti": {"qp_solver": "clarabel"}})
    fast = ev.make_config(["ground-truth"], mpcc={"model_backend": "numba", "rti": {"qp_solver": "piqp"}})
    assert plain["race"]["mpcc"]["model_backend"] == "numpy" and fast["race"]["mpcc"]["model_backend"] == "numba"
    assert ev.config_sha256(plain) != ev.config_sha256(fast)
    race = ev.race_config_of(fast, 3)
    assert (race.mpcc.model_backend, race.mpcc.rti.qp_solver, race.seed) == ("numba", "piqp", 3)
    assert ev.race_config_of(plain, 0).mpcc.model_backend == "numpy"


def test_closed_form_spectral_radii_are_lapacks():
    """The substep choice's closed-form max |λ| of 3×3 matrices equals LAPACK's (numpy's eigvals)
    to 1e-7 relative over six decades of scale, and to 1e-4 at triple roots (the cubic's worst
    case, inside the 1e-3 margin within which the choice falls back to LAPACK)."""
    pytest.importorskip("numba")
    from metampc_drake.compiled import mpcc as numba_kernels
    rng = np.random.default_rng(3)
    A = rng.normal(size=(20000, 3, 3)) * np.exp(rng.uniform(-7, 7, size=(20000, 1, 1)))
    ref = np.abs(np.linalg.eigvals(A)).max(axis=1)
    np.testing.assert_allclose(numba_kernels.spectral_radii(A), ref, rtol=1e-7, atol=0)
    Q = np.linalg.qr(rng.normal(size=(2000, 3, 3)))[0]
    lam = rng.normal(size=2000)
    B = Q * lam[:, None, None] @ np.transpose(Q, (0, 2, 1))  # Q diag(λ, λ, λ) Qᵀ
    np.testing.assert_allclose(numba_kernels.spectral_radii(B), np.abs(lam), rtol=1e-4, atol=0)


@pytest.mark.parametrize("which", ["paper", "orca"])
def test_compiled_track_linearization_is_numpys_bit_for_bit(which, monkeypatch):
    """linearize_track's compiled arrays (costs, band rows) equal its numpy path's to the bit, with
    the settings' margin and with a per-stage margin (the cautious mode's), across the
    start/finish line."""
    pytest.importorskip("numba")
    from pathlib import Path
    from metampc_drake.control.mpcc import contouring
    from metampc_drake.models.track import Track
    track = (Track.paper() if which == "paper"
             else Track.from_orca_json(Path(__file__).parent / "data" / "orca_track.json"))
    weights = MpccSettings().weights
    rng = np.random.default_rng(5)
    cases = []
    for start in (0.0, track.length - 0.4, rng.uniform(0, track.length), -0.2):
        tb = start + np.cumsum(np.r_[0.0, rng.uniform(0.0, 0.12, 30)])
        cases += [(tb, 0.03), (tb, rng.uniform(0.0, 0.05, 30))]
    compiled = [contouring.linearize_track(track, weights, m, tb) for tb, m in cases]
    monkeypatch.setattr(contouring, "_kernel", lambda: None)
    for got, (tb, m) in zip(compiled, cases):
        want = contouring.linearize_track(track, weights, m, tb)
        for name in ("theta_bar", "Q", "b", "c", "A", "lb", "ub"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


def test_compiled_guess_preparation_and_substep_choice_are_the_python_ones(monkeypatch):
    """The guess's input clipping (``numba_kernels.clip_guess_inputs``: Python's min/max, NaN
    included) gives the Python loop's plan to the byte, and the fused substep ratio
    (``substep_ratio``) the same substep count as the Jacobian path, over random guesses and
    states from racing speed to stiff near-standstill, with non-finite stages."""
    from metampc_drake.control.mpcc import compiled, guesses
    from metampc_drake.control.mpcc.compiled import CompiledStage
    track = Track.paper()
    mpcc, alpha = ground_truth_mpcc(track, tr.base_tire_pair(), settings=MpccSettings(solver="rti"))
    p = mpcc.layout
    x0 = np.array([0.0, -1.05, 0.0, 1.0, 0.0, 0.0])
    z = mpcc.cold_start(x0, alpha)
    rng = np.random.default_rng(2)
    kernels = compiled.kernels()
    assert kernels is not None
    for t in range(400):
        zz = z.copy()
        zz[p.iu] += rng.normal(0, 0.3, p.iu.size)
        if t % 25 == 0:
            zz[p.iu[5]] = np.nan
        x, u_prev = zz[p.ix[:6]] + rng.normal(0, 0.05, 6), rng.normal(0, 0.3, 2)
        plans = []
        for k in (lambda: kernels, lambda: None):
            monkeypatch.setattr(compiled, "kernels", k)
            plan = zz.copy()
            prep = guesses.prepare_guess(mpcc.settings, p, mpcc.model, track, plan, x, float(zz[p.ith[0]]), u_prev,
                                         alpha, mpcc.band_margin)
            plans.append((plan.tobytes(), prep.substeps))
        assert plans[0] == plans[1], t
    model = mpcc.model
    if model._compiled is None:
        model._compiled = CompiledStage(model)
    fused = model._compiled.substep_ratio
    counts = set()
    for t in range(600):
        X = z[p.ix].reshape(-1, 6)[:-1].copy()
        X[:, 3] = rng.uniform(0.01, 4.0, X.shape[0]) ** rng.uniform(0.5, 3)
        X[:, 4:] += rng.normal(0, 0.5, (X.shape[0], 2))
        if t % 50 == 0:
            X[3, 4] = np.inf
        if t % 150 == 0:
            X[:, 3] = np.nan
        U = z[p.iu].reshape(-1, 2)
        got = model.stable_substeps(X, U, alpha)
        monkeypatch.setattr(model._compiled, "substep_ratio", lambda *a: (np.nan, 1))  # the Jacobian path
        want = model.stable_substeps(X, U, alpha)
        monkeypatch.setattr(model._compiled, "substep_ratio", fused)
        assert got == want, t
        counts.add(got)
    assert {1, model.max_substeps} <= counts and len(counts) > 5
