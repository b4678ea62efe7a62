"""A primal-dual interior point for the MPCC's RTI QP in stage form, its Newton steps by a Riccati
recursion (numba; docs/mpcc.md, "QP solvers").

The problem (a :class:`~metampc_drake.control.qp.StageQp` of 10 states and 3 inputs, the MPCC's)::

    min  Σ_k ½ z_kᵀ H_k z_k + g_kᵀ z_k + Σ_e ½ h_e ε_e² + c_e ε_e
    s.t. s_{k+1} = A_k s_k + B_k w_k + c_k  (k < N),   s_0 fixed,
         d_jᵀ y_{k(j)} ≥ f_j                (one-sided rows j)

with z_k = [s_k, w_k] the stage's NX = 10 states and NW = 3 inputs (none at k = N), ε the slacks
(each row holds at most one, so the slacks have a diagonal Newton block) and y_k = [z_k, ε of stage k].
A row stores its entries as (index, value): index < NZ a stage variable, ≥ NZ the slack index − NZ
(a row's slack, if any, its last entry); ``sup[e]`` are the stage variables of slack e's rows and
``vpos`` each entry's place in them.  The loops over rows address y flat, y = [yz.ravel(), ye],
through each entry's place in it (``_flat_rows``, once per solve): no branch or call per entry.

Mehrotra's predictor–corrector (Nocedal & Wright, *Numerical Optimization*, Alg. 16.4, with the
rows' slacks t = Dy − f ≥ 0 and multipliers λ ≥ 0): each iteration eliminates t, λ and then ε
(a rank-one update of H_k per slack), factorizes the equality-constrained stage problem by the
Riccati recursion (the Cholesky factor of R + BᵀPB, K = L⁻¹(S + BᵀPA), P) and solves it twice,
for the affine and the centred step.  Stops when the stationarity, row and dynamics residuals are
below ``tol`` (∞-norm; the stationarity residual relative to 1 + the largest of its terms Hy, g,
Dᵀλ, Eᵀν, as PIQP's test, since it cannot fall below their round-off) and the complementarity tᵀλ
below ``gap_tol``.  The dynamics never depend
on the states ≥ NA (the previous inputs), which the loops skip.
"""

import numpy as np
import numba as nb

__all__ = ["NZ", "NX", "NW", "NA", "solve"]

NX, NW = 10, 3  #: stage states [x, θ, u_prev, v_s,prev] and inputs [T, δ, v_s]
NZ = NX + NW
NA = 7  #: A_k[:, NA:] = 0 and A_k[NA:, :] = 0: the dynamics act on the first NA states only
#: the rows' slacks and multipliers at the start: t = max(Dy − f, T0), λ = L0 (t·λ = 1; the
#: choice was measured when the interior point was written: git log -p benchmarks/README.md)
T0, L0 = 0.1, 10.0
#: a warm start from the multipliers λ' of a QP of the same rows (the RTI's next QP of one control
#: step): t = max(Dy − f, T_WARM), λ = max(λ', L_WARM) (measured with the warm start: git history)
T_WARM, L_WARM = 1e-4, 1e-2


@nb.njit(cache=True)
def _factor(Hr, A, B, N, Ls, Ks, Ps, PA, PB, M):
    """The Riccati recursion of the condensed stage Hessians Hr = [Q Sᵀ; S R] backwards from
    P_N = Q_N: per stage L (Cholesky of R + BᵀPB), K = L⁻¹(S + BᵀPA) and P_k = Q + AᵀPA − KᵀK.
    False if a pivot is not positive."""
    P = Ps[N]
    for i in range(NX):
        for j in range(NX):
            P[i, j] = Hr[N, i, j]
    for k in range(N - 1, -1, -1):
        P = Ps[k + 1]
        Ak, Bk = A[k], B[k]
        for i in range(NX):
            for j in range(NA):
                s = 0.0
                for l in range(NA):
                    s += P[i, l] * Ak[l, j]
                PA[i, j] = s
            for j in range(NW):
                s = 0.0
                for l in range(NX):
                    s += P[i, l] * Bk[l, j]
                PB[i, j] = s
        for i in range(NX):
            for j in range(i + 1):
                s = Hr[k, i, j]
                if i < NA and j < NA:
                    for l in range(NA):
                        s += Ak[l, i] * PA[l, j]
                M[i, j] = s
        for i in range(NW):
            for j in range(NX):
                s = Hr[k, NX + i, j]
                if j < NA:
                    for l in range(NX):
                        s += Bk[l, i] * PA[l, j]
                M[NX + i, j] = s
            for j in range(i + 1):
                s = Hr[k, NX + i, NX + j]
                for l in range(NX):
                    s += Bk[l, i] * PB[l, j]
                M[NX + i, NX + j] = s
        L = Ls[k]
        K = Ks[k]
        for j in range(NW):
            s = M[NX + j, NX + j]
            for l in range(j):
                s -= L[j, l] * L[j, l]
            if not s > 0.0:
                return False
            d = np.sqrt(s)
            L[j, j] = d
            for i in range(j + 1, NW):
                s = M[NX + i, NX + j]
                for l in range(j):
                    s -= L[i, l] * L[j, l]
                L[i, j] = s / d
        for c in range(NX):
            for i in range(NW):
                s = M[NX + i, c]
                for j in range(i):
                    s -= L[i, j] * K[j, c]
                K[i, c] = s / L[i, i]
        Pk = Ps[k]
        for i in range(NX):
            for j in range(i + 1):
                s = M[i, j]
                for l in range(NW):
                    s -= K[l, i] * K[l, j]
                Pk[i, j] = s
                Pk[j, i] = s
    return True


