"""The QP pipeline (``control/qp``, ``control/mpcc/rti_qp.py``).

- The MPCC's RTI QP in stage form is the NLP linearized: its objective at Δ is the change of the
  NLP's cost (the MathematicalProgram Drake holds) from z̄ to z̄ + Δ, its rows and bounds are the
  NLP's linear constraints shifted to Δ (the same violations), its dynamics and slip rows are the
  first-order expansion of the NLP's dynamics residual and slip angles.
- The three QP solvers (Clarabel through Drake, PIQP, the Riccati interior point) reach one
  optimum on the MPCC's QPs, and the dense KKT solution on an unconstrained stage QP.
- A warm start from the last QP's multipliers reaches the cold start's answer; a QP with
  non-finite data is a failed solve, not a crash; a race with each solver follows Clarabel's.
"""

from __future__ import annotations

import numpy as np
import pytest

from metampc_drake.control.mpcc import MpccSettings, ground_truth_mpcc
from metampc_drake.control.mpcc.program import MpccProgram
from metampc_drake.control.qp import (FAILED, QP_SOLVERS, SOLVED, StageQp, StageStructure, make_qp_solver,
                                      qp_solver_available)
from metampc_drake.experiments import race as exp
from metampc_drake.experiments.race_config import RaceConfig
from metampc_drake.models.track import Track
from qp_cases import TIGHT_CLARABEL, TIRES, perturbed, prepared

TIGHT = {"clarabel": TIGHT_CLARABEL,
         "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "eps_duality_gap_abs": 1e-10, "eps_duality_gap_rel": 1e-10},
         "riccati": {"tol": 1e-10, "gap_tol": 1e-10, "max_iter": 80}}


def _solvers():
    return [pytest.param(name, marks=pytest.mark.skipif(not qp_solver_available(name), reason=f"{name} not installed"))
            for name in QP_SOLVERS]


@pytest.fixture(scope="module")
def track():
    return Track.paper()


def _qp_about(mpcc, zbar):
    """The RTI QP of ``mpcc`` about ``zbar`` (prepared as a warm solve from it) and its preparation."""
    L = mpcc.layout
    z = zbar.copy()
    prep = mpcc.prepare(z, L.states_of(z)[0], float(z[L.ith[0]]), z[L.iup], z[L.ia])
    F, S, slip = mpcc.strategy.linearize(z, prep.substeps)
    return mpcc.strategy.qp.build(z, prep, prep.linearization, F, S, slip), prep, z


def _nlp_of(mpcc, prep, zbar):
    """The NLP program of the same settings and model, prepared as the QP was."""
    nlp = MpccProgram(mpcc.settings.replace(solver="snopt"), mpcc.model)
    nlp.prepare(zbar.copy(), prep)
    return nlp


def _move(mpcc, zbar, rng, scale):
    """A plan near ``zbar``: every free variable moved by N(0, scale²) (x_0, θ_0, u_prev, α kept)."""
    L = mpcc.layout
    z = zbar + scale * rng.standard_normal(zbar.size)
    for idx in (L.ix[:6], L.ith[:1], L.iup, L.ia):
        z[idx] = zbar[idx]
    return z


def _nlp_linear_violation(nlp, z):
    """The largest violation of the NLP's linear constraints and bounds at ``z``, the pinned
    parameters' boxes (the first four) and the progress integrator (the QP's dynamics row 6) left out."""
    prog = nlp.prog
    worst = 0.0
    for b in list(prog.bounding_box_constraints())[4:] + list(prog.linear_constraints()):
        ev = b.evaluator()
        v = prog.EvalBinding(b, z)
        worst = max(worst, float(np.max(np.maximum(ev.lower_bound() - v, v - ev.upper_bound()))))
    return worst


def _qp_violation_without_steps(rq, qp, dz, de):
    """The QP's largest row and bound violation at (Δz, Δe), its step and slip rows and dynamics left out."""
    st = qp.structure
    rows = np.ones(st.m, dtype=bool)
    rows[rq.r_ustep.ravel()] = rows[rq.r_xstep.ravel()] = False
    rows[rq.r_slip.ravel()] = False
    r = qp.row_values(dz, de)
    zlo, zhi = qp.zlo.copy(), qp.zhi.copy()
    zlo[-1, st.nx:], zhi[-1, st.nx:] = -np.inf, np.inf
    e_plan = np.concatenate([rq.e_band, rq.e_slip.ravel()])
    parts = [(qp.row_lo - r)[rows], (r - qp.row_hi)[rows], (zlo - dz).ravel(), (dz - zhi).ravel(),
             (qp.slack_lo - de)[e_plan]]
    return float(max(0.0, max(float(np.max(p)) for p in parts)))


