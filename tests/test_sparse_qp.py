"""The RTI QP assembled from the MPCC program's own data (``control/mpcc/sparse_qp.py``) and solved
by PIQP: the same QP as the Drake MathematicalProgram that Clarabel solves (read back binding by
binding here, a second implementation), the same optimum, and a race that agrees with Clarabel's;
a QP the backend refuses (PIQP, or the Riccati interior point of ``stage_qp.py``) is a failed solve."""

from __future__ import annotations

import numpy as np
import pytest

from metampc_drake.control.mpcc import MpccSettings, ground_truth_mpcc
from metampc_drake.control.mpcc import sparse_qp
from metampc_drake.experiments import race as exp
from metampc_drake.experiments.race_config import RaceConfig
from metampc_drake.models.track import Track
from qp_cases import TIGHT_CLARABEL, TIRES, perturbed, prepared

pytest.importorskip("piqp")

@pytest.fixture(scope="module")
def track():
    return Track.paper()


def drake_qp(prog):
    """(P, q, c) of a MathematicalProgram's quadratic costs, read back from its bindings (dense)."""
    n = prog.num_vars()
    P, q, c = np.zeros((n, n)), np.zeros(n), 0.0
    for b in prog.quadratic_costs():
        idx = np.asarray(prog.FindDecisionVariableIndices(b.variables()))
        e = b.evaluator()
        P[np.ix_(idx, idx)] += e.Q()
        q[idx] += e.b()
        c += e.c()
    return P, q, c


def test_assembled_qp_is_the_drake_program(track):
    """P, q and c equal the Drake program's (as write_deviation writes it) for a plan z̄; PIQP's
    optimum satisfies every constraint of the Drake program and has Clarabel's optimal value."""
    mpcc, alpha, z = prepared(track, solver_options=TIGHT_CLARABEL)
    p = mpcc.program
    zbar = perturbed(p, z, np.random.default_rng(0))
    p.write_deviation(zbar)
    P_ref, q_ref, c_ref = drake_qp(p.prog)
    qp = sparse_qp.DeviationQp(p, {"eps_abs": 1e-10, "eps_rel": 1e-10})
    data = qp.assemble(zbar)
    U = data["P"].toarray()
    assert np.allclose(np.triu(U, 1), np.triu(P_ref, 1), atol=1e-12, rtol=0)
    np.testing.assert_allclose(np.diag(U), np.diag(P_ref), atol=1e-12, rtol=0)
    assert not np.tril(U, -1).any()  # the upper triangle only
    np.testing.assert_allclose(data["q"], q_ref, atol=1e-12, rtol=0)
    assert data["c"] == pytest.approx(c_ref, rel=1e-12, abs=1e-12)

    result = qp.solve(zbar)
    assert result.is_success()
    delta = result.GetSolution()
    assert p.prog.CheckSatisfied(p.prog.GetAllConstraints(), delta, 1e-7)
    drake = mpcc.strategy.solver.Solve(p.prog, np.zeros(p.num_vars), mpcc.strategy.options)
    assert drake.is_success()
    assert p.prog.CheckSatisfied(p.prog.GetAllConstraints(), drake.GetSolution(), 1e-7)
    f = result.get_optimal_cost()
    assert f == pytest.approx(drake.get_optimal_cost(), rel=1e-8, abs=1e-8)
    assert f == pytest.approx(float(np.sum(p.prog.EvalBindings(p.prog.GetAllCosts(), delta))), rel=1e-10, abs=1e-10)


def test_compiled_assembly_is_the_numpy_assembly_bit_for_bit(track):
    """Where numba is installed the QP is assembled by ``sparse_qp_kernels`` (one kernel once its
    pattern is set up): every array of the assembled QP is the numpy assembly's to the byte at
    perturbed points; and the box intersection is ``np.maximum.at`` / ``np.minimum.at``'s for
    variables in several boxes, with NaN and ±0 bounds."""
    pytest.importorskip("numba")
    from metampc_drake.compiled import sparse_qp as sparse_qp_kernels
    mpcc, alpha, z = prepared(track)
    qp = sparse_qp.DeviationQp(mpcc.program)
    assert qp._qp_kernels is sparse_qp_kernels
    rng = np.random.default_rng(1)
    served = []
    compiled = qp._assemble_compiled
    qp._assemble_compiled = lambda zbar: served.append(compiled(zbar)) or served[-1]
    for _ in range(5):
        zbar = perturbed(mpcc.program, z, rng)
        got = {k: (v.data.copy(), v.indices.copy(), v.indptr.copy()) if hasattr(v, "indptr") else (np.array(v),)
               for k, v in qp.assemble(zbar).items()}
        qp._qp_kernels = None
        want = qp.assemble(zbar)
        qp._qp_kernels = sparse_qp_kernels
        for k, v in want.items():
            v = (v.data, v.indices, v.indptr) if hasattr(v, "indptr") else (np.array(v),)
            assert all(a.tobytes() == b.tobytes() for a, b in zip(got[k], v)), k
    # the first QP set up the pattern; the others came from the one-kernel assembly
    assert served[0] is None and all(qp is not None for qp in served[1:])
    n, m = 7, 40
    idx = rng.integers(0, n - 1, m)  # the last variable in no box
    lb, ub = rng.normal(size=m), rng.normal(size=m)
    lb[[3, 11]], ub[[5, 17]] = np.nan, np.nan
    lb[rng.random(m) < 0.2], ub[rng.random(m) < 0.2] = -0.0, 0.0
    zbar = np.where(rng.random(n) < 0.3, 0.0, rng.normal(size=n))
    x_l, x_u = np.empty(n), np.empty(n)
    sparse_qp_kernels.box_bounds(zbar, idx, np.arange(m), lb, ub, x_l, x_u)
    want_l, want_u = np.full(n, -np.inf), np.full(n, np.inf)
    with np.errstate(invalid="ignore"):
        np.maximum.at(want_l, idx, lb - zbar[idx])
        np.minimum.at(want_u, idx, ub - zbar[idx])
    assert x_l.tobytes() == want_l.tobytes() and x_u.tobytes() == want_u.tobytes()
    assert np.isnan(x_l).any() and np.isnan(x_u).any()