@nb.njit(cache=True)
def _solve(gr, A, B, rdyn, N, Ls, Ks, Ps, dz, nu, ps, kv):
    """The step dz of the factorized equality-constrained stage problem with gradient gr and
    dynamics residual rdyn (Δs_{k+1} = AΔs_k + BΔw_k + rdyn_k, Δs_0 = 0), and the dynamics'
    multipliers nu_k = P_k Δs_k + p_k (k ≥ 1): the value function's gradient."""
    for i in range(NX):
        ps[N, i] = gr[N, i]
    Pc = np.empty(NX)
    rh = np.empty(NW)
    t = np.empty(NW)
    for k in range(N - 1, -1, -1):
        P = Ps[k + 1]
        for i in range(NX):
            s = ps[k + 1, i]
            for l in range(NX):
                s += P[i, l] * rdyn[k, l]
            Pc[i] = s
        for i in range(NW):
            s = gr[k, NX + i]
            for l in range(NX):
                s += B[k, l, i] * Pc[l]
            rh[i] = s
        L = Ls[k]
        for i in range(NW):
            s = rh[i]
            for j in range(i):
                s -= L[i, j] * kv[k, j]
            kv[k, i] = s / L[i, i]
        K = Ks[k]
        for i in range(NX):
            s = gr[k, i]
            if i < NA:
                for l in range(NA):
                    s += A[k, l, i] * Pc[l]
            for l in range(NW):
                s -= K[l, i] * kv[k, l]
            ps[k, i] = s
    for i in range(NX):
        dz[0, i] = 0.0
    for k in range(N):
        for i in range(NW):
            s = kv[k, i]
            for l in range(NX):
                s += Ks[k, i, l] * dz[k, l]
            t[i] = s
        L = Ls[k]
        for i in range(NW - 1, -1, -1):
            s = t[i]
            for j in range(i + 1, NW):
                s -= L[j, i] * t[j]
            t[i] = s / L[i, i]
        for i in range(NW):
            dz[k, NX + i] = -t[i]
        for i in range(NX):
            s = rdyn[k, i]
            if i < NA:
                for l in range(NA):
                    s += A[k, i, l] * dz[k, l]
            for l in range(NW):
                s += B[k, i, l] * dz[k, NX + l]
            dz[k + 1, i] = s
        P = Ps[k + 1]
        for i in range(NX):
            s = ps[k + 1, i]
            for l in range(NX):
                s += P[i, l] * dz[k + 1, l]
            nu[k + 1, i] = s
    for i in range(NW):
        dz[N, NX + i] = 0.0


@nb.njit(cache=True)
def _flat_rows(cidx, cnnz, cstage, N, cflat, cnz):
    """Each entry's place in the flat y = [yz.ravel(), ye] (``cflat``) and each row's number of
    stage entries (``cnz``); False unless a row's slack, if any, is its last entry."""
    nzf = (N + 1) * NZ
    for j in range(cnnz.shape[0]):
        n = cnnz[j]
        cnz[j] = n
        for a in range(n):
            cc = cidx[j, a]
            if cc < NZ:
                if cnz[j] < n:
                    return False
                cflat[j, a] = cstage[j] * NZ + cc
            else:
                if a != n - 1:
                    return False
                cnz[j] = a
                cflat[j, a] = nzf + cc - NZ
    return True


