"""The Riccati interior point (``compiled/riccati_ip.py``) on random stage problems: the Riccati
step is the dense KKT solution (numpy's), the interior point reaches Clarabel's optimum (tight
tolerances, through Drake) on the same dense QP, and a warm start from its multipliers reaches the
cold start's optimum.  The MPCC's QPs and the solver interface are tested in ``test_qp.py``."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from pydrake.solvers import ClarabelSolver, MathematicalProgram  # noqa: E402

from metampc_drake.compiled import riccati_ip as ip  # noqa: E402
from qp_cases import tight_clarabel  # noqa: E402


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
    answers = []
    for start in (np.empty(0), lam):
        yz2, ye2 = np.empty_like(yz), np.empty_like(ye)
        it, status = ip.solve(*moved, 1e-10, 1e-10, 60, yz2, ye2, start, np.empty(len(f)))
        assert status == 0
        answers.append(_unpack(yz2, ye2))
    np.testing.assert_allclose(answers[1], answers[0], rtol=0, atol=1e-7)
    assert np.abs(answers[0] - y).max() > 1e-4  # the problem did move
