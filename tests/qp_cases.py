"""Shared cases of the QP tests (``test_qp.py``, ``test_riccati_ip.py``): the base
tires, Clarabel at tight tolerances, an MPCC in the races' form after a cold start, and
linearization points perturbed from its plan."""

from __future__ import annotations

import numpy as np
from pydrake.solvers import ClarabelSolver, SolverOptions

from metampc_drake.control.mpcc import ground_truth_mpcc
from metampc_drake.models import tires as tr

TIRES = tr.base_tire_pair()
TIGHT_CLARABEL = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "tol_ktratio": 1e-8,
                  "iterative_refinement_enable": True}


def tight_clarabel() -> SolverOptions:
    """TIGHT_CLARABEL as Drake solver options."""
    options = SolverOptions()
    for name, value in TIGHT_CLARABEL.items():
        options.SetOption(ClarabelSolver().solver_id(), name, value)
    return options


def prepared(track, horizon=10, **settings):
    """An RTI MPCC in the races' form (slip bound; ``settings`` to ground_truth_mpcc) after a cold
    start, and the plan of that cold start."""
    mpcc, alpha = ground_truth_mpcc(track, TIRES, horizon=horizon, solver="rti", **settings)
    p0 = track.position(0.3)
    x0 = np.array([p0[0], p0[1], float(track.heading(0.3)), 1.5, 0.0, 0.0])
    sol, z = mpcc.solve(x0, alpha)
    assert sol.success
    return mpcc, alpha, z


def perturbed(p, z, rng):
    """A linearization point near the plan ``z`` of layout ``p``: half the variables moved by
    N(0, 1e-3²), the pinned ones (x_0, θ_0, u_prev, α) kept."""
    zbar = z + 1e-3 * rng.normal(size=p.num_vars) * (rng.random(p.num_vars) < 0.5)
    zbar[p.ix[:6]], zbar[p.ith[0]], zbar[p.iup], zbar[p.ia] = z[p.ix[:6]], z[p.ith[0]], z[p.iup], z[p.ia]
    return zbar