@nb.njit(cache=True, inline="always")
def _row_dot(j, cflat, cval, cnnz, y):
    """Row j's value d_jᵀ y of the flat y."""
    s = 0.0
    for a in range(cnnz[j]):
        s += cval[j, a] * y[cflat[j, a]]
    return s


@nb.njit(cache=True)
def _residuals(Hz, gz, He, ge, A, B, c, cflat, cval, cnnz, cf, yz, ye, yflat, t, lam, nu, r0z, r0e, rp, rdyn, dlz,
               dle, dlflat):
    """r0 = Hy + g − D'λ (without E'ν), rp = Dy − f − t, rdyn; returns (‖r_d‖∞ with E'ν, the largest
    ∞-norm of its terms Hy, g, D'λ, E'ν, ‖rp‖∞, ‖rdyn‖∞, μ).  yz, ye are views of the flat
    ``yflat``, dlz, dle of ``dlflat``."""
    N = A.shape[0]
    m = cf.shape[0]
    scale = 0.0
    for k in range(N + 1):
        for i in range(NZ):
            s = 0.0
            for l in range(NZ):
                s += Hz[k, i, l] * yz[k, l]
            scale = max(scale, abs(s), abs(gz[k, i]))
            r0z[k, i] = s + gz[k, i]
            dlz[k, i] = 0.0
    for e in range(He.shape[0]):
        s = He[e] * ye[e]
        scale = max(scale, abs(s), abs(ge[e]))
        r0e[e] = s + ge[e]
        dle[e] = 0.0
    rpn = 0.0
    mu = 0.0
    for j in range(m):
        s = 0.0
        lj = lam[j]
        for a in range(cnnz[j]):
            f = cflat[j, a]
            v = cval[j, a]
            s += v * yflat[f]
            dlflat[f] += v * lj
        rp[j] = s - cf[j] - t[j]
        rpn = max(rpn, abs(rp[j]))
        mu += t[j] * lj
    for k in range(N + 1):
        for i in range(NZ):
            scale = max(scale, abs(dlz[k, i]))
            r0z[k, i] -= dlz[k, i]
    for e in range(He.shape[0]):
        scale = max(scale, abs(dle[e]))
        r0e[e] -= dle[e]
    rdn = 0.0
    for k in range(N):
        for i in range(NX):
            s = c[k, i] - yz[k + 1, i]
            for l in range(NA):
                s += A[k, i, l] * yz[k, l]
            for l in range(NW):
                s += B[k, i, l] * yz[k, NX + l]
            rdyn[k, i] = s
            rdn = max(rdn, abs(s))
    rd = 0.0
    for k in range(N + 1):
        lo = NX if k == 0 else 0
        hi = NX if k == N else NZ
        for i in range(lo, hi):
            en = 0.0
            if k < N:
                if i < NX:
                    if i < NA:
                        for l in range(NX):
                            en += A[k, l, i] * nu[k + 1, l]
                else:
                    for l in range(NX):
                        en += B[k, l, i - NX] * nu[k + 1, l]
            if i < NX and k > 0:
                en -= nu[k, i]
            scale = max(scale, abs(en))
            rd = max(rd, abs(r0z[k, i] + en))
    for e in range(He.shape[0]):
        rd = max(rd, abs(r0e[e]))
    return rd, scale, rpn, rdn, mu / max(m, 1)


@nb.njit(cache=True)
def _condense(Hz, He, cidx, cval, cnnz, cnz, cstage, cvpos, cslack, estage, sup, nsup, t, lam, Hr, hes, V):
    """Hr = H + DᵀΣD with the slacks eliminated (Σ = Λ/T): per slack its curvature hes, its
    coupling V with the stage variables of its rows, and Hr_k −= V Vᵀ / hes."""
    N1 = Hz.shape[0]
    for k in range(N1):
        for i in range(NZ):
            for l in range(NZ):
                Hr[k, i, l] = Hz[k, i, l]
    ne = He.shape[0]
    for e in range(ne):
        hes[e] = He[e]
        for i in range(nsup[e]):
            V[e, i] = 0.0
    for j in range(cnnz.shape[0]):
        k = cstage[j]
        sig = lam[j] / t[j]
        n = cnnz[j]
        nz = cnz[j]
        e = cslack[j]
        for a in range(nz):
            ca = cidx[j, a]
            va = cval[j, a] * sig
            for b in range(nz):
                Hr[k, ca, cidx[j, b]] += va * cval[j, b]
            if n > nz:
                V[e, cvpos[j, a]] += va * cval[j, nz]
        if n > nz:
            hes[e] += sig * cval[j, nz] * cval[j, nz]
    for e in range(ne):
        k = estage[e]
        h = hes[e]
        ns = nsup[e]
        for a in range(ns):
            va = V[e, a] / h
            ia = sup[e, a]
            for b in range(ns):
                Hr[k, ia, sup[e, b]] -= va * V[e, b]
    k = N1 - 1
    for i in range(NX, NZ):  # stage N has no input
        for l in range(NZ):
            Hr[k, i, l] = 0.0
            Hr[k, l, i] = 0.0
        Hr[k, i, i] = 1.0


