"""The MPCC's plan: one decision vector z of every variable of the horizon (docs/mpcc.md,
"Variables"), shared by the NLP (whose MathematicalProgram's decision vector it is) and the RTI.

Per stage the state x_k (k = 0..N), progress θ_k, input u_k = (T_k, δ_k) and virtual speed v_θ,k
(k < N), the track slack σ_k of stage k + 1, the previous input u_prev (pinned), the tire
weights α (pinned) and, with a slip bound, the slip slacks ε_k = (ε_f,k, ε_r,k).  Matrix variables
are stored column-major, as a Drake MathematicalProgram stores them.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PlanLayout"]


class PlanLayout:
    """The index maps of a plan of ``N`` stages, ``E`` tire weights and (``slip``) the slip slacks:
    ``ix`` ((N+1)·6, row-major over (k, i)), ``ith``, ``iu`` (N·2, row-major), ``ivs``, ``isl``,
    ``iup``, ``ia``, ``islip`` (N·2, row-major; empty without the bound), and ``num_vars``."""

    def __init__(self, N: int, E: int, slip: bool):
        self.N, self.E, self.slip = int(N), int(E), bool(slip)
        N = self.N
        off = 0

        def matrix(rows, cols):  # column-major storage, row-major index order
            nonlocal off
            idx = off + np.arange(cols)[None, :] * rows + np.arange(rows)[:, None]
            off += rows * cols
            return idx.ravel()

        def vector(n):
            nonlocal off
            idx = off + np.arange(n)
            off += n
            return idx

        self.ix = matrix(N + 1, 6)
        self.ith = vector(N + 1)
        self.iu = matrix(N, 2)
        self.ivs = vector(N)
        self.isl = vector(N)
        self.iup = vector(2)
        self.ia = vector(self.E)
        self.islip = matrix(N, 2) if self.slip else np.zeros(0, dtype=np.int64)
        self.num_vars = off

    def states_of(self, z) -> np.ndarray:
        return np.asarray(z)[self.ix].reshape(self.N + 1, 6)

    def inputs_of(self, z) -> np.ndarray:
        return np.asarray(z)[self.iu].reshape(self.N, 2)

    def theta_of(self, z) -> np.ndarray:
        return np.asarray(z)[self.ith]
