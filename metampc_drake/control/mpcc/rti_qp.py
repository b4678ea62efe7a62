"""The MPCC's real-time-iteration QP, written directly in stage form (paper §4.2; docs/mpcc.md,
"RTI" and "The QP in stage form").

About an iterate z̄ the QP is in the deviation Δ = z − z̄ of the plan, with the dynamics
linearized there (``x_{k+1} = F(x̄_k, ū_k) + S_k Δ[x_k, u_k]``), the contouring and lag costs and
the band of the track linearized about the preparation's θ̄, the slip angles linearized about z̄,
and step bounds ``|Δu_k| ≤ step_u + ε``, ``|Δ(v_x, v_y, ω)_k| ≤ step_x + ε`` that keep the iterate
where the linearization holds.  Stage k's variables are

    s_k = [x_k (6), θ_k, u_{k−1} (2), v_θ,k−1]   (NX = 10 states; u_{−1} = u_prev pinned)
    w_k = [T_k, δ_k, v_θ,k]                      (NW = 3 inputs, k < N)

so that the rate costs and bounds, which couple u_k with u_{k−1}, are terms of one stage and every
stage's Hessian is positive semidefinite on its own.  The slacks (each in the rows of one stage)
are the band's σ_k, the slip slacks and the step slacks, each at ρ_1 ε + ρ_2 ε² (the track slack's
exact penalty).  :class:`RtiQp` holds what no QP changes and :meth:`RtiQp.build` writes one QP
(a :class:`~metampc_drake.control.qp.StageQp`) in a few array operations.
"""

from __future__ import annotations

import numpy as np

from ...models.race_car import SLIP_JACOBIAN_SUPPORT
from ..qp import StageQp, StageStructure
from .layout import PlanLayout
from .settings import MpccSettings

__all__ = ["RtiQp", "NX", "NW", "NZ", "NA"]

NX, NW = 10, 3
NZ = NX + NW
NA = 7  #: the dynamics act on x_k and θ_k; u_{k−1}, v_θ,k−1 are copies of the last inputs
#: stage variables
_X, _Y, _VX, _TH, _TP, _DP, _VSP, _T, _D, _VS = 0, 1, 3, 6, 7, 8, 9, 10, 11, 12
#: the slip angles' Jacobian support over [x, u] (front: v_x, v_y, ω, δ; rear: v_x, v_y, ω) and
#: those variables' places in a stage (δ, the 8th of [x, u], is stage variable _D)
_SLIP_SUPPORT = SLIP_JACOBIAN_SUPPORT
_SLIP_STAGE = tuple(tuple(_D if c == 7 else c for c in cols) for cols in SLIP_JACOBIAN_SUPPORT)
_CONTOUR = np.array([_X, _Y, _TH])  #: the contouring/lag cost's variables (X_k, Y_k, θ_k)
WIDTH = 5  #: the most entries of one row (a front slip row: 4 variables and its slack)


