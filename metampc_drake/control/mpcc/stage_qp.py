"""The RTI QP of an :class:`~.program.MpccProgram` in stage form, solved by the Riccati interior
point of :mod:`.riccati_ip` (``RtiOptions.qp_solver="riccati"``; numba; docs/mpcc.md, "QP solvers").

The QP is the one :class:`~.sparse_qp.DeviationQp` assembles (the same arrays PIQP solves); only
its variables are regrouped per stage k:

- states s_k = [x_k, θ_k, u_{k−1}, v_s,k−1] (u_{−1} the pinned previous input; v_s,−1 unused) and
  inputs w_k = [u_k, v_s,k], so that the rate costs and bounds, which couple u_k with u_{k−1},
  are terms of one stage; the transition is the linearized dynamics and the progress integrator,
  with s_{k+1}[7:] = w_k;
- the slacks (band, step and slip slacks), each in the rows of one stage;
- s_0 and α pinned.

Every cost entry and row goes to the first stage that holds all its variables; a coupling term
whose variable enters that stage as a copy (u_{k−1} in s_k) also moves its magnitude from the
variable's own diagonal to the copy's.  So stage k holds the whole rate cost r(u_k − u_{k−1})²
and each stage's Hessian stays positive semidefinite, with the sum unchanged.  The maps from the
QP's sparse slots to the stage arrays are built once per sparsity pattern and process (every
controller of a Monte Carlo worker shares them; DeviationQp makes new matrices when its pattern
changes); each QP only scatters values (:mod:`.stage_qp_kernels`).
"""

from __future__ import annotations

import hashlib

import numpy as np
from pydrake.solvers import SolutionResult

from ..solution import SolverResult
from .compiled import available as numba_available
from .sparse_qp import DeviationQp

__all__ = ["StageQp"]

#: the maps of the patterns seen in this process (by :meth:`StageQp._pattern_key`), at most _MAPS_KEPT
_MAPS: dict = {}
_MAPS_KEPT = 16


class _Layout:
    """Which stage variable each program variable is: ``member[v]`` the (stage, index) pairs of
    core variable v (u_k and v_s,k are inputs of stage k and states of stage k + 1), ``canon[v]``
    its first one."""

    def __init__(self, p, nx, nw):
        N, n = p.N, p.num_vars
        ix, iu = p.ix.reshape(N + 1, 6), p.iu.reshape(N, 2)
        self.member = [dict() for _ in range(n)]
        for k in range(N + 1):
            prev = list(iu[k - 1]) + [p.ivs[k - 1]] if k else list(p.iup)
            for loc, v in enumerate(list(ix[k]) + [p.ith[k]] + prev):
                self.member[v][k] = loc
            if k < N:
                for loc, v in enumerate(list(iu[k]) + [p.ivs[k]]):
                    self.member[v][k] = nx + loc
        self.core = np.array([bool(m) for m in self.member])
        self.canon = np.array([min(m.items()) if m else (-1, -1) for m in self.member])
        self.alpha = set(np.asarray(p.ia).tolist())

    def stage_of(self, variables):
        """The first stage holding every one of ``variables`` (core variables), and their indices there."""
        common = set(self.member[variables[0]])
        for v in variables[1:]:
            common &= set(self.member[v])
        if not common:
            raise ValueError(f"the QP couples variables {list(variables)} of different stages")
        k = min(common)
        return k, [self.member[v][k] for v in variables]


_NO_MULTIPLIERS = np.empty(0)  #: the interior point's cold start


def _raise_for(status):
    """The ValueError of a stage kernel's status (0: none)."""
    if status == 1:
        raise ValueError("the QP's data are not finite")
    if status == 2:
        raise ValueError("the QP's rows are not those its stage maps were built for")