@nb.njit(cache=True)
def _rhs(r0z, r0e, cflat, cval, cnnz, estage, sup, nsup, V, hes, t, lam, rc, rp, gr, gre, gflat):
    """The Newton step's gradient r0 + DᵀT⁻¹(rc + Λ rp) (gre for the slacks), with the slacks
    eliminated from the stage part gr (gr, gre: views of the flat ``gflat``)."""
    N1 = r0z.shape[0]
    for k in range(N1):
        for i in range(NZ):
            gr[k, i] = r0z[k, i]
    for e in range(r0e.shape[0]):
        gre[e] = r0e[e]
    for j in range(cnnz.shape[0]):
        w = (rc[j] + lam[j] * rp[j]) / t[j]
        for a in range(cnnz[j]):
            gflat[cflat[j, a]] += cval[j, a] * w
    for e in range(r0e.shape[0]):
        k = estage[e]
        f = gre[e] / hes[e]
        for a in range(nsup[e]):
            gr[k, sup[e, a]] -= V[e, a] * f


@nb.njit(cache=True)
def _recover(dz, gre, estage, sup, nsup, V, hes, cflat, cval, cnnz, dflat, t, lam, rc, rp, de, dt, dl):
    """The slacks' step de, the rows' slack and multiplier steps dt, dl, and the largest steps
    that keep t and λ nonnegative (inf when nothing blocks); dz, de: views of the flat ``dflat``."""
    for e in range(gre.shape[0]):
        k = estage[e]
        s = gre[e]
        for a in range(nsup[e]):
            s += V[e, a] * dz[k, sup[e, a]]
        de[e] = -s / hes[e]
    ap, ad = np.inf, np.inf
    for j in range(cnnz.shape[0]):
        d = _row_dot(j, cflat, cval, cnnz, dflat) + rp[j]
        dt[j] = d
        g = -(rc[j] + lam[j] * d) / t[j]
        dl[j] = g
        if d < 0.0:
            ap = min(ap, -t[j] / d)
        if g < 0.0:
            ad = min(ad, -lam[j] / g)
    return ap, ad


