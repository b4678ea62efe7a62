"""The RTI QP in stage form (``control/mpcc/stage_qp.py``) and its Riccati interior point
(``control/mpcc/riccati_ip.py``): the stage form is the sparse QP (its cost, rows and dynamics
evaluated both ways at random points), the Riccati step is the dense KKT solution, the interior
point reaches Clarabel's optimum on random stage problems and on the MPCC's QPs (its race against
Clarabel's, and a QP it refuses, are in ``test_sparse_qp.py`` with PIQP's)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from pydrake.solvers import ClarabelSolver, MathematicalProgram  # noqa: E402

from metampc_drake.control.mpcc import MpccSettings  # noqa: E402
from metampc_drake.compiled import riccati_ip as ip  # noqa: E402
from metampc_drake.models.track import Track  # noqa: E402
from qp_cases import perturbed, prepared, tight_clarabel  # noqa: E402

RICCATI = dict(qp_solver="riccati", solver_options={"tol": 1e-9, "gap_tol": 1e-9, "max_iter": 80})


@pytest.fixture(scope="module")
def paper_track():
    return Track.paper()


def _stage_point(stage, x):
    """The stage variables (yz, ye) of the program's variables ``x`` (every copy of u_k, v_s,k set)."""
    lay, m, N = stage._layout, stage._maps, stage.program.N
    yz = np.zeros((N + 1, ip.NZ))
    for v in np.flatnonzero(lay.core):
        for k, loc in lay.member[v].items():
            yz[k, loc] = x[v]
    return yz, x[m["slacks"]]


def _stage_values(args, yz, ye):
    """Cost, one-sided row values and dynamics residuals of the stage problem ``args`` at (yz, ye)."""
    Hz, gz, He, ge, _, _, _, A, B, c, _, cidx, cval, cnnz, cstage, _, _, cf = args
    cost = sum(0.5 * yz[k] @ Hz[k] @ yz[k] + gz[k] @ yz[k] for k in range(len(Hz))) + np.sum(0.5 * He * ye ** 2 + ge * ye)
    rows = np.array([sum(cval[j, a] * (yz[cstage[j], i] if i < ip.NZ else ye[i - ip.NZ])
                         for a, i in enumerate(cidx[j, :cnnz[j]])) - cf[j] for j in range(len(cf))])
    dyn = np.array([A[k] @ yz[k, :ip.NX] + B[k] @ yz[k, ip.NX:] + c[k] - yz[k + 1, :ip.NX] for k in range(len(A))])
    return cost, rows, dyn


def test_stage_form_is_the_sparse_qp(paper_track):
    """At random points the stage form has the sparse QP's cost (up to the pinned variables' constant
    linear terms), the same one-sided row values (the finite sides of G's rows and of the free
    variables' bounds) and, as dynamics residuals, its transition rows' residuals; every stage's
    Hessian is positive semidefinite (the split of the rate costs)."""
    mpcc, alpha, z = prepared(paper_track, **RICCATI)
    p, stage = mpcc.program, mpcc.strategy.direct
    rng = np.random.default_rng(3)
    zbar = perturbed(p, z, rng)
    qp = stage.assemble(zbar)
    args = stage.stage_problem(qp)
    m = stage._maps
    A = qp["A"].toarray()
    pinned_rows = np.flatnonzero((A != 0).sum(axis=1) == 1)
    trans_rows = np.flatnonzero((A != 0).sum(axis=1) > 1)
    pinned_vars = A[pinned_rows].nonzero()[1]
    U = qp["P"].toarray()
    P = U + U.T - np.diag(np.diag(U))
    G = qp["G"].toarray()
    for trial in range(3):
        x = rng.normal(size=p.num_vars)
        x[pinned_vars] = qp["b"][pinned_rows]
        cost, rows, dyn = _stage_values(args, *_stage_point(stage, x))
        free = np.setdiff1d(np.arange(p.num_vars), pinned_vars)
        q = qp["q"]
        assert cost + q[pinned_vars] @ x[pinned_vars] == pytest.approx(0.5 * x @ P @ x + q @ x, rel=1e-12, abs=1e-12)
        g, xl, xu = G @ x, qp["x_l"][free], qp["x_u"][free]
        expect = np.concatenate([(g - qp["h_l"])[np.isfinite(qp["h_l"])], (qp["h_u"] - g)[np.isfinite(qp["h_u"])],
                                 (x[free] - xl)[np.isfinite(xl)], (xu - x[free])[np.isfinite(xu)]])
        np.testing.assert_allclose(np.sort(rows), np.sort(expect), rtol=0, atol=1e-12)
        residual = (A @ x - qp["b"])[trans_rows]
        np.testing.assert_allclose(np.sort(-dyn[:, :7].ravel()), np.sort(residual), rtol=0, atol=1e-12)
        assert not dyn[:, 7:].any()  # s_{k+1}[7:] = w_k holds for the copies
    assert min(np.linalg.eigvalsh(Hk).min() for Hk in args[0]) > -1e-9
    assert m["ne"] == 2 * p.N + p.N + 5 * p.N  # slip, band and step slacks