def test_the_rti_qp_is_the_nlp_linearized(track):
    """About a perturbed plan: (1) the QP's objective at Δ = z − z̄ is the NLP's cost at z less its
    cost at z̄ (the NLP's quadratic costs are exact there), (2) the QP's rows and bounds (but the
    step rows) are violated exactly as much as the NLP's linear constraints, (3) the QP's dynamics
    residual at εΔ is minus the NLP's dynamics residual at z̄ + εΔ to O(ε²), (4) the slip rows'
    linearized slips are the model's to O(ε²)."""
    mpcc, alpha, z = prepared(track, horizon=12)
    rng = np.random.default_rng(0)
    zbar = perturbed(mpcc.layout, z, rng)
    qp, prep, zbar = _qp_about(mpcc, zbar)
    nlp = _nlp_of(mpcc, prep, zbar)
    rq = mpcc.strategy.qp
    for scale in (1e-3, 3e-2):
        zn = _move(mpcc, zbar, rng, scale)
        zn[mpcc.layout.isl] = np.abs(zn[mpcc.layout.isl])
        dz, de = rq.stage_vectors(zn) - rq.stage_vectors(zbar), rq.slacks_of(zn) - rq.slacks_of(zbar)
        change = nlp.cost(zn) - nlp.cost(zbar)
        assert qp.objective(dz, de) == pytest.approx(change, rel=1e-9, abs=1e-9)
        v_nlp, v_qp = _nlp_linear_violation(nlp, zn), _qp_violation_without_steps(rq, qp, dz, de)
        assert v_nlp == pytest.approx(v_qp, rel=1e-9, abs=1e-12)
        if scale > 1e-2:
            assert v_nlp > 1e-3  # the moved plan does break constraints
    eps = 1e-5
    zn = _move(mpcc, zbar, rng, eps)
    dz = rq.stage_vectors(zn) - rq.stage_vectors(zbar)
    st = qp.structure
    s, w = dz[:, :st.nx], dz[:-1, st.nx:]
    r_qp = np.einsum("kij,kj->ki", qp.A, s[:-1]) + np.einsum("kij,kj->ki", qp.B, w) + qp.c - s[1:]
    r_nlp = nlp.dynamics_residual(zn)
    r_bar = nlp.dynamics_residual(zbar)
    assert np.max(np.abs(r_bar)) > 1e-3  # the plan is off the dynamics: c holds it
    np.testing.assert_allclose(r_qp[:, :6], -r_nlp, rtol=0, atol=1e-8)
    th = mpcc.layout.theta_of(zn)
    vs = zn[mpcc.layout.ivs]
    np.testing.assert_allclose(r_qp[:, 6], th[:-1] + mpcc.Ts * vs - th[1:], rtol=0, atol=1e-12)
    # slip rows: row value + the bound it was moved by is the linearized slip
    L = mpcc.layout
    s_true = mpcc.model.slip_angles(L.states_of(zn)[:-1], L.inputs_of(zn))
    s_bar, J = mpcc.model.slip_angles(L.states_of(zbar)[:-1], L.inputs_of(zbar), jacobian=True)
    rows = qp.row_values(dz, np.zeros(st.ne))
    for t in range(2):
        lin = s_bar[:, t] + rows[rq.r_slip[:, t, 0]]
        np.testing.assert_allclose(lin, s_true[:, t], rtol=0, atol=1e-8)


@pytest.mark.parametrize("name", _solvers())
def test_each_solver_reaches_the_reference_optimum_of_the_mpcc_qp(track, name):
    """On the MPCC's QPs about perturbed plans, each solver's answer has the objective of Clarabel's at
    tight tolerances, satisfies the QP's constraints, and is the same plan to 1e-5."""
    mpcc, alpha, z = prepared(track, horizon=10)
    rng = np.random.default_rng(1)
    reference = make_qp_solver("clarabel", TIGHT["clarabel"])
    solver = make_qp_solver(name, TIGHT[name])
    for trial in range(3):
        qp, prep, zbar = _qp_about(mpcc, perturbed(mpcc.layout, z, rng))
        ref = reference.solve(qp)
        got = solver.solve(qp)
        assert ref.status == SOLVED and got.status == SOLVED
        assert got.objective() == pytest.approx(ref.objective(), rel=1e-7, abs=1e-8)
        assert qp.violation(got.z, got.e) < 1e-7
        np.testing.assert_allclose(got.z, ref.z, rtol=0, atol=1e-5)