class RtiQp:
    """The RTI QP of ``settings`` over plans of ``layout``: its :attr:`structure` and the constant
    parts, and :meth:`build` (one QP about an iterate), :meth:`step` (the plan of a QP's answer),
    :meth:`cost` (the plan's cost under the QP's model)."""

    def __init__(self, settings: MpccSettings, layout: PlanLayout):
        s, L = settings, layout
        self.settings, self.layout = s, L
        N, w, b = s.horizon, s.weights, s.bounds
        if L.N != N:
            raise ValueError(f"the layout has {L.N} stages, the settings {N}")
        self.N, self.Ts = N, s.Ts
        self.slip = L.slip
        k_in, k_st = np.arange(N), np.arange(1, N + 1)
        # slacks, in blocks: band (stages 1..N), slip (0..N−1, front then rear), u-step (0..N−1), x-step (1..N)
        ne_slip = 2 * N if self.slip else 0
        self.e_band = np.arange(N)
        self.e_slip = N + np.arange(ne_slip).reshape(-1, 2) if self.slip else np.zeros((0, 2), dtype=np.int64)
        self.e_ustep = N + ne_slip + np.arange(2 * N).reshape(N, 2)
        self.e_xstep = 3 * N + ne_slip + np.arange(3 * N).reshape(N, 3)
        ne = 6 * N + ne_slip
        slack_stage = np.empty(ne, dtype=np.int64)
        slack_stage[self.e_band] = k_st
        if self.slip:
            slack_stage[self.e_slip] = k_in[:, None]
        slack_stage[self.e_ustep] = k_in[:, None]
        slack_stage[self.e_xstep] = k_st[:, None]
        # rows, in blocks (stage, entries, constant values)
        stage, idx, nnz, val = [], [], [], []

        def rows(stages, entries, values):
            for k, ent, v in zip(stages, entries, values):
                stage.append(k)
                idx.append(list(ent) + [0] * (WIDTH - len(ent)))
                nnz.append(len(ent))
                val.append(list(v) + [0.0] * (WIDTH - len(v)))
            return np.arange(len(stage) - len(entries), len(stage))

        # band: n·p − σ ≤ ub, n·p + σ ≥ lb (the values n replaced by each QP)
        self.r_band = rows(np.repeat(k_st, 2), [(_X, _Y, NZ + e) for e in np.repeat(self.e_band, 2)],
                           [(0.0, 0.0, sg) for _ in k_st for sg in (-1.0, 1.0)]).reshape(N, 2)
        self.r_slip = np.zeros((0, 2, 2), dtype=np.int64)
        if self.slip:  # s̄ + J Δ ∓ ε within ±bound, per tire (the Jacobian replaced by each QP)
            ent, vals, ks = [], [], []
            for k in k_in:
                for t in range(2):
                    for sg in (-1.0, 1.0):
                        ks.append(k)
                        ent.append(tuple(_SLIP_STAGE[t]) + (NZ + self.e_slip[k, t],))
                        vals.append((0.0,) * len(_SLIP_STAGE[t]) + (sg,))
            self.r_slip = rows(ks, ent, vals).reshape(N, 2, 2)
        # step bounds |Δv| ≤ step + ε: Δv − ε ≤ step, Δv + ε ≥ −step
        self.r_ustep = rows(np.repeat(k_in, 4), [(_T + j, NZ + self.e_ustep[k, j]) for k in k_in for j in range(2)
                                                 for _ in range(2)],
                            [(1.0, sg) for _ in k_in for _ in range(2) for sg in (-1.0, 1.0)]).reshape(N, 2, 2)
        self.r_xstep = rows(np.repeat(k_st, 6), [(_VX + j, NZ + self.e_xstep[k - 1, j]) for k in k_st for j in range(3)
                                                 for _ in range(2)],
                            [(1.0, sg) for _ in k_st for _ in range(3) for sg in (-1.0, 1.0)]).reshape(N, 3, 2)
        # rate bounds |u_k − u_{k−1}| ≤ (dT_max, dδ_max)·Ts
        self.r_rate = rows(np.repeat(k_in, 2), [(_T + j, _TP + j) for _ in k_in for j in range(2)],
                           [(1.0, -1.0) for _ in k_in for _ in range(2)]).reshape(N, 2)
        self.structure = StageStructure(N, NX, NW, NA, slack_stage, np.array(stage), np.array(idx), np.array(nnz))
        self._row_val0 = np.array(val, dtype=float)
        m = len(stage)
        self._row_lo0, self._row_hi0 = np.full(m, -np.inf), np.full(m, np.inf)
        self.step_u = np.asarray(s.rti.step_u, dtype=float)
        self.step_x = np.asarray(s.rti.step_x, dtype=float)
        self._row_hi0[self.r_ustep[:, :, 0]] = self.step_u
        self._row_lo0[self.r_ustep[:, :, 1]] = -self.step_u
        self._row_hi0[self.r_xstep[:, :, 0]] = self.step_x
        self._row_lo0[self.r_xstep[:, :, 1]] = -self.step_x
        self.rate = np.array([b.dT_max, b.ddelta_max]) * s.Ts
        # the constant Hessian: inputs, rates, v_θ (the contouring/lag block is added per QP)
        H = np.zeros((N + 1, NZ, NZ))
        for k in k_in:
            for j, (r, rd) in enumerate(((w.r_T, w.r_dT), (w.r_delta, w.r_ddelta))):
                u, up = _T + j, _TP + j
                H[k, u, u] += 2.0 * (r + rd)
                H[k, up, up] += 2.0 * rd
                H[k, u, up] = H[k, up, u] = -2.0 * rd
            H[k, _VS, _VS] += 2.0 * w.r_vs
            if k >= 1:
                H[k, _VS, _VS] += 2.0 * w.r_dvs
                H[k, _VSP, _VSP] += 2.0 * w.r_dvs
                H[k, _VS, _VSP] = H[k, _VSP, _VS] = -2.0 * w.r_dvs
        self._H0 = H
        g = np.zeros((N + 1, NZ))
        g[:N, _VS] = -w.q_v * s.Ts  # the progress reward
        self._g0 = g
        self._cr, self._cc = np.repeat(_CONTOUR, 3), np.tile(_CONTOUR, 3)
        A = np.zeros((N, NX, NX))
        A[:, _TH, _TH] = 1.0
        self._A0 = A
        B = np.zeros((N, NX, NW))
        B[:, _TH, 2] = s.Ts
        B[:, _TP:, :] = np.eye(3)
        self._B0 = B
        self._h = np.full(ne, 2.0 * w.slack_l2)
        self.rho1, self.rho2 = float(w.slack_l1), float(w.slack_l2)
        # a plan's stage vectors: z̄ gathered (the last entry of the extended plan is a 0: stage N's
        # inputs and v_θ,−1)
        zero = L.num_vars
        ix, iu = L.ix.reshape(N + 1, 6), L.iu.reshape(N, 2)
        gather = np.full((N + 1, NZ), zero, dtype=np.int64)
        gather[:, :6], gather[:, _TH] = ix, L.ith
        gather[0, _TP:_TP + 2] = L.iup
        gather[1:, _TP:_TP + 2], gather[1:, _VSP] = iu, L.ivs
        gather[:N, _T:_T + 2], gather[:N, _VS] = iu, L.ivs
        self._gather = gather
        # the plan's own variables in the stage vectors (x_k, θ_k of every stage, u_k, v_θ,k of stage k)
        own = np.zeros((N + 1, NZ), dtype=bool)
        own[:, :_TP] = True
        own[:N, _T:] = True
        self._own_stage = np.flatnonzero(own.ravel())
        self._own_plan = gather.ravel()[self._own_stage]
        self._slack_own = np.concatenate([self.e_band, self.e_slip.ravel()])
        self._slack_plan = np.concatenate([L.isl, L.islip])
        self._zlo0, self._zhi0 = np.full((N + 1, NZ), -np.inf), np.full((N + 1, NZ), np.inf)

    # ------------------------------------------------------------------ one QP
    def stage_vectors(self, zbar) -> np.ndarray:
        """The stage vectors (N+1, NZ) of the plan ``zbar``."""
        return np.append(np.asarray(zbar, dtype=float), 0.0)[self._gather]

    def slacks_of(self, zbar) -> np.ndarray:
        """The QP's slacks (ne,) at the plan ``zbar``: its band and slip slacks, step slacks 0."""
        e = np.zeros(self.structure.ne)
        e[self._slack_own] = np.asarray(zbar, dtype=float)[self._slack_plan]
        return e

    def build(self, zbar, prep, lin, F, S, slip=None) -> StageQp:
        """The QP about the plan ``zbar`` (prepared by ``prep``, a
        :class:`~.guesses.Preparation`): ``lin`` the track linearization (its θ̄ the trust
        region's centre), ``F`` (6, N) and ``S`` (N, 6, 8) the RK4 stages' values and ∂/∂[x, u] at
        z̄, ``slip`` the slip angles (N, 2) and their Jacobians (N, 2, 8) at z̄ (with a bound)."""
        N, Ts, b = self.N, self.Ts, self.settings.bounds
        zs = self.stage_vectors(zbar)
        eb = self.slacks_of(zbar)
        H = self._H0.copy()
        H[1:, self._cr, self._cc] += lin.Q.reshape(N, 9)
        g = self._g0.copy()
        g[1:, _CONTOUR] += lin.b
        g += np.einsum("kij,kj->ki", H, zs)
        A = self._A0.copy()
        A[:, :6, :6] = S[:, :, :6]
        B = self._B0.copy()
        B[:, :6, :2] = S[:, :, 6:8]
        c = np.zeros((N, NX))
        c[:, :6] = F.T - zs[1:, :6]
        c[:, _TH] = zs[:N, _TH] + Ts * zs[:N, _VS] - zs[1:, _TH]
        q = self.rho1 + 2.0 * self.rho2 * eb
        val = self._row_val0.copy()
        lo, hi = self._row_lo0.copy(), self._row_hi0.copy()
        # band rows about z̄: n·p̄ ∓ σ̄ moved to the bounds
        rb = self.r_band
        val[rb, :2] = lin.A[:, :, :2]
        npbar = np.einsum("ki,ki->k", lin.A[:, 0, :2], zs[1:, :2])
        sig = eb[self.e_band]
        hi[rb[:, 0]] = lin.ub[:, 0] - (npbar - sig)
        lo[rb[:, 1]] = lin.lb[:, 1] - (npbar + sig)
        if self.slip:
            s_bar, J = slip
            bound = prep.slip_bound
            rs = self.r_slip
            for t in range(2):
                val[rs[:, t, :].ravel(), :len(_SLIP_SUPPORT[t])] = np.repeat(J[:, t][:, _SLIP_SUPPORT[t]], 2, axis=0)
                e = eb[self.e_slip[:, t]]
                hi[rs[:, t, 0]] = bound[t] - s_bar[:, t] + e
                lo[rs[:, t, 1]] = -bound[t] - s_bar[:, t] - e
        du = zs[:N, _T:_T + 2] - zs[:N, _TP:_TP + 2]  # ū_k − ū_{k−1}
        lo[self.r_rate] = -self.rate - du
        hi[self.r_rate] = self.rate - du
        zlo, zhi = self._zlo0.copy(), self._zhi0.copy()
        zlo[:N, _T], zhi[:N, _T] = b.T_min - zs[:N, _T], b.T_max - zs[:N, _T]
        lim = np.asarray(prep.steer_limit, dtype=float)
        zlo[:N, _D], zhi[:N, _D] = -lim - zs[:N, _D], lim - zs[:N, _D]
        zlo[:N, _VS], zhi[:N, _VS] = -zs[:N, _VS], b.v_max - zs[:N, _VS]
        zlo[1:, _VX], zhi[1:, _VX] = b.v_min - zs[1:, _VX], b.v_max - zs[1:, _VX]
        tb, tr = lin.theta_bar[1:], self.settings.trust_region
        zlo[1:, _TH], zhi[1:, _TH] = tb - tr - zs[1:, _TH], tb + tr - zs[1:, _TH]
        return StageQp(self.structure, H, g, A, B, c, np.zeros(NX), self._h, q, val, lo, hi, zlo, zhi, -eb)

    def step(self, zbar, dz, de) -> np.ndarray:
        """The plan z̄ + Δ of a QP's answer (stage variables ``dz``, slacks ``de``)."""
        z = np.array(zbar, dtype=float)
        z[self._own_plan] += dz.reshape(-1)[self._own_stage]
        z[self._slack_plan] += de[self._slack_own]
        return z

    def cost(self, qp: StageQp, zbar, lin) -> float:
        """The plan ``zbar``'s cost under ``qp``'s model (the QP's objective at Δ = 0 in the plan's
        terms): ½ z̄ᵀHz̄ + ĝᵀz̄ + the contouring constants + the slacks' penalty."""
        zs, eb = self.stage_vectors(zbar), self.slacks_of(zbar)
        g = self._g0.copy()
        g[1:, _CONTOUR] += lin.b
        return float(0.5 * np.einsum("ki,kij,kj->", zs, qp.H, zs) + np.sum(g * zs) + np.sum(lin.c)
                     + np.sum(self.rho1 * eb + self.rho2 * eb * eb))