def _random_ocp(rng, N=6, rows=True):
    """A random stage problem of the kernel's sizes: convex stage costs, stable-ish transitions
    (A_k zero beyond NA, B_k's last rows the identity), box rows on inputs and one state, and per
    stage a soft bound with one slack."""
    NX, NW, NZ, NA = ip.NX, ip.NW, ip.NZ, ip.NA
    Hz = np.zeros((N + 1, NZ, NZ))
    for k in range(N + 1):
        M = rng.normal(size=(NZ, NZ))
        Hz[k] = M @ M.T / NZ + 0.1 * np.eye(NZ)
    Hz[N, NX:, :] = Hz[N, :, NX:] = 0.0
    gz = rng.normal(size=(N + 1, NZ))
    gz[N, NX:] = 0.0
    A = np.zeros((N, NX, NX))
    A[:, :NA, :NA] = np.eye(NA) + 0.1 * rng.normal(size=(N, NA, NA))
    B = np.zeros((N, NX, NW))
    B[:, :NA] = 0.3 * rng.normal(size=(N, NA, NW))
    B[:, NA:] = np.eye(NW)
    c = 0.1 * rng.normal(size=(N, NX))
    c[:, NA:] = 0.0
    s0 = rng.normal(size=NX)
    # rows: |w_k| ≤ 0.3 (boxes), and x_k[0] + x_k[1] ≤ 0.2 + ε_k, ε_k ≥ 0 (soft, one slack per stage)
    cidx, cval, cstage, cf, cnnz, cslack, cvpos = [], [], [], [], [], [], []
    def row(k, entries, f, slack=-1, vpos=()):
        cidx.append([i for i, _ in entries] + [0] * (12 - len(entries)))
        cval.append([v for _, v in entries] + [0.0] * (12 - len(entries)))
        cvpos.append(list(vpos) + [-1] * (12 - len(vpos)))
        cstage.append(k), cf.append(f), cnnz.append(len(entries)), cslack.append(max(slack, 0))
    ne = N if rows else 0
    if rows:
        for k in range(N):
            for i in range(NX, NZ):
                row(k, [(i, 1.0)], -0.3)
                row(k, [(i, -1.0)], -0.3)
        for k in range(1, N + 1):
            e = k - 1
            row(k, [(0, -1.0), (1, -1.0), (NZ + e, 1.0)], -0.2, e, (0, 1))
            row(k, [(NZ + e, 1.0)], 0.0, e)
    He = 2.0 * np.ones(ne)
    ge = np.ones(ne)
    estage = np.arange(1, ne + 1, dtype=np.int64)
    sup = np.tile(np.array([0, 1], dtype=np.int64), (ne, 1)) if ne else np.zeros((0, 2), dtype=np.int64)
    nsup = np.full(ne, 2, dtype=np.int64)
    table = lambda v, dtype: np.array(v, dtype=dtype).reshape(-1, 12)  # noqa: E731
    cidx_a, cval_a, cvpos_a = table(cidx, np.int64), table(cval, float), table(cvpos, np.int64)
    return (Hz, gz, He, ge, estage, sup, nsup, A, B, c, s0, cidx_a, cval_a, np.array(cnnz, dtype=np.int64),
            np.array(cstage, dtype=np.int64), cvpos_a, np.array(cslack, dtype=np.int64), np.array(cf, dtype=float))


