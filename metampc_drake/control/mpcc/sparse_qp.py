"""The RTI QP of an :class:`~.program.MpccProgram` in deviation variables as sparse arrays, solved
by PIQP without a round trip through Drake (``RtiOptions.qp_solver="piqp"``; docs/mpcc.md,
"QP solvers").

The problem stays the program's: every term is read from the program's own data (its linear
rows, quadratic terms and per-stage data, re-expanded about z̄ as
:meth:`~.program.MpccProgram.write_deviation` writes them into the MathematicalProgram), so the
arrays here are the same QP that Drake would hand to Clarabel::

    min ½ ΔᵀPΔ + qᵀΔ + c   s.t.   A_eq Δ = b,   h_l ≤ G Δ ≤ h_u,   x_l ≤ Δ ≤ x_u

with the pinned variables (x_l = x_u) as equality rows.  The sparsity pattern is fixed when the
solver is set up, explicit zeros kept, so every later QP only updates values and PIQP reuses its
symbolic factorization.
"""

from __future__ import annotations

import numpy as np
from pydrake.solvers import SolutionResult

from ..solution import SolverResult
from .compiled import available as numba_available

__all__ = ["DeviationQp", "piqp_available"]


def piqp_available() -> bool:
    try:
        import piqp  # noqa: F401
    except ImportError:
        return False
    return True