def _lqr(rng, N=5, nx=10, nw=3, na=7):
    """An unconstrained stage QP (positive definite stage Hessians, random dynamics on ``na`` states,
    the last ``nx − na`` states copies of the inputs, as the MPCC's) and its dense KKT solution."""
    nz = nx + nw
    H = np.empty((N + 1, nz, nz))
    for k in range(N + 1):
        M = rng.standard_normal((nz, nz))
        H[k] = M @ M.T + nz * np.eye(nz)
    g = rng.standard_normal((N + 1, nz))
    A = np.zeros((N, nx, nx))
    A[:, :na, :na] = 0.3 * rng.standard_normal((N, na, na))
    B = np.zeros((N, nx, nw))
    B[:, :na] = rng.standard_normal((N, na, nw))
    B[:, na:, :] = np.eye(nx - na, nw)
    c = rng.standard_normal((N, nx))
    c[:, na:] = 0.0
    s0 = rng.standard_normal(nx)
    st = StageStructure(N, nx, nw, na, np.zeros(0), np.zeros(0), np.zeros((0, 1)), np.zeros(0))
    inf = np.full((N + 1, nz), np.inf)
    qp = StageQp(st, H, g, A, B, c, s0, np.zeros(0), np.zeros(0), np.zeros((0, 1)), np.zeros(0), np.zeros(0),
                 -inf, inf, np.zeros(0))
    # dense KKT over [z_0 .. z_{N-1}, s_N]
    n = N * nz + nx
    Hd, gd = np.zeros((n, n)), np.zeros(n)
    for k in range(N):
        Hd[k * nz:(k + 1) * nz, k * nz:(k + 1) * nz], gd[k * nz:(k + 1) * nz] = H[k], g[k]
    Hd[N * nz:, N * nz:], gd[N * nz:] = H[N][:nx, :nx], g[N][:nx]
    E, b = [], []
    for i in range(nx):
        r = np.zeros(n)
        r[i] = 1.0
        E.append(r), b.append(s0[i])
    for k in range(N):
        for i in range(nx):
            r = np.zeros(n)
            r[k * nz:k * nz + nx], r[k * nz + nx:(k + 1) * nz] = -A[k, i], -B[k, i]
            r[(k + 1) * nz + i] = 1.0
            E.append(r), b.append(c[k, i])
    E, b = np.array(E), np.array(b)
    K = np.block([[Hd, E.T], [E, np.zeros((len(b), len(b)))]])
    y = np.linalg.solve(K, np.concatenate([-gd, b]))[:n]
    ref = np.zeros((N + 1, nz))
    ref.reshape(-1)[:n] = y
    return qp, ref


@pytest.mark.parametrize("name", _solvers())
def test_each_solver_gives_the_kkt_solution_of_an_unconstrained_stage_qp(name):
    """Without rows or bounds the stage QP is an equality-constrained QP: every solver's answer is
    the dense KKT system's solution (numpy's)."""
    qp, ref = _lqr(np.random.default_rng(4))
    got = make_qp_solver(name, TIGHT[name]).solve(qp)
    assert got.status == SOLVED
    np.testing.assert_allclose(got.z, ref, rtol=0, atol=1e-7)


def test_the_riccati_kernel_refuses_another_shape():
    pytest.importorskip("numba")
    qp, _ = _lqr(np.random.default_rng(0), nx=4, nw=2, na=3)
    with pytest.raises(ValueError, match="compiled for 10 states"):
        make_qp_solver("riccati").solve(qp)


def test_a_structure_checks_its_rows():
    """A row whose slack is not its last entry, or whose slack belongs to another stage, is refused."""
    with pytest.raises(ValueError, match="last entry"):
        StageStructure(2, 10, 3, 7, np.array([1]), np.array([1]), np.array([[13, 0]]), np.array([2]))
    with pytest.raises(ValueError, match="slack of its stage"):
        StageStructure(2, 10, 3, 7, np.array([2]), np.array([1]), np.array([[0, 13]]), np.array([2]))
    with pytest.raises(ValueError, match="input of stage N"):
        StageStructure(2, 10, 3, 7, np.zeros(0), np.array([2]), np.array([[11]]), np.array([1]))


