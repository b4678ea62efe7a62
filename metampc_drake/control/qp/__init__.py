"""Quadratic programs in stage form and the solvers behind one interface (docs/mpcc.md, "The QP in
stage form"): :class:`~.stage_qp.StageQp` is the value a solver takes, :func:`make_qp_solver`
gives a solver by name — ``clarabel`` (through Drake, the reference), ``piqp`` (``pip install
piqp``) or ``riccati`` (a Riccati interior point compiled with numba) — whose ``solve(qp, warm)``
returns a :class:`~.stage_qp.QpResult` and ``reset()`` forgets what the last QPs left behind."""

from __future__ import annotations

from .stage_qp import FAILED, INFEASIBLE, ITERATION_LIMIT, SOLVED, QpResult, StageQp, StageStructure

__all__ = ["QP_SOLVERS", "make_qp_solver", "qp_solver_available", "StageQp", "StageStructure", "QpResult",
           "SOLVED", "ITERATION_LIMIT", "INFEASIBLE", "FAILED"]

#: the QP solvers by name
QP_SOLVERS = ("clarabel", "piqp", "riccati")


def qp_solver_available(name: str) -> bool:
    """Whether the QP solver ``name`` can run here (PIQP and the compiled layer are optional)."""
    from importlib.util import find_spec
    if name == "piqp":
        return find_spec("piqp") is not None
    if name == "riccati":
        from ...compiled import available
        return available()
    return name == "clarabel"


def make_qp_solver(name: str, options=None):
    """The QP solver ``name`` (one of :data:`QP_SOLVERS`) with ``options`` (its settings by name)."""
    if name not in QP_SOLVERS:
        raise ValueError(f"unknown QP solver {name!r}; choose one of {', '.join(QP_SOLVERS)}")
    if not qp_solver_available(name):
        package = {"piqp": "piqp", "riccati": "numba"}[name]
        raise RuntimeError(f"QP solver {name!r} needs the {package} package: pip install {package}")
    if name == "clarabel":
        from .clarabel import ClarabelQpSolver
        return ClarabelQpSolver(options)
    if name == "piqp":
        from .piqp import PiqpSolver
        return PiqpSolver(options)
    from .riccati import RiccatiSolver
    return RiccatiSolver(options)