@nb.njit(cache=True)
def solve(stages, slacks, rows, options, out):
    """The problem of the module docstring, its arguments bundled: ``stages`` = (Hz, gz, A, B, c,
    s0) the stage Hessians, gradients, transitions and s_0; ``slacks`` = (He, ge, estage, sup, nsup)
    their curvatures, gradients, stages and supports; ``rows`` = (cidx, cval, cnnz, cstage, cvpos,
    cslack, cf) the rows d_j ≥ f_j; ``options`` = (tol, gap_tol, max_iter); ``out`` = (yz, ye, lam0,
    lam_out).  Its solution in yz (N+1, NZ) and ye, the rows' multipliers in lam_out, and
    (iterations, status: 0 solved, 1 iteration limit, 2 breakdown, non-finite data or a row whose
    slack is not its last entry).  Started from the multipliers lam0 of a QP of the same rows
    (T_WARM, L_WARM), or with an empty lam0 from T0, L0."""
    Hz, gz, A, B, c, s0 = stages
    He, ge, estage, sup, nsup = slacks
    cidx, cval, cnnz, cstage, cvpos, cslack, cf = rows
    tol, gap_tol, max_iter = options
    yz, ye, lam0, lam_out = out
    N = A.shape[0]
    ne = He.shape[0]
    m = cf.shape[0]
    yz[:, :] = 0.0
    ye[:] = 0.0
    nzf = (N + 1) * NZ
    cflat = np.empty_like(cidx)
    cnz = np.empty_like(cnnz)
    if not _flat_rows(cidx, cnnz, cstage, N, cflat, cnz):
        return 0, 2
    yflat = np.zeros(nzf + ne)  # the iterate; yzi, yei its views, copied to yz, ye at the end
    yzi = yflat[:nzf].reshape(N + 1, NZ)
    yei = yflat[nzf:]
    for i in range(NX):
        yzi[0, i] = s0[i]
    t = np.empty(m)
    lam = np.full(m, L0)
    warm = lam0.shape[0] == m and m > 0
    t_floor = T_WARM if warm else T0
    for j in range(m):
        t[j] = max(_row_dot(j, cflat, cval, cnnz, yflat) - cf[j], t_floor)
        if warm:
            lam[j] = max(lam0[j], L_WARM)
    nu = np.zeros((N + 1, NX))
    nu_new = np.zeros((N + 1, NX))
    Ls = np.zeros((N, NW, NW))
    Ks = np.zeros((N, NW, NX))
    Ps = np.zeros((N + 1, NX, NX))
    PA = np.empty((NX, NX))
    PB = np.empty((NX, NW))
    M = np.empty((NZ, NZ))
    ps = np.empty((N + 1, NX))
    kv = np.empty((N, NW))
    Hr = np.empty((N + 1, NZ, NZ))
    hes = np.empty(ne)
    V = np.zeros((ne, sup.shape[1]))
    r0z = np.empty((N + 1, NZ))
    r0e = np.empty(ne)
    dlflat = np.empty(nzf + ne)
    dlz = dlflat[:nzf].reshape(N + 1, NZ)
    dle = dlflat[nzf:]
    gflat = np.empty(nzf + ne)
    gr = gflat[:nzf].reshape(N + 1, NZ)
    gre = gflat[nzf:]
    rdyn = np.empty((N, NX))
    rp = np.empty(m)
    dflat = np.empty(nzf + ne)
    dz = dflat[:nzf].reshape(N + 1, NZ)
    de = dflat[nzf:]
    dt = np.empty(m)
    dl = np.empty(m)
    rc = np.empty(m)
    status = 1
    it = 0
    for it in range(max_iter + 1):
        rd, scale, rpn, rdn, mu = _residuals(Hz, gz, He, ge, A, B, c, cflat, cval, cnnz, cf, yzi, yei, yflat, t, lam,
                                             nu, r0z, r0e, rp, rdyn, dlz, dle, dlflat)
        if rd <= tol * (1.0 + scale) and rpn <= tol and rdn <= tol and mu * m <= gap_tol:
            status = 0
            break
        if not (np.isfinite(rd) and np.isfinite(rpn) and np.isfinite(rdn) and np.isfinite(mu)):
            status = 2
            break
        if it == max_iter:
            break
        _condense(Hz, He, cidx, cval, cnnz, cnz, cstage, cvpos, cslack, estage, sup, nsup, t, lam, Hr, hes, V)
        if not _factor(Hr, A, B, N, Ls, Ks, Ps, PA, PB, M):
            status = 2
            break
        for j in range(m):
            rc[j] = t[j] * lam[j]
        _rhs(r0z, r0e, cflat, cval, cnnz, estage, sup, nsup, V, hes, t, lam, rc, rp, gr, gre, gflat)
        _solve(gr, A, B, rdyn, N, Ls, Ks, Ps, dz, nu_new, ps, kv)
        ap, ad = _recover(dz, gre, estage, sup, nsup, V, hes, cflat, cval, cnnz, dflat, t, lam, rc, rp, de, dt, dl)
        ap, ad = min(1.0, ap), min(1.0, ad)
        mua = 0.0
        for j in range(m):
            mua += (t[j] + ap * dt[j]) * (lam[j] + ad * dl[j])
        mua /= max(m, 1)
        sigma = (mua / mu) ** 3 if mu > 0 else 0.0
        for j in range(m):
            rc[j] = t[j] * lam[j] + dt[j] * dl[j] - sigma * mu
        _rhs(r0z, r0e, cflat, cval, cnnz, estage, sup, nsup, V, hes, t, lam, rc, rp, gr, gre, gflat)
        _solve(gr, A, B, rdyn, N, Ls, Ks, Ps, dz, nu_new, ps, kv)
        ap, ad = _recover(dz, gre, estage, sup, nsup, V, hes, cflat, cval, cnnz, dflat, t, lam, rc, rp, de, dt, dl)
        ap, ad = min(1.0, 0.99 * ap), min(1.0, 0.99 * ad)
        for k in range(N + 1):
            for i in range(NZ):
                yzi[k, i] += ap * dz[k, i]
        for e in range(ne):
            yei[e] += ap * de[e]
        for j in range(m):
            t[j] += ap * dt[j]
            lam[j] += ad * dl[j]
        for k in range(1, N + 1):
            for i in range(NX):
                nu[k, i] += ad * (nu_new[k, i] - nu[k, i])
    yz[:, :] = yzi
    ye[:] = yei
    lam_out[:m] = lam
    return it, status