def _dense(args):
    """The stage problem as one dense QP over [z_0 … z_N, ε] with s_0 and w_N pinned:
    (H, g, Aeq, beq, D, f) for min ½yᵀHy + gᵀy s.t. Aeq y = beq, D y ≥ f."""
    Hz, gz, He, ge, estage, _, _, A, B, c, s0, cidx, cval, cnnz, cstage, _, _, cf = args
    NX, NZ = ip.NX, ip.NZ
    N, ne = len(A), len(He)
    n = (N + 1) * NZ + ne
    H, g = np.zeros((n, n)), np.zeros(n)
    for k in range(N + 1):
        H[k * NZ:(k + 1) * NZ, k * NZ:(k + 1) * NZ] = Hz[k]
        g[k * NZ:(k + 1) * NZ] = gz[k]
    H[(N + 1) * NZ:, (N + 1) * NZ:] = np.diag(He)
    g[(N + 1) * NZ:] = ge
    eq, beq = [], []
    for i in range(NX):  # s_0 pinned
        r = np.zeros(n)
        r[i] = 1.0
        eq.append(r), beq.append(s0[i])
    for i in range(NX, NZ):  # no input at stage N
        r = np.zeros(n)
        r[N * NZ + i] = 1.0
        eq.append(r), beq.append(0.0)
    for k in range(N):
        for i in range(NX):
            r = np.zeros(n)
            r[k * NZ:k * NZ + NX] = A[k, i]
            r[k * NZ + NX:(k + 1) * NZ] = B[k, i]
            r[(k + 1) * NZ + i] = -1.0
            eq.append(r), beq.append(-c[k, i])
    D = np.zeros((len(cf), n))
    for j in range(len(cf)):
        for a in range(cnnz[j]):
            i = cidx[j, a]
            D[j, cstage[j] * NZ + i if i < NZ else (N + 1) * NZ + i - NZ] += cval[j, a]
    return H, g, np.array(eq), np.array(beq), D, np.asarray(cf)


def _unpack(yz, ye):
    return np.concatenate([yz.ravel(), ye])