def test_a_warm_riccati_qp_is_the_cold_one_to_its_tolerance(track):
    """The second QP of an RTI step started from the multipliers of the first reaches the cold
    start's optimum in fewer iterations: at the races' tolerances its objective within the gap
    tolerance, at tight ones the same plan; after a reset the warm solve is the cold one to the bit."""
    pytest.importorskip("numba")
    mpcc, alpha, z = prepared(track, horizon=10)
    for options in ({}, TIGHT["riccati"]):
        solver = make_qp_solver("riccati", options)
        qp1, prep, zbar = _qp_about(mpcc, perturbed(mpcc.layout, z, np.random.default_rng(3)))
        first = solver.solve(qp1)
        assert first.solved
        z1 = mpcc.strategy.qp.step(zbar, first.z, first.e)
        F, S, slip = mpcc.strategy.linearize(z1, prep.substeps)
        qp2 = mpcc.strategy.qp.build(z1, prep, prep.linearization, F, S, slip)
        cold = make_qp_solver("riccati", options).solve(qp2)
        warm = solver.solve(qp2, warm=True)
        assert cold.solved and warm.solved
        assert warm.iterations < cold.iterations
        assert abs(warm.objective() - cold.objective()) < solver.gap_tol
        if options:
            np.testing.assert_allclose(warm.z, cold.z, rtol=0, atol=1e-6)
        solver.reset()
        again = solver.solve(qp2, warm=True)
        assert again.z.tobytes() == cold.z.tobytes()


@pytest.mark.parametrize("name", _solvers())
def test_a_qp_with_non_finite_data_is_a_failed_solve_not_a_crash(track, name, monkeypatch):
    """A QP the solver cannot take (here a NaN gradient) is a failed solve, reported (the controller
    then falls back on its plan), and the next QP is solved again."""
    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=8, solver="rti", rti={"qp_solver": name})
    x0 = np.array([0.15, -1.05, 0.0, 0.05, 0.0, 0.0])
    sol, z = mpcc.solve(x0, alpha)
    assert sol.success
    good = mpcc.shift(z)
    build = mpcc.strategy.qp.build

    def broken(*args):
        qp = build(*args)
        qp.g[1, 0] = np.nan
        return qp

    monkeypatch.setattr(mpcc.strategy.qp, "build", broken)
    assert mpcc.strategy.qp_solver.solve(broken(*_qp_args(mpcc, good))).status == FAILED
    bad, _ = mpcc.solve(x0, alpha, good)
    assert not bad.success
    monkeypatch.setattr(mpcc.strategy.qp, "build", build)
    again, _ = mpcc.solve(x0, alpha, good)
    assert again.success


def _qp_args(mpcc, zbar):
    L = mpcc.layout
    z = zbar.copy()
    prep = mpcc.prepare(z, L.states_of(z)[0], float(z[L.ith[0]]), z[L.iup], z[L.ia])
    return (z, prep, prep.linearization, *mpcc.strategy.linearize(z, prep.substeps))


@pytest.mark.parametrize("name", [n for n in QP_SOLVERS if n != "clarabel"])
def test_each_solvers_race_follows_the_clarabel_race(track, name):
    """The ground-truth RTI race (no noise, 1.5 s) with PIQP or the Riccati interior point stays
    within 3 mm of Clarabel's, with no failed solve: the QP solver is an option, not another
    controller."""
    if not qp_solver_available(name):
        pytest.skip(f"{name} not installed")
    runs = {}
    for qp_solver in ("clarabel", name):
        mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=20, solver="rti", bounds={"slip_max": 0.4}, rti={"qp_solver": qp_solver})
        run = exp.simulate_race(track, TIRES, mpcc, alpha, laps=1, seed=0, noise=False, time_limit=1.5)
        assert run["final_solve_stats"][2] == 0
        runs[qp_solver] = run
    a, b = runs["clarabel"]["state"], runs[name]["state"]
    n = min(len(a), len(b))
    assert n > 150
    gap = np.max(np.hypot(a[:n, 0] - b[:n, 0], a[:n, 1] - b[:n, 1]))
    assert gap < 3e-3


def test_unknown_or_missing_qp_solvers_are_refused(track, monkeypatch):
    with pytest.raises(ValueError, match="qp_solver must be one of clarabel, piqp, riccati"):
        RaceConfig(mpcc={"solver": "rti", "rti": {"qp_solver": "qpoases"}})
    import metampc_drake.control.mpcc.settings as settings_module
    import metampc_drake.control.qp as qp_module
    monkeypatch.setattr(settings_module, "qp_solver_available", lambda name: name == "clarabel")
    with pytest.raises(ValueError, match="rti.qp_solver piqp needs the piqp package: pip install piqp"):
        ground_truth_mpcc(track, TIRES, horizon=5, solver="rti", rti={"qp_solver": "piqp"})
    assert MpccSettings().rti.qp_solver == "clarabel"  # the fastest installed
    monkeypatch.setattr(qp_module, "qp_solver_available", lambda name: name == "clarabel")
    with pytest.raises(RuntimeError, match="pip install piqp"):
        make_qp_solver("piqp")