class StageQp(DeviationQp):
    """The RTI QP of ``program`` (deviation form) solved by :func:`.riccati_ip.solve` (``options``:
    ``tol``, ``gap_tol``, ``max_iter``; ``settings.DEFAULT_QP_OPTIONS["riccati"]``)."""

    def _check_backend(self, program):
        if not numba_available():
            raise RuntimeError("qp_solver='riccati' needs the numba package: pip install numba")
        from ...compiled import riccati_ip, stage_qp as stage_qp_kernels
        self._ip, self._kernels = riccati_ip, stage_qp_kernels
        self._layout = _Layout(program, riccati_ip.NX, riccati_ip.NW)
        self._maps = None
        self._fast = None  #: what :meth:`_stage_problem_compiled` reuses (set by :meth:`stage_problem`)
        self._multipliers = None  #: (rows, λ) of the last QP: a warm QP's start

    # ------------------------------------------------------------------ the maps, once per pattern
    def _pattern_key(self, qp):
        """What the maps depend on: the program's variable layout, the three matrices' patterns and
        which of their entries are zero (the structural zeros the maps drop or check)."""
        p = self.program
        parts = [np.asarray(x).tobytes() for x in (p.ix, p.ith, p.iu, p.ivs, p.iup, p.ia)]
        for name in ("P", "A", "G"):
            M = qp[name]
            parts += [str(M.shape).encode(), M.indptr.tobytes(), M.indices.tobytes(), (M.data == 0.0).tobytes()]
        return hashlib.sha256(b"|".join(parts)).digest()

    def _maps_for(self, qp):
        """The maps of ``qp``'s pattern: built once per process for each pattern (every controller
        of a Monte Carlo run shares them), then looked up."""
        key = self._pattern_key(qp)
        maps = _MAPS.get(key)
        if maps is None:
            maps = self._build(qp)
            if len(_MAPS) >= _MAPS_KEPT:
                _MAPS.pop(next(iter(_MAPS)))
            _MAPS[key] = maps
        return maps

    def _build(self, qp):
        """The maps of ``qp``'s pattern (module docstring); ValueError if the QP is not of this form."""
        ip, lay, p = self._ip, self._layout, self.program
        NZ, NX, NA, N, n = ip.NZ, ip.NX, ip.NA, p.N, self.n
        A, G, P = qp["A"], qp["G"], qp["P"]
        Ar, Gr = A.tocsr(), G.tocsr()
        slot = lambda M: {(int(M.indices[s]), c): s for c in range(M.shape[1])  # noqa: E731
                          for s in range(M.indptr[c], M.indptr[c + 1])}
        a_slot, g_slot = slot(A), slot(G)
        # pinned rows (one entry: s_0 or α) and transition rows
        pinned, trans = [], []
        for r in range(Ar.shape[0]):
            cols = Ar.indices[Ar.indptr[r]:Ar.indptr[r + 1]]
            if cols.size == 1:
                v = int(cols[0])
                k, loc = lay.canon[v]
                if not (v in lay.alpha or (lay.core[v] and k == 0 and loc < NX)):
                    raise ValueError(f"pinned variable {v} is neither a state of stage 0 nor α")
                pinned.append((r, v, loc if lay.core[v] else -1))
            else:
                trans.append(r)
        pinned_vars = {v for _, v, _ in pinned}
        slack = ~lay.core
        slack[list(lay.alpha)] = False
        # G rows: structural zeros are dropped (a slip row's entries outside the program's
        # slip_row_support, another row's zero slack entry) and checked zero in every QP
        zero_vars = {}
        if self.slip_row0 is not None:
            support = p.slip_row_support
            for k, vs in enumerate(p.slip_index):
                for i in range(4):
                    zero_vars[self.slip_row0 + 4 * k + i] = {int(v) for v in vs[~support[i]]}
        rows, zero_slots = [], []
        for r in range(Gr.shape[0]):
            lo, hi = Gr.indptr[r], Gr.indptr[r + 1]
            entries = [(int(v), g_slot[(r, int(v))]) for v in Gr.indices[lo:hi]]
            drop = zero_vars.get(r, ())
            keep = [(v, s) for v, s in entries if not (v in drop or slack[v] and G.data[s] == 0.0)]
            zero_slots += [s for v, s in entries if (v, s) not in keep]
            if sum(slack[v] for v, _ in keep) > 1:
                raise ValueError(f"QP row {r} holds two slacks")
            rows.append(sorted(keep, key=lambda e: bool(slack[e[0]])))  # the slack last (riccati_ip)
        slack_stage = {}
        for keep in rows:
            core = [v for v, _ in keep if lay.core[v]]
            if core:
                k = lay.stage_of(core)[0]
                for v, _ in keep:
                    if slack[v] and slack_stage.setdefault(v, k) != k:
                        raise ValueError(f"slack {v} is in rows of two stages")
        loose = [v for v in np.flatnonzero(slack) if v not in slack_stage]
        if loose:
            raise ValueError(f"slack variables {loose[:5]} are in no row with a stage variable")
        slacks = sorted(slack_stage, key=lambda v: (slack_stage[v], v))
        eidx = {v: e for e, v in enumerate(slacks)}
        ne = len(slacks)
        # two-sided rows: the G rows, then one box row per free variable
        boxes = [v for v in range(n) if v not in pinned_vars and (lay.core[v] or slack[v])]
        mr = len(rows) + len(boxes)
        width = max([1] + [len(keep) for keep in rows])  # the most entries of one row
        ridx = np.zeros((mr, width), dtype=np.int64)
        rnnz = np.zeros(mr, dtype=np.int64)
        rstage = np.zeros(mr, dtype=np.int64)
        rval0 = np.zeros((mr, width))
        g_src, g_dst = [], []
        for r, keep in enumerate(rows):
            core = [v for v, _ in keep if lay.core[v]]
            k = lay.stage_of(core)[0] if core else slack_stage[keep[0][0]]
            rstage[r], rnnz[r] = k, len(keep)
            for a, (v, s) in enumerate(keep):
                ridx[r, a] = lay.member[v][k] if lay.core[v] else NZ + eidx[v]
                g_src.append(s)
                g_dst.append(r * width + a)
        for i, v in enumerate(boxes):
            r = len(rows) + i
            k, loc = (lay.canon[v] if lay.core[v] else (slack_stage[v], NZ + eidx[v]))
            rstage[r], ridx[r, 0], rnnz[r], rval0[r, 0] = k, loc, 1, 1.0
        # each slack's stage variables and each entry's place among them
        support = [[] for _ in range(ne)]
        rslack = np.zeros(mr, dtype=np.int64)
        rvpos = np.full((mr, width), -1, dtype=np.int64)
        for r in range(mr):
            ids = ridx[r, :rnnz[r]]
            es = [c - NZ for c in ids if c >= NZ]
            if es:
                rslack[r] = e = es[0]
                for a, c in enumerate(ids):
                    if c < NZ:
                        if c not in support[e]:
                            support[e].append(int(c))
                        rvpos[r, a] = support[e].index(c)
        sup = np.zeros((ne, max([1] + [len(s) for s in support])), dtype=np.int64)
        for e, s in enumerate(support):
            sup[e, :len(s)] = s
        # the cost: stage Hessian entries (both triangles), the moved diagonals, the slacks' curvature
        hz_src, hz_dst, hz_sign, he_src, he_dst = [], [], [], [], []
        for c in range(n):
            for s in range(P.indptr[c], P.indptr[c + 1]):
                r = int(P.indices[s])
                if slack[r] or slack[c]:
                    if r != c:
                        raise ValueError(f"the cost couples slack {r if slack[r] else c} with another variable")
                    he_src.append(s)
                    he_dst.append(eidx[r])
                    continue
                if not (lay.core[r] and lay.core[c]):
                    raise ValueError("the cost depends on α")
                k, (lr, lc) = lay.stage_of([r, c])
                hz_src += [s] * (1 if lr == lc else 2)
                hz_sign += [0] * (1 if lr == lc else 2)
                hz_dst += [(k * NZ + lr) * NZ + lc] + ([] if lr == lc else [(k * NZ + lc) * NZ + lr])
                if r != c:
                    for v, lv in ((r, lr), (c, lc)):
                        kc, lcan = lay.canon[v]
                        if kc != k:  # v is a copy in stage k: |P_rc| moves from its own diagonal to the copy's
                            hz_src += [s, s]
                            hz_sign += [1, -1]
                            hz_dst += [(k * NZ + lv) * NZ + lv, (kc * NZ + lcan) * NZ + lcan]
        if len(set(he_dst)) != len(he_dst):
            raise AssertionError("a slack's curvature in two cost entries")
        core = np.flatnonzero(lay.core & ~np.isin(np.arange(n), list(pinned_vars)))
        # transitions: each row's fresh state (x_{k+1} or θ_{k+1}, coefficient 1) and the rest of stage k
        a_src, a_dst, one_src, zero_src, c_rows, c_dst = [], [], [], [], [], []
        for r in trans:
            lo, hi = Ar.indptr[r], Ar.indptr[r + 1]
            vals = dict(zip(Ar.indices[lo:hi].tolist(), Ar.data[lo:hi].tolist()))
            fresh = [v for v in vals if lay.core[v] and len(lay.member[v]) == 1 and lay.canon[v][0] >= 1
                     and lay.canon[v][1] < NA]
            k1 = max(lay.canon[v][0] for v in fresh)
            target = [v for v in fresh if lay.canon[v][0] == k1 and vals[v] != 0.0]
            if len(target) != 1:
                raise ValueError(f"QP equality row {r} is not a transition of one state")
            tgt, k, i = target[0], k1 - 1, lay.canon[target[0]][1]
            for v in vals:
                s = a_slot[(r, v)]
                if v == tgt:
                    one_src.append(s)
                elif k in lay.member[v] and lay.member[v][k] < NA or k in lay.member[v] and lay.member[v][k] >= NX:
                    a_src.append(s)
                    a_dst.append((k * NX + i) * NZ + lay.member[v][k])
                elif k1 in lay.member[v] and lay.member[v][k1] < NA:
                    zero_src.append(s)  # another fresh state of the row's block (an explicit zero)
                else:
                    raise ValueError(f"QP equality row {r} is not a transition from stage {k}")
            c_rows.append(r)
            c_dst.append(k * NX + i)
        AB0 = np.zeros((N, NX, NZ))
        AB0[:, NA:, NX:] = np.eye(NZ - NX)  # s_{k+1}[NA:] = w_k
        arr = lambda x: np.array(x, dtype=np.int64)  # noqa: E731
        return dict(
            rows_of={}, ne=ne, slacks=arr(slacks), estage=arr([slack_stage[v] for v in slacks]), sup=sup,
            nsup=arr([len(s) for s in support]), ridx=ridx, rnnz=rnnz, rstage=rstage, rval0=rval0,
            rslack=rslack, rvpos=rvpos, g_src=arr(g_src), g_dst=arr(g_dst), zero_slots=arr(zero_slots),
            boxes=arr(boxes), hz_src=arr(hz_src), hz_dst=arr(hz_dst), hz_sign=arr(hz_sign),
            he_src=arr(he_src), he_dst=arr(he_dst), core=core, core_dst=arr(lay.canon[core, 0] * NZ + lay.canon[core, 1]),
            a_src=arr(a_src), a_dst=arr(a_dst), one_src=arr(one_src), zero_src=arr(zero_src), c_rows=arr(c_rows),
            c_dst=arr(c_dst), AB0=AB0, pinned_rows=arr([r for r, _, _ in pinned]), pinned_vars=arr([v for _, v, _ in pinned]),
            s0_rows=arr([r for r, _, loc in pinned if loc >= 0]), s0_loc=arr([loc for _, _, loc in pinned if loc >= 0]))

    def _one_sided(self, lo, hi):
        """The one-sided rows of the finite bounds (cached per pattern): row, sign, entries."""
        key = np.isfinite(lo).tobytes() + np.isfinite(hi).tobytes()
        got = self._maps["rows_of"].get(key)
        if got is None:
            m = self._maps
            low, upp = np.flatnonzero(np.isfinite(lo)), np.flatnonzero(np.isfinite(hi))
            row = np.concatenate([low, upp])
            sign = np.concatenate([np.ones(low.size), -np.ones(upp.size)])
            got = (low, upp, row, sign, m["ridx"][row], m["rnnz"][row], m["rstage"][row],
                   m["rvpos"][row], m["rslack"][row])
            self._maps["rows_of"][key] = got
        return got

    # ------------------------------------------------------------------ each QP
    def stage_problem(self, qp):
        """The arguments of :func:`.riccati_ip.solve` (but the tolerances and outputs) for ``qp``
        (a dict of :meth:`assemble`)."""
        ip, N = self._ip, self.program.N
        NZ, NX = ip.NZ, ip.NX
        if self._maps is None or qp["A"] is not self._map_A or qp["G"] is not self._map_G:
            self._maps = self._maps_for(qp)
            self._map_A, self._map_G = qp["A"], qp["G"]
        m = self._maps
        lo = np.concatenate([qp["h_l"], qp["x_l"][m["boxes"]]])
        hi = np.concatenate([qp["h_u"], qp["x_u"][m["boxes"]]])
        low, upp, row, sign, cidx, cnnz, cstage, cvpos, cslack = self._one_sided(lo, hi)
        Hz, gz, c = np.zeros((N + 1) * NZ * NZ), np.zeros((N + 1) * NZ), np.zeros(N * NX)
        He, ge, s0 = np.zeros(m["ne"]), np.empty(m["ne"]), np.zeros(NX)
        AB = np.empty(m["AB0"].size)
        cval, cf = np.empty((row.size, m["rval0"].shape[1])), np.empty(row.size)
        status = self._kernels.write_stage_problem(
            qp["P"].data, qp["A"].data, qp["G"].data, qp["q"], qp["b"], qp["h_l"], qp["h_u"], qp["x_l"], qp["x_u"],
            m["hz_src"], m["hz_dst"], m["hz_sign"], m["he_src"], m["he_dst"], m["core"], m["core_dst"], m["a_src"],
            m["a_dst"], m["c_rows"], m["c_dst"], m["s0_rows"], m["s0_loc"], m["g_src"], m["g_dst"], m["boxes"],
            m["slacks"], m["one_src"], m["zero_src"], m["zero_slots"], low, upp, row, sign, m["AB0"].reshape(-1),
            m["rval0"], Hz, He, gz, ge, AB, c, s0, cval, cf)
        _raise_for(status)
        layout = self._compiled_layout_now() if self._qp_kernels is not None else None
        if layout is not None:  # the next QPs of this pattern and rows: by the kernels alone
            self._fast = dict(layout=layout, maps=m, lo_mask=np.isfinite(lo), hi_mask=np.isfinite(hi),
                              rows=(low, upp, row, sign, cidx, cnnz, cstage, cvpos, cslack))
        AB = AB.reshape(N, NX, NZ)
        return (Hz.reshape(N + 1, NZ, NZ), gz.reshape(N + 1, NZ), He, ge, m["estage"], m["sup"], m["nsup"],
                np.ascontiguousarray(AB[:, :, :NX]), np.ascontiguousarray(AB[:, :, NX:]), c.reshape(N, NX), s0,
                cidx, cval, cnnz, cstage, cvpos, cslack, cf)

    def _stage_problem_compiled(self, zbar):
        """(the arguments of :meth:`stage_problem`, the QP's P, q, c and b) about ``zbar`` by the two
        kernels alone (``deviation_values``, ``stage_arrays``: the same floats), for the pattern and
        one-sided rows of the last :meth:`stage_problem`; None where those do not hold."""
        f = self._fast
        if f is None or f["maps"] is not self._maps or f["layout"] is not self._compiled_layout_now():
            return None
        ip, N, m = self._ip, self.program.N, self._maps
        NZ, NX = ip.NZ, ip.NX
        if "bufs" not in f:
            n, nb, nh, nP, nA, nG = f["layout"]["sizes"]
            rows = f["rows"][2].size
            f["out"] = tuple(np.empty(k) for k in (n, n, nb, nh, nh, n, nP, nA, nG))
            f["bufs"] = (np.empty((N + 1) * NZ * NZ), np.empty(m["ne"]), np.empty((N + 1) * NZ), np.empty(m["ne"]),
                         np.empty(m["AB0"].size), np.empty(N * NX), np.empty(NX),
                         np.empty((rows, m["rval0"].shape[1])), np.empty(rows), np.empty((N, NX, NX)),
                         np.empty((N, NX, NZ - NX)))
        const = self._deviation_values(zbar, f["layout"], f["out"])
        if const is None:
            return None
        x_l, x_u, b, h_l, h_u, qv, P_data, A_data, G_data = f["out"]
        low, upp, row, sign, cidx, cnnz, cstage, cvpos, cslack = f["rows"]
        Hz, He, gz, ge, AB, c, s0, cval, cf, A, B = f["bufs"]
        status = self._kernels.stage_arrays(
            P_data, A_data, G_data, qv, b, h_l, h_u, x_l, x_u, f["lo_mask"], f["hi_mask"], m["hz_src"], m["hz_dst"],
            m["hz_sign"], m["he_src"], m["he_dst"], m["core"], m["core_dst"], m["a_src"], m["a_dst"], m["c_rows"],
            m["c_dst"], m["s0_rows"], m["s0_loc"], m["g_src"], m["g_dst"], m["boxes"], m["slacks"], m["one_src"],
            m["zero_src"], m["zero_slots"], low, upp, row, sign, m["AB0"].reshape(-1), m["rval0"], Hz, He, gz, ge, AB,
            c, s0, cval, cf, A, B)
        if status == 3:  # other one-sided rows: the general path sets them up
            return None
        _raise_for(status)
        args = (Hz.reshape(N + 1, NZ, NZ), gz.reshape(N + 1, NZ), He, ge, m["estage"], m["sup"], m["nsup"], A, B,
                c.reshape(N, NX), s0, cidx, cval, cnnz, cstage, cvpos, cslack, cf)
        return args, {"P": self._P.with_data(P_data), "q": qv, "c": const, "b": b}

    def solve(self, zbar, warm: bool = False):
        """Solve the QP about the plan ``zbar``; the result's solution is Δ.  ``warm``: start from the
        multipliers of the last QP if it had the same rows (the next QP of one RTI step)."""
        ip, o = self._ip, self.options
        try:
            fast = self._stage_problem_compiled(zbar)
            if fast is not None:
                args, qp = fast
            else:
                qp = self.assemble(zbar)
                args = self.stage_problem(qp)
        except ValueError:  # a QP this backend cannot take: a failed solve, not a crash
            self._maps = self._fast = self._multipliers = None
            return SolverResult(SolutionResult.kSolverSpecificError, float("nan"), np.zeros(self.n))
        N, m = self.program.N, self._maps
        yz, ye = np.empty((N + 1, ip.NZ)), np.empty(m["ne"])
        rows = args[11]  # the one-sided rows' entries: the same array object for the same rows
        last = self._multipliers
        lam0 = last[1] if warm and last is not None and last[0] is rows else _NO_MULTIPLIERS
        lam = np.empty(args[-1].size)
        it, status = ip.solve(*args, float(o.get("tol", 1e-6)), float(o.get("gap_tol", 1e-5)),
                              int(o.get("max_iter", 50)), yz, ye, lam0, lam)
        self._multipliers = (rows, lam) if status == 0 else None  # a solved QP's only
        self.iterations = int(it)
        x = np.zeros(self.n)
        x[m["core"]] = yz.reshape(-1)[m["core_dst"]]
        x[m["slacks"]] = ye
        x[m["pinned_vars"]] = qp["b"][m["pinned_rows"]]
        code = {0: SolutionResult.kSolutionFound, 1: SolutionResult.kIterationLimit}.get(
            int(status), SolutionResult.kSolverSpecificError)
        return self._result(code, qp, x)