class _Pattern:
    """A fixed sparse pattern of COO entries (duplicates summed; ``upper``: only i ≤ j kept) and the
    map from the entries to its CSC slots: :meth:`matrix` gives the matrix of entry values (one CSC
    matrix per pattern, its values replaced by each call: valid until the next)."""

    def __init__(self, rows, cols, shape, upper=False):
        import scipy.sparse as sp
        self._sp = sp
        rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
        self.keep = rows <= cols if upper else np.ones(rows.size, dtype=bool)
        key = cols[self.keep] * shape[0] + rows[self.keep]  # column-major order = CSC order
        slots, self.slot = np.unique(key, return_inverse=True)
        self.nnz = slots.size
        self.indices = (slots % shape[0]).astype(np.int32)
        self.indptr = np.searchsorted(slots // shape[0], np.arange(shape[1] + 1)).astype(np.int32)
        self.shape = shape
        self.columns = np.repeat(np.arange(shape[1]), np.diff(self.indptr))  #: each slot's column
        #: per slot ½ on the diagonal, 1 off it: ½ xᵀ(U + Uᵀ)x = Σ weight·U_ij x_i x_j for the upper triangle U
        self.half_weights = np.where(self.indices == self.columns, 0.5, 1.0)
        self._take = np.flatnonzero(self.keep)
        self._matrix = None

    def with_data(self, data):
        """The pattern's matrix (set up by :meth:`matrix`) with the slot values ``data``."""
        self._matrix.data = data
        return self._matrix

    def matrix(self, values, kernels=None):
        if kernels is not None:
            data = np.empty(self.nnz)
            kernels.scatter_add(self.slot, self._take, np.asarray(values, dtype=float), data)
        else:
            data = np.bincount(self.slot, weights=np.asarray(values)[self.keep], minlength=self.nnz)
        if self._matrix is None:
            self._matrix = self._sp.csc_matrix((data, self.indices, self.indptr), shape=self.shape)
        else:
            self._matrix.data = data
        return self._matrix


class DeviationQp:
    """The RTI QP of ``program`` (deviation form) assembled from its data and solved by PIQP
    (``options``: PIQP settings by name, e.g. ``settings.DEFAULT_QP_OPTIONS["piqp"]``)."""

    def __init__(self, program, options=None):
        if not program.deviation:
            raise ValueError(f"the {type(self).__name__} backend solves the QP in deviation variables (rti_deviation=True)")
        self._check_backend(program)
        self.program = p = program
        self.options = dict(options or {})
        n = p.num_vars
        self.n = n
        self.boxes = [r for r in p.linear_rows if r.box]
        self._box_idx = np.concatenate([r.idx for r in self.boxes])  # a box's A is I: shift z̄[idx]
        slip = {id(r) for r in p.slip_rows}  # re-linearized each QP: one block, every entry
        self.rows = [r for r in p.linear_rows if not r.box and id(r) not in slip]
        if p.slip_rows and [id(r) for r in p.linear_rows if not r.box][-len(p.slip_rows):] != [id(r) for r in p.slip_rows]:
            raise AssertionError("the slip rows are expected last among the program's rows")
        #: per row group its nonzeros (constant coefficients)
        self._row_entries = [np.nonzero(r.A) for r in self.rows]
        # objective: the quadratic terms (constant Q: their nonzeros) and the per-stage costs
        I, J, self._P_const = [], [], []
        for q in p.quadratic_terms:
            a, b = np.nonzero(q.Q)
            I.append(q.idx[a]), J.append(q.idx[b]), self._P_const.append(q.Q[a, b])
        si = p.stage_index  # (N, 3)
        I.append(np.repeat(si, 3, axis=1).ravel()), J.append(np.tile(si, (1, 3)).ravel())
        self._P = _Pattern(np.concatenate(I), np.concatenate(J), (n, n), upper=True)
        self._P_const = np.concatenate(self._P_const)
        self._q_idx = np.concatenate([q.idx for q in p.quadratic_terms] + [si.ravel()])
        self._solver, self._key = None, None
        self._static_layout()
        self._qp_kernels = None  #: :mod:`.sparse_qp_kernels` where numba is installed (the same floats)
        self._compiled = None  #: what its assembly needs for the pattern set up last
        if numba_available():
            from ...compiled import sparse_qp as sparse_qp_kernels
            self._qp_kernels = sparse_qp_kernels
        self.iterations = 0  #: the solver's iterations of the last solve

    def _check_backend(self, program):
        if not piqp_available():
            raise RuntimeError("qp_solver='piqp' needs the piqp package: pip install piqp")

    # ------------------------------------------------------------------ assembly
    def _static_layout(self):
        """What no QP changes, computed at set-up: the constant row groups' coefficients split into
        equality and inequality blocks, and the boxes' entries in the order of ``np.maximum.at``
        (each variable's first entry, then its second ones, ...: the same sequence of max/min)."""
        p, N = self.program, self.program.N
        self._eq_groups = [i for i, r in enumerate(self.rows) if r.equality]
        self._in_groups = [i for i, r in enumerate(self.rows) if not r.equality]
        ent = [(a, r.idx[b], r.A[a, b]) for r, (a, b) in zip(self.rows, self._row_entries)]
        # per block (row pattern, column pattern): the constant groups, then the varying ones
        si, ti, di = p.slip_index, p.track_index, p.dynamics_index
        slip = ((np.repeat(np.arange(4 * N), 10), np.repeat(si, 4, axis=0).ravel()),) if p.slip_rows else ()
        track = (np.repeat(np.arange(2 * N), 3), np.repeat(ti, 2, axis=0).ravel())
        dyn = (np.repeat(np.arange(6 * N), 14), np.repeat(di, 6, axis=0).ravel())
        eq_sizes = [self.rows[i].lb.size for i in self._eq_groups] + [6 * N]
        in_sizes = [self.rows[i].lb.size for i in self._in_groups] + [4 * N] * len(slip) + [2 * N]
        def shifted(blocks, sizes):  # each block's rows offset by the rows of the blocks before it
            return [(r + off, c) for (r, c), off in zip(blocks, np.cumsum([0] + sizes[:-1]))]

        self._eq_blocks = shifted([ent[i][:2] for i in self._eq_groups] + [dyn], eq_sizes)
        self._in_blocks = shifted([ent[i][:2] for i in self._in_groups] + list(slip) + [track], in_sizes)
        self._eq_const = [ent[i][2] for i in self._eq_groups]
        self._in_const = [ent[i][2] for i in self._in_groups]
        self._eq_size, self._in_size = sum(eq_sizes), sum(in_sizes)
        #: the first of G's 4N slip rows (None without them)
        self.slip_row0 = sum(in_sizes[:len(self._in_groups)]) if slip else None
        idx = self._box_idx
        seen, layer = {}, np.empty(idx.size, dtype=np.int64)
        for j, v in enumerate(idx.tolist()):  # how many entries of the same variable come before
            layer[j] = seen.get(v, 0)
            seen[v] = layer[j] + 1
        self._box_layers = [np.flatnonzero(layer == L) for L in range(int(layer.max()) + 1 if idx.size else 0)]
        self._box_order = np.concatenate(self._box_layers) if self._box_layers else np.zeros(0, dtype=np.int64)
        self._q_take = np.arange(self._q_idx.size)

    def _bounds(self, zbar):
        """(x_l, x_u) of Δ: the intersection of the boxes about ``zbar``, as
        ``np.maximum.at`` / ``np.minimum.at`` would compute it."""
        n, idx = self.n, self._box_idx
        if self._qp_kernels is not None:
            x_l, x_u = np.empty(n), np.empty(n)
            self._qp_kernels.box_bounds(zbar, idx, self._box_order, np.concatenate([r.lb for r in self.boxes]),
                                        np.concatenate([r.ub for r in self.boxes]), x_l, x_u)
            return x_l, x_u
        v = zbar[idx]
        lo = np.concatenate([r.lb for r in self.boxes]) - v
        hi = np.concatenate([r.ub for r in self.boxes]) - v
        x_l, x_u = np.full(n, -np.inf), np.full(n, np.inf)
        for pos in self._box_layers:
            j = idx[pos]
            x_l[j] = np.maximum(x_l[j], lo[pos])
            x_u[j] = np.minimum(x_u[j], hi[pos])
        return x_l, x_u

    def assemble(self, zbar):
        """The QP about ``zbar``: a dict of P (upper triangle), q, c, A, b, G, h_l, h_u, x_l, x_u
        (scipy CSC matrices, valid until the next call, and arrays, in the program's variable order)."""
        if self._qp_kernels is not None:
            qp = self._assemble_compiled(zbar)
            if qp is not None:
                return qp
        p, n = self.program, self.n
        # rows: the constant groups' bounds shifted by A z̄, the varying blocks' data about z̄
        bounds = [r.bounds_about(zbar) for r in self.rows]
        Q, b2, c2, A, lb2, ub2, Ad, bd2 = p.stage_data_about(zbar)
        in_lb, in_ub, in_vals = [bounds[i][0] for i in self._in_groups], [bounds[i][1] for i in self._in_groups], []
        if p.slip_rows:  # [s_f − ε_f, s_f + ε_f, s_r − ε_r, s_r + ε_r] per stage, as the rows hold them
            As, lbs, ubs = p.slip_data
            shift = np.matmul(As, zbar[p.slip_index][:, :, None])[:, :, 0]
            in_vals.append(As.ravel())
            in_lb.append((lbs - shift).ravel())
            in_ub.append((ubs - shift).ravel())
        in_vals.append(A.ravel())
        in_lb.append(lb2.ravel())
        in_ub.append(ub2.ravel())
        # variable bounds: the intersection of the boxes; pinned variables become equality rows
        x_l, x_u = self._bounds(zbar)
        fixed = np.flatnonzero(x_l == x_u)
        b = np.concatenate([bounds[i][0] for i in self._eq_groups] + [bd2.ravel(), x_l[fixed]])
        x_l[fixed], x_u[fixed] = -np.inf, np.inf
        key = fixed.tobytes()
        if key != self._key:  # a new structure: new patterns (and a new solver set-up)
            m = self._eq_size
            self._A = _Pattern(np.concatenate([r for r, _ in self._eq_blocks] + [np.arange(fixed.size) + m]),
                               np.concatenate([c for _, c in self._eq_blocks] + [fixed]), (m + fixed.size, n))
            self._G = _Pattern(np.concatenate([r for r, _ in self._in_blocks]),
                               np.concatenate([c for _, c in self._in_blocks]), (self._in_size, n))
            self._key, self._solver = key, None
        # objective
        lin_b, const = [], 0.0
        for q in p.quadratic_terms:
            bq, cq = q.linear_about(zbar)
            lin_b.append(bq)
            const += cq
        kernels = self._qp_kernels
        if kernels is not None:
            qv = np.empty(n)
            kernels.scatter_add(self._q_idx, self._q_take, np.concatenate(lin_b + [b2.ravel()]), qv)
        else:
            qv = np.bincount(self._q_idx, weights=np.concatenate(lin_b + [b2.ravel()]), minlength=n)
        eq_vals = np.concatenate(self._eq_const + [Ad.ravel(), np.ones(fixed.size)])
        qp = {"P": self._P.matrix(np.concatenate([self._P_const, Q.ravel()]), kernels), "q": qv,
              "c": const + float(np.sum(c2)), "A": self._A.matrix(eq_vals, kernels), "b": b,
              "G": self._G.matrix(np.concatenate(self._in_const + in_vals), kernels), "h_l": np.concatenate(in_lb),
              "h_u": np.concatenate(in_ub), "x_l": x_l, "x_u": x_u}
        if kernels is not None:
            self._compiled = self._compiled_layout(fixed, qp)
        return qp

    def _compiled_layout(self, fixed, qp):
        """What :func:`.sparse_qp_kernels.deviation_values` needs beyond the QP's varying data, for
        the pattern just set up (pinned variables ``fixed``; ``qp``: a QP of it, for the sizes)."""
        p, rows = self.program, self.rows
        groups = self._eq_groups + self._in_groups
        sizes = [rows[g].lb.size for g in groups]
        dst, n_eq, n_in = [], 0, 0
        for g, m in zip(groups, sizes):
            if rows[g].equality:
                dst.append(n_eq)
                n_eq += m
            else:
                dst.append(n_in)
                n_in += m
        dst.append(n_in)  # where the slip and band rows begin in h_l, h_u
        ints = lambda x: np.asarray(x, dtype=np.int64)  # noqa: E731
        cat = lambda parts: np.concatenate(parts) if parts else np.zeros(0)  # noqa: E731
        quad = p.quadratic_terms

        def values(pattern, constant):  # a pattern's entry values, the constant ones first
            v = np.zeros(pattern.keep.size)
            v[:sum(a.size for a in constant)] = cat(constant)
            return v

        slip_index = p.slip_index if p.slip_rows else np.zeros((0, 10), dtype=np.int64)
        return dict(
            groups=groups, A=[rows[g].A for g in groups], Q=[q.Q for q in quad], fixed=ints(fixed),
            mats=cat([rows[g].A.ravel(order="F") for g in groups]),
            mat_off=ints(np.cumsum([0] + [rows[g].A.size for g in groups])[:-1]),
            mat_m=ints([rows[g].A.shape[0] for g in groups]), mat_n=ints([rows[g].A.shape[1] for g in groups]),
            mat_idx=ints(cat([rows[g].idx for g in groups])),
            idx_off=ints(np.cumsum([0] + [rows[g].idx.size for g in groups])[:-1]),
            to_b=np.array([rows[g].equality for g in groups]), dst_off=ints(dst), n_eq_rows=n_eq,
            quad=cat([q.Q.ravel(order="F") for q in quad]),
            quad_off=ints(np.cumsum([0] + [q.Q.size for q in quad])[:-1]), quad_n=ints([q.idx.size for q in quad]),
            quad_idx=ints(cat([q.idx for q in quad])), quad_ioff=ints(np.cumsum([0] + [q.idx.size for q in quad])[:-1]),
            quad_b=cat([q.b for q in quad]), quad_c=np.array([q.c for q in quad], dtype=float),
            slip_index=np.ascontiguousarray(slip_index, dtype=np.int64),
            P_vals=values(self._P, [self._P_const]), P_start=self._P_const.size,
            A_vals=values(self._A, self._eq_const), A_start=sum(a.size for a in self._eq_const),
            G_vals=values(self._G, self._in_const), G_start=sum(a.size for a in self._in_const),
            q_vals=np.empty(self._q_idx.size),
            sizes=(self.n, qp["b"].size, qp["h_l"].size, self._P.nnz, self._A.nnz, self._G.nnz))

    def _assemble_compiled(self, zbar):
        """:meth:`assemble` by one numba kernel for the pattern set up last, the same floats; None
        if there is none yet, or the program's constant rows or terms were replaced."""
        c = self._compiled_layout_now()
        if c is None:
            return None
        n, nb, nh, nP, nA, nG = c["sizes"]
        out = (np.empty(n), np.empty(n), np.empty(nb), np.empty(nh), np.empty(nh), np.empty(n), np.empty(nP),
               np.empty(nA), np.empty(nG))
        const = self._deviation_values(zbar, c, out)
        if const is None:
            return None
        x_l, x_u, b, h_l, h_u, qv, P_data, A_data, G_data = out
        return {"P": self._P.with_data(P_data), "q": qv, "c": const, "A": self._A.with_data(A_data), "b": b,
                "G": self._G.with_data(G_data), "h_l": h_l, "h_u": h_u, "x_l": x_l, "x_u": x_u}

    def _compiled_layout_now(self):
        """The compiled assembly's layout if it still holds (the program's constant rows and terms
        not replaced since), else None."""
        c, p = self._compiled, self.program
        if c is None or (any(self.rows[g].A is not A for g, A in zip(c["groups"], c["A"]))
                         or any(q.Q is not Q for q, Q in zip(p.quadratic_terms, c["Q"]))):
            return None
        return c

    def _deviation_values(self, zbar, c, out):
        """:func:`.sparse_qp_kernels.deviation_values` about ``zbar`` into ``out`` = (x_l, x_u, b, h_l,
        h_u, q, P, A and G data) for the layout ``c``: the constant c, or None (another pattern)."""
        p, rows = self.program, self.rows
        Q, b2, c2, A, lb2, ub2, Ad, bd2 = p.stage_data_about(zbar)
        if p.slip_rows:
            As, slb, sub = p.slip_data
        else:
            As, slb, sub = np.zeros((0, 4, 10)), np.zeros((0, 4)), np.zeros((0, 4))
        groups = c["groups"]
        status, const = self._qp_kernels.deviation_values(
            zbar, c["mats"], c["mat_off"], c["mat_m"], c["mat_n"], c["mat_idx"], c["idx_off"], c["to_b"], c["dst_off"],
            np.concatenate([rows[g].lb for g in groups]), np.concatenate([rows[g].ub for g in groups]),
            c["quad"], c["quad_off"], c["quad_n"], c["quad_idx"], c["quad_ioff"], c["quad_b"], c["quad_c"],
            self._box_idx, self._box_order, np.concatenate([r.lb for r in self.boxes]),
            np.concatenate([r.ub for r in self.boxes]), c["fixed"],
            Q.ravel(), b2.ravel(), float(np.sum(c2)), np.ascontiguousarray(As), c["slip_index"],
            np.ascontiguousarray(slb), np.ascontiguousarray(sub), A.ravel(), lb2.ravel(), ub2.ravel(), Ad.ravel(),
            bd2.ravel(), self._P.slot, self._P._take, c["P_vals"], c["P_start"], self._A.slot, self._A._take,
            c["A_vals"], c["A_start"], self._G.slot, self._G._take, c["G_vals"], c["G_start"], self._q_idx,
            c["q_vals"], c["n_eq_rows"], *out)
        return float(const) if status == 0 else None

    # ------------------------------------------------------------------ solve
    def reset(self):
        """Drop the PIQP instance: the next QP is set up afresh (its scaling and factorization
        pattern computed on that QP), so what follows does not depend on the QPs before."""
        self._solver = None

    def solve(self, zbar, warm: bool = False):
        """Solve the QP about the plan ``zbar``; the result's solution is Δ (``warm``: ignored, PIQP
        keeps its own state between QPs)."""
        import piqp
        qp = self.assemble(zbar)
        args = dict(P=qp["P"], c=qp["q"], A=qp["A"], b=qp["b"], G=qp["G"], h_l=qp["h_l"], h_u=qp["h_u"],
                    x_l=qp["x_l"], x_u=qp["x_u"])
        try:
            if self._solver is None:
                self._solver = piqp.SparseSolver()
                self._solver.settings.verbose = False
                for name, value in self.options.items():
                    setattr(self._solver.settings, name, value)
                self._solver.setup(**args)
            else:
                self._solver.update(**args)
            status = self._solver.solve()
        except (ValueError, RuntimeError, TypeError):  # refused data: a failed solve, not a crash
            self._solver = None
            return SolverResult(SolutionResult.kSolverSpecificError, float("nan"), np.zeros(self.n))
        res = self._solver.result
        self.iterations = int(res.info.iter)
        code = _STATUS.get(status.name if hasattr(status, "name") else str(status), SolutionResult.kSolverSpecificError)
        return self._result(code, qp, np.array(res.x))

    def _result(self, code, qp, x):
        """The SolverResult of Δ = ``x`` for ``qp``, its cost ½ xᵀPx + qᵀx + c read lazily from the
        upper triangle's entries (off-diagonal ones count twice in P), on copies: the arrays are
        reused by the next QP."""
        w, q, c = self._P.half_weights * qp["P"].data, qp["q"].copy(), qp["c"]
        rows, cols = self._P.indices, self._P.columns
        return SolverResult(code, lambda: float(np.dot(w * x[rows], x[cols]) + q @ x + c), x)


_STATUS = {"PIQP_SOLVED": SolutionResult.kSolutionFound,
           "PIQP_MAX_ITER_REACHED": SolutionResult.kIterationLimit,
           "PIQP_PRIMAL_INFEASIBLE": SolutionResult.kInfeasibleConstraints,
           "PIQP_DUAL_INFEASIBLE": SolutionResult.kUnbounded}