def _cold(args):
    """The interior point's cold start (no multipliers) and the buffer for its multipliers."""
    return np.empty(0), np.empty(len(args[17]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_riccati_step_is_the_kkt_solution(seed):
    """Without rows the problem is an equality-constrained QP: one Riccati step from the start gives
    the dense KKT system's solution (numpy's solve), and the next iteration stops."""
    args = _random_ocp(np.random.default_rng(seed), rows=False)
    H, g, Aeq, beq, _, _ = _dense(args)
    n, me = len(g), len(beq)
    K = np.block([[H, Aeq.T], [Aeq, np.zeros((me, me))]])
    y_ref = np.linalg.solve(K, np.concatenate([-g, beq]))[:n]
    N = len(args[7])
    yz, ye = np.empty((N + 1, ip.NZ)), np.empty(0)
    it, status = ip.solve(*args, 1e-10, 1e-10, 10, yz, ye, *_cold(args))
    assert status == 0 and it == 1
    np.testing.assert_allclose(_unpack(yz, ye), y_ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_interior_point_reaches_clarabels_optimum(seed):
    """With box rows and soft rows (a slack each), the interior point's answer is Clarabel's (tight
    tolerances, through Drake) on the same dense QP."""
    args = _random_ocp(np.random.default_rng(seed))
    H, g, Aeq, beq, D, f = _dense(args)
    prog = MathematicalProgram()
    y = prog.NewContinuousVariables(len(g), "y")
    prog.AddQuadraticCost(H, g, y, is_convex=True)
    prog.AddLinearEqualityConstraint(Aeq, beq, y)
    prog.AddLinearConstraint(D, f, np.full(len(f), np.inf), y)
    ref = ClarabelSolver().Solve(prog, None, tight_clarabel())
    assert ref.is_success()
    N, ne = len(args[7]), len(args[2])
    yz, ye = np.empty((N + 1, ip.NZ)), np.empty(ne)
    it, status = ip.solve(*args, 1e-10, 1e-10, 60, yz, ye, *_cold(args))
    assert status == 0
    sol = _unpack(yz, ye)
    np.testing.assert_allclose(sol, ref.GetSolution(y), rtol=0, atol=1e-6)
    assert np.min(D @ sol - f) > -1e-9
    assert 0.5 * sol @ H @ sol + g @ sol == pytest.approx(ref.get_optimal_cost(), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_warm_start_from_the_multipliers_reaches_the_cold_starts_optimum(seed):
    """The multipliers the interior point returns are complementary to its rows (λ ≥ 0, λ_j·(Dy − f)_j
    ≈ 0); started from them on a perturbed problem (the next QP of an RTI step), it reaches the
    optimum its cold start reaches."""
    rng = np.random.default_rng(seed)
    args = _random_ocp(rng)
    H, g, Aeq, beq, D, f = _dense(args)
    N, ne = len(args[7]), len(args[2])
    yz, ye = np.empty((N + 1, ip.NZ)), np.empty(ne)
    lam = np.empty(len(f))
    assert ip.solve(*args, 1e-10, 1e-10, 60, yz, ye, np.empty(0), lam)[1] == 0
    y = _unpack(yz, ye)
    assert lam.min() >= 0.0 and np.abs(lam * (D @ y - f)).max() < 1e-8
    assert (lam > 1e-3).any()  # some rows are active
    moved = list(args)
    moved[1] = args[1] + 0.05 * rng.standard_normal(args[1].shape)  # the stage gradients gz
    answers, iterations = [], []
    for start in (np.empty(0), lam):
        yz2, ye2 = np.empty_like(yz), np.empty_like(ye)
        it, status = ip.solve(*moved, 1e-10, 1e-10, 60, yz2, ye2, start, np.empty(len(f)))
        assert status == 0
        answers.append(_unpack(yz2, ye2))
    np.testing.assert_allclose(answers[1], answers[0], rtol=0, atol=1e-7)
    assert np.abs(answers[0] - y).max() > 1e-4  # the problem did move


def test_a_warm_mpcc_qp_is_the_cold_one_to_its_tolerance(paper_track):
    """On the MPCC's QP about a perturbed plan, a QP warm-started from the multipliers of the QP
    before (about the first QP's plan, as an RTI step's second QP) has the cold start's answer to the
    solver's tolerance, in fewer iterations here; after a failed QP there is nothing to start from,
    and the answer is the cold start's to the bit."""
    mpcc, alpha, z = prepared(paper_track, **RICCATI)
    p, stage = mpcc.program, mpcc.strategy.direct
    zbar = perturbed(p, z, np.random.default_rng(3))
    first = stage.solve(zbar)
    assert first.is_success()
    z1 = zbar + first.GetSolution()
    p.linearize_dynamics(z1)
    answers, iterations = {}, {}
    for warm in (False, True):
        stage.solve(zbar) if warm else None  # the QP before: its multipliers
        r = stage.solve(z1, warm=warm)
        assert r.is_success()
        answers[warm], iterations[warm] = r.GetSolution(), stage.iterations
    np.testing.assert_allclose(answers[True], answers[False], rtol=0, atol=1e-4)
    assert iterations[True] < iterations[False]
    stage._multipliers = None  # as after a failed QP
    assert stage.solve(z1, warm=True).GetSolution().tobytes() == answers[False].tobytes()


def test_riccati_solves_the_mpcc_qp_to_clarabels_optimum(paper_track):
    """On the MPCC's QP about perturbed plans, the Riccati answer satisfies every constraint of the
    Drake program and has Clarabel's optimal value (tight tolerances, the QP Drake holds)."""
    mpcc, alpha, z = prepared(paper_track, **RICCATI)
    p, stage = mpcc.program, mpcc.strategy.direct
    rng = np.random.default_rng(0)
    clarabel, options = ClarabelSolver(), tight_clarabel()
    for trial in range(3):
        zbar = perturbed(p, z, rng)
        result = stage.solve(zbar)
        assert result.is_success()
        delta = result.GetSolution()
        p.write_deviation(zbar)
        assert p.prog.CheckSatisfied(p.prog.GetAllConstraints(), delta, 1e-7)
        ref = clarabel.Solve(p.prog, np.zeros(p.num_vars), options)
        assert ref.is_success()
        assert result.get_optimal_cost() == pytest.approx(ref.get_optimal_cost(), rel=1e-7, abs=1e-8)


def test_riccati_needs_the_deviation_form_and_soft_steps():
    with pytest.raises(ValueError, match="deviation"):
        MpccSettings.make(solver="rti", qp_solver="riccati", rti_deviation=False)
    with pytest.raises(ValueError, match="soft step"):
        MpccSettings.make(solver="rti", qp_solver="riccati", rti_soft_steps=False)



def test_controllers_of_one_structure_share_the_stage_maps(paper_track):
    """The stage maps are built once per pattern and process: a second controller of the same
    structure finds them (and solves as the first did), one of another structure (no slip bound:
    no slip slacks) gets its own."""
    a, _, za = prepared(paper_track, **RICCATI)
    b, _, zb = prepared(paper_track, **RICCATI)
    assert a.strategy.direct._maps is b.strategy.direct._maps
    np.testing.assert_array_equal(za, zb)
    c, _, _ = prepared(paper_track, **dict(RICCATI, slip_max=None))
    assert c.strategy.direct._maps is not a.strategy.direct._maps
    assert c.strategy.direct._maps["ne"] == a.strategy.direct._maps["ne"] - 2 * a.program.N


def test_the_slip_rows_keep_only_their_jacobians_support(paper_track):
    """The stage form drops a slip row's structural zeros (the columns outside the program's
    ``slip_row_support``): each stage's slip rows hold only v_x, v_y, ω (and δ at the front) and
    their own slack; a QP in which such an entry is not zero is refused (a failed solve), not
    solved without it."""
    from pydrake.solvers import SolutionResult
    mpcc, alpha, z = prepared(paper_track, **RICCATI)
    p, stage = mpcc.program, mpcc.strategy.direct
    zbar = p.embed(z)
    args = stage.stage_problem(stage.assemble(zbar))
    cidx, cnnz = args[11], args[13]
    slip_slacks = {e for e, v in enumerate(stage._maps["slacks"]) if v in set(p.islip.tolist())}
    soft = [j for j in range(len(cnnz)) if cnnz[j] > 1 and cidx[j, cnnz[j] - 1] - ip.NZ in slip_slacks]
    assert len(soft) == 4 * p.N  # both sides of the front and rear rows of every stage
    kept = {tuple(sorted(cidx[j, :cnnz[j] - 1].tolist())) for j in soft}
    assert kept == {(3, 4, 5, 11), (3, 4, 5)}  # [v_x, v_y, ω] and δ_k (stage input 1) at the front
    assert stage.solve(zbar).is_success()
    A, lb, ub = p.slip_data
    A[3, 0, 0] = 1e-3  # X_3 in stage 3's front slip row: outside the support
    with pytest.raises(ValueError, match="rows are not those"):
        stage._stage_problem_compiled(zbar)
    assert stage.solve(zbar).get_solution_result() == SolutionResult.kSolverSpecificError
    assert stage._maps is None  # and by the general path, from new maps:
    with pytest.raises(ValueError, match="rows are not those"):
        stage.stage_problem(stage.assemble(zbar))


def test_a_row_whose_slack_is_not_last_is_refused_not_misread():
    """The interior point addresses a row's slack as its last entry: the same problem with one
    soft row's entries reordered (slack first) stops with a breakdown instead of a wrong answer,
    and with the stage entries reordered among themselves it has the same solution."""
    args = list(_random_ocp(np.random.default_rng(0)))
    cidx, cval, cvpos, cnnz = (a.copy() for a in (args[11], args[12], args[15], args[13]))
    N, ne = len(args[7]), len(args[2])
    j = int(np.flatnonzero(cnnz == 3)[0])  # a soft row: two stage entries, then its slack
    yz, ye = np.empty((N + 1, ip.NZ)), np.empty(ne)
    assert ip.solve(*args, 1e-10, 1e-10, 60, yz, ye, *_cold(args))[1] == 0
    ref = _unpack(yz, ye)
    for order, status in (([2, 0, 1], 2), ([1, 0, 2], 0)):
        a = list(args)
        a[11], a[12], a[15] = cidx.copy(), cval.copy(), cvpos.copy()
        a[11][j, :3], a[12][j, :3], a[15][j, :3] = cidx[j, order], cval[j, order], cvpos[j, order]
        it, st = ip.solve(*a, 1e-10, 1e-10, 60, yz, ye, *_cold(a))
        assert st == status
        if status == 0:
            np.testing.assert_allclose(_unpack(yz, ye), ref, rtol=0, atol=1e-9)


def test_the_compiled_stage_path_is_the_general_one_bit_for_bit(paper_track):
    """After its first QP, StageQp writes each stage problem by two kernels (``deviation_values``,
    ``stage_arrays``) into reused buffers: at perturbed points every argument of the interior point
    and the solve's answer equal the general path's (assemble, then stage_problem) to the byte; a QP
    with other one-sided rows (a bound made infinite) takes the general path and is then reused."""
    from metampc_drake.control.mpcc.stage_qp import StageQp
    mpcc, alpha, z = prepared(paper_track, **RICCATI)
    stage = StageQp(mpcc.program, mpcc.strategy.options_dict)
    rng = np.random.default_rng(4)
    stage.stage_problem(stage.assemble(z))  # the general path sets the pattern and rows up
    served = 0
    for t in range(6):
        zbar = perturbed(mpcc.program, z, rng)
        if t == 3:  # another one-sided structure: a finite bound made infinite
            box = mpcc.program.delta_box
            box.set(np.full(box.lb.shape, -np.inf), box.ub)
        fast = stage._stage_problem_compiled(zbar)
        served += fast is not None
        got = None if fast is None else [np.array(a, copy=True) if isinstance(a, np.ndarray) else a for a in fast[0]]
        want = stage.stage_problem(stage.assemble(zbar))
        if fast is not None:
            assert len(got) == len(want)
            for i, (a, b) in enumerate(zip(got, want)):
                assert a.shape == b.shape and a.tobytes() == b.tobytes(), i
            assert fast[1]["b"].tobytes() == stage.assemble(zbar)["b"].tobytes()
        else:
            assert t == 3
        reused = stage.solve(zbar).GetSolution().copy()  # by the kernels (the rows are set up now)
        stage._fast = None
        assert stage.solve(zbar).GetSolution().tobytes() == reused.tobytes()  # by the general path
    assert served == 5