@pytest.mark.parametrize("backend", ["piqp", "riccati"])
def test_the_backends_race_follows_the_clarabel_race(track, backend):
    """The ground-truth RTI race (no noise, 1.5 s) with PIQP, or with the Riccati interior point on
    the stage form, stays within 3 mm of Clarabel's, with no failed solve: the QP solver is a
    backend, not a different controller."""
    if backend == "riccati":
        pytest.importorskip("numba")
    runs = {}
    for qp_solver in ("clarabel", backend):
        mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=20, solver="rti", slip_max=0.4, qp_solver=qp_solver)
        run = exp.simulate_race(track, TIRES, mpcc, alpha, laps=1, seed=0, noise=False, time_limit=1.5)
        assert run["final_solve_stats"][2] == 0
        runs[qp_solver] = run
    a, b = runs["clarabel"]["state"], runs[backend]["state"]
    n = min(len(a), len(b))
    assert n > 150
    gap = np.max(np.hypot(a[:n, 0] - b[:n, 0], a[:n, 1] - b[:n, 1]))
    assert gap < 3e-3  # measured 1.3 mm: the two answers differ within the QP tolerances


def test_piqp_needs_the_deviation_form_and_the_package(track, monkeypatch):
    with pytest.raises(ValueError, match="deviation"):
        MpccSettings.make(solver="rti", qp_solver="piqp", rti_deviation=False)
    with pytest.raises(ValueError, match="rti solver"):
        RaceConfig(solver="snopt", qp_solver="piqp")
    with pytest.raises(ValueError, match="unknown QP solver"):
        RaceConfig(solver="rti", qp_solver="qpoases")
    monkeypatch.setattr(sparse_qp, "piqp_available", lambda: False)
    with pytest.raises(RuntimeError, match="pip install piqp"):
        ground_truth_mpcc(track, TIRES, horizon=5, solver="rti", qp_solver="piqp")


@pytest.mark.parametrize("qp_solver", ["piqp", "riccati"])
def test_a_qp_the_backend_refuses_is_a_failed_solve_not_a_crash(track, monkeypatch, qp_solver):
    """Data the backend cannot solve (here: a non-finite objective) give a failed solve, reported
    (the controller then falls back on its plan), and the next QP is solved again: PIQP on the
    sparse QP and the Riccati interior point on its stage form alike."""
    if qp_solver == "riccati":
        pytest.importorskip("numba")
    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=8, solver="rti", qp_solver=qp_solver)
    qp = mpcc.strategy.direct
    assemble = qp.assemble

    def broken(zbar):
        data = assemble(zbar)
        data["q"][0] = np.nan
        return data

    values = qp._deviation_values

    def broken_values(zbar, layout, out):  # the compiled stage path's values (x_l, x_u, b, h_l, h_u, q, ...)
        const = values(zbar, layout, out)
        out[5][0] = np.nan
        return const

    x0 = np.array([0.15, -1.05, 0.0, 0.05, 0.0, 0.0])
    sol, z = mpcc.solve(x0, alpha)
    assert sol.success
    good = mpcc.shift(z)
    monkeypatch.setattr(qp, "assemble", broken)
    monkeypatch.setattr(qp, "_deviation_values", broken_values)
    bad, _ = mpcc.solve(x0, alpha, good)
    assert not bad.success
    monkeypatch.setattr(qp, "assemble", assemble)
    monkeypatch.setattr(qp, "_deviation_values", values)
    again, _ = mpcc.solve(x0, alpha, good)
    assert again.success
