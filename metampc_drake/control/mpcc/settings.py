"""The MPCC's settings: cost weights, bounds and frozen option groups (paper §4.2; Liniger et al.
2015).  One :class:`MpccSettings` value describes a controller completely, so that two programs
built from the same settings (the lean NLP path's NLP and its warm-start QP) solve the same
problem.  The formulation the numbers refer to is in docs/mpcc.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Mapping, Optional

import numpy as np

from ...config.defaults import MODEL_BACKENDS
from ..qp import QP_SOLVERS
from ...models.race_car import VX_MIN

__all__ = [
    "MpccWeights", "MpccBounds", "NlpOptions", "RtiOptions", "ColdStart", "MpccSettings",
    "SOLVERS", "QP_SOLVERS", "MODEL_BACKENDS", "DEFAULT_SNOPT_OPTIONS", "DEFAULT_IPOPT_OPTIONS", "DEFAULT_QP_OPTIONS",
    "DEFAULT_QP_WARM_START", "default_solver_options",
]

#: SNOPT options (names as in the SNOPT manual) set unless ``solver_options`` overrides them.
#: The optimality tolerance is loose on purpose: the cost is O(1) and SNOPT's quasi-Newton
#: Hessian needs more major iterations for a tighter one.
DEFAULT_SNOPT_OPTIONS = {
    "Major optimality tolerance": 1e-2,
    "Major feasibility tolerance": 1e-6,
    "Minor feasibility tolerance": 1e-6,
    "Major iterations limit": 300,
    "Iterations limit": 20000,
    # no finite-difference check of the gradients at the start (the derivatives are tested in
    # tests/test_mpcc.py)
    "Verify level": -1,
}
#: IPOPT options set unless ``solver_options`` overrides them: a warm-start-friendly monotone
#: barrier started at a small μ with small bound pushes, "acceptable" termination at 1e-2.
DEFAULT_IPOPT_OPTIONS = {
    "tol": 1e-4,
    "acceptable_tol": 1e-2,
    "acceptable_iter": 2,
    "acceptable_constr_viol_tol": 1e-5,
    "max_iter": 500,
    "mu_strategy": "monotone",
    "mu_init": 1e-5,
    "bound_push": 1e-8,
    "bound_frac": 1e-8,
    "print_level": 0,
}
#: RTI QPs (in deviation variables) that warm-start each warm NLP solve (the lean NLP path).
DEFAULT_QP_WARM_START = 2
#: ``solver`` choices: the full NLP with SNOPT or IPOPT, or the real-time iteration (QP).
SOLVERS = ("snopt", "ipopt", "rti")
#: QP solver options of the RTI mode: interior-point tolerances looser than Clarabel's defaults,
#: no iterative refinement of the KKT solves; PIQP to the same residual and gap tolerances as
#: Clarabel, its Ruiz scaling computed on the first QP and kept (the later QPs differ in values only);
#: the Riccati interior point to residuals of 1e-6 (∞-norm) and a complementarity gap of 1e-5.
DEFAULT_QP_OPTIONS = {
    "clarabel": {"tol_gap_abs": 1e-5, "tol_gap_rel": 1e-5, "tol_feas": 1e-6, "tol_ktratio": 1e-4,
                 "iterative_refinement_enable": False},
    "piqp": {"eps_abs": 1e-6, "eps_rel": 1e-6, "eps_duality_gap_abs": 1e-5, "eps_duality_gap_rel": 1e-5,
             "preconditioner_reuse_on_update": True},
    "riccati": {"tol": 1e-6, "gap_tol": 1e-5, "max_iter": 50},
}


def default_solver_options(solver: str, qp_solver: str = "clarabel") -> dict:
    """A copy of the options the MPCC sets for ``solver`` (``qp_solver`` in RTI mode) unless
    ``solver_options`` overrides them."""
    if solver == "rti":
        return dict(DEFAULT_QP_OPTIONS[qp_solver])
    return dict(DEFAULT_SNOPT_OPTIONS if solver == "snopt" else DEFAULT_IPOPT_OPTIONS)


class _Replace:
    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class MpccWeights(_Replace):
    """Cost weights (docs/mpcc.md, "Cost"); errors in m, θ in m, v_θ in m/s, T unitless, δ in
    rad, rates per control step."""

    q_c: float = 0.3  #: contouring error² (1/m²)
    q_l: float = 100.0  #: lag error²
    q_v: float = 1.0  #: progress reward per metre
    terminal_factor: float = 1.0  #: multiplies q_c, q_l at stage N
    r_T: float = 1e-3
    r_delta: float = 1e-2
    r_vs: float = 1e-4
    r_dT: float = 1e-2
    r_ddelta: float = 1.0
    r_dvs: float = 1e-3
    slack_l1: float = 100.0  #: ρ_1, exact-penalty weight of the track slack
    slack_l2: float = 1e4  #: ρ_2


@dataclass(frozen=True)
class MpccBounds(_Replace):
    """Input, rate and speed bounds (Liniger's ORCA ``bounds.json`` for T, δ and the rates)."""

    T_min: float = -0.1
    T_max: float = 1.0
    delta_max: float = 0.35  #: rad
    dT_max: float = 15.0  #: 1/s  (× Ts per step)
    ddelta_max: float = 15.0  #: rad/s
    vx_min: float = 0.05  #: m/s, k = 1..N
    #: low-speed steering limit: |δ_k| ≤ delta_max · clip((v̄_k − lo)/(hi − lo), 0, 1) with v̄_k
    #: the guess's speed at stage k (off when hi ≤ lo)
    steer_speed_lo: float = 0.0
    steer_speed_hi: float = 0.0
    v_max: float = 5.0  #: m/s, bounds v_x (k = 1..N) and v_θ
    #: rad, soft bound |s_f,k|, |s_r,k| ≤ slip_max on the slip angles of stages k = 0..N−1, at the
    #: track slack's exact-penalty weights: the range the tire model is trusted on (None: no bound)
    slip_max: Optional[float] = None

    def __post_init__(self):
        if self.slip_max is not None:
            if not (np.isfinite(self.slip_max) and 0.0 < self.slip_max < np.pi / 2):
                raise ValueError(f"slip_max must be an angle in (0, π/2) rad or None, got {self.slip_max!r}")
            object.__setattr__(self, "slip_max", float(self.slip_max))


@dataclass(frozen=True)
class NlpOptions(_Replace):
    """The lean NLP path of SNOPT / IPOPT: ``qp_warm_start`` RTI QPs of the same problem before a
    warm solve (0: the NLP from the shifted plan), then SNOPT passes capped at
    ``warm_major_iterations`` major iterations (each continued from the last), then an uncapped one."""

    qp_warm_start: int = DEFAULT_QP_WARM_START
    warm_major_iterations: tuple = (3, 3, 3, 3)

    def __post_init__(self):
        caps = np.atleast_1d(self.warm_major_iterations if self.warm_major_iterations is not None else [])
        object.__setattr__(self, "qp_warm_start", int(self.qp_warm_start))
        object.__setattr__(self, "warm_major_iterations", tuple(int(c) for c in caps if int(c) > 0))


@dataclass(frozen=True)
class RtiOptions(_Replace):
    """The real-time iteration (docs/mpcc.md, "RTI"): ``iterations`` QPs per step
    (``cold_iterations`` on a cold start, stopping once a step is below ``step_tol``), each solved by
    ``qp_solver`` (:data:`QP_SOLVERS`), failure above a dynamics residual of ``max_residual``
    (``extra_iterations`` QPs added while it is), soft step bounds ``step_u`` = (|ΔT|, |Δδ|),
    ``step_x`` = (|Δv_x|, |Δv_y|, |Δω|), the track re-linearized about each iterate
    (``relinearize_track``), the band narrowed by ``tightening`` (m) on each side; with the Riccati
    solver a warm step's QPs after its first start from the multipliers of the one before
    (``warm_multipliers``)."""

    qp_solver: str = "clarabel"
    iterations: int = 1
    cold_iterations: int = 30
    step_tol: float = 1e-4
    max_residual: float = 0.5
    extra_iterations: int = 0
    step_u: tuple = (0.3, 0.05)
    step_x: tuple = (0.3, 0.1, 1.0)
    relinearize_track: bool = True
    tightening: float = 0.0
    warm_multipliers: bool = True

    def __post_init__(self):
        if self.qp_solver not in QP_SOLVERS:
            raise ValueError(f"unknown qp_solver {self.qp_solver!r}; choose one of "
                             f"{', '.join(QP_SOLVERS)}")
        if not (np.isfinite(self.tightening) and self.tightening >= 0.0):
            raise ValueError(f"rti_tightening must be a finite distance ≥ 0 m, got {self.tightening!r}")
        for name, kind in (("iterations", int), ("cold_iterations", int), ("step_tol", float),
                           ("max_residual", float), ("extra_iterations", int),
                           ("relinearize_track", bool), ("tightening", float),
                           ("warm_multipliers", bool)):
            object.__setattr__(self, name, kind(getattr(self, name)))
        if self.iterations < 1 or self.cold_iterations < 1 or self.extra_iterations < 0:
            raise ValueError(f"RTI iterations must be ≥ 1 and extra iterations ≥ 0, got {self.iterations}, "
                             f"{self.cold_iterations} (cold), {self.extra_iterations} (extra)")
        object.__setattr__(self, "step_u", tuple(float(v) for v in self.step_u))
        object.__setattr__(self, "step_x", tuple(float(v) for v in self.step_x))


@dataclass(frozen=True)
class ColdStart(_Replace):
    """The cold start: up to ``iterations`` NLP solves re-linearizing the track about the last
    answer (stop once θ moves less than ``theta_tol`` m), a pure-pursuit guess at ``speed`` (m/s
    on the tightest corner), a cold retry after ``restart_after`` consecutive failures (0: never),
    a local re-projection of θ_0 when its lag error exceeds ``reproject_lag`` (m)."""

    iterations: int = 5
    speed: float = 1.0
    restart_after: int = 3
    reproject_lag: float = 0.05
    theta_tol: float = 0.01

    def __post_init__(self):
        for name, kind in (("iterations", int), ("speed", float), ("restart_after", int),
                           ("reproject_lag", float), ("theta_tol", float)):
            object.__setattr__(self, name, kind(getattr(self, name)))


#: the flat names of :meth:`MpccSettings.make`: field of an option group
_GROUPS = {
    "nlp": {"qp_warm_start": "qp_warm_start", "warm_major_iterations": "warm_major_iterations"},
    "rti": {"qp_solver": "qp_solver", "rti_iterations": "iterations",
            "rti_cold_iterations": "cold_iterations", "rti_step_tol": "step_tol",
            "rti_max_residual": "max_residual", "rti_extra_iterations": "extra_iterations",
            "rti_step_u": "step_u", "rti_step_x": "step_x",
            "rti_relinearize_track": "relinearize_track",
            "rti_tightening": "tightening", "rti_warm_multipliers": "warm_multipliers"},
    "bounds": {"slip_max": "slip_max", "v_max": "v_max"},
    "cold": {"cold_iterations": "iterations", "cold_speed": "speed",
             "cold_restart_after": "restart_after", "reproject_lag": "reproject_lag",
             "cold_theta_tol": "theta_tol"},
}


@dataclass(frozen=True)
class MpccSettings(_Replace):
    """Everything that defines an MPCC besides the track, the tire features and the car: ``horizon``
    N stages of ``Ts`` s, the band ``margin`` (m), the RK4 substep range per stage
    (``substeps`` .. ``max_substeps``, chosen per solve), the ``trust_region`` |θ − θ̄| (m), the slip
    clamp ``vx_min``, ``weights``, ``bounds``, the ``solver`` ("snopt" | "ipopt": the NLP, "rti":
    one QP per iteration) with ``solver_options`` over its defaults, the failure rules
    (``accept_feasible_iterate``: an NLP stopped by its iteration limit at a point feasible to
    ``feasibility_tol`` counts as a success), the option groups ``nlp``, ``rti``, ``cold``, and the
    cautious mode's ``cautious`` κ and ``cautious_cap``.

    ``MpccSettings.make(solver="rti", horizon=30, qp_solver="piqp")`` builds one from the flat
    names (``rti_*`` of :class:`RtiOptions`, ``cold_*`` of :class:`ColdStart`, ``qp_warm_start``
    and ``warm_major_iterations`` of :class:`NlpOptions`, ``slip_max`` and ``v_max`` of
    :class:`MpccBounds`); :meth:`replace` takes the same names.
    """

    horizon: int = 25
    Ts: float = 1.0 / 30.0
    margin: float = 0.03  #: nominal distance of the car's centre from each edge (m)
    substeps: int = 1
    max_substeps: int = 16
    trust_region: float = 0.2
    vx_min: Optional[float] = VX_MIN
    weights: MpccWeights = field(default_factory=MpccWeights)
    bounds: MpccBounds = field(default_factory=MpccBounds)
    solver: str = "snopt"
    solver_options: Optional[Mapping] = None
    accept_feasible_iterate: bool = True
    feasibility_tol: float = 1e-5
    nlp: NlpOptions = field(default_factory=NlpOptions)
    rti: RtiOptions = field(default_factory=RtiOptions)
    cold: ColdStart = field(default_factory=ColdStart)
    #: the cautious mode's κ: slip bound and band tightened by κ standard deviations of the
    #: predicted tire force (:mod:`.cautious`; 0: off), the band by at most ``cautious_cap`` (m)
    cautious: float = 0.0
    cautious_cap: float = 0.05
    #: how the RTI linearization evaluates the model: "numpy", or "numba" (compiled; ``pip install
    #: numba``; equal to round-off)
    model_backend: str = "numpy"

    def __post_init__(self):
        if self.horizon < 2:
            raise ValueError(f"horizon must be ≥ 2, got {self.horizon}")
        if self.substeps < 1:
            raise ValueError("substeps must be ≥ 1")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; choose one of {', '.join(SOLVERS)}")
        if self.model_backend not in MODEL_BACKENDS:
            raise ValueError(f"unknown model_backend {self.model_backend!r}; choose one of {', '.join(MODEL_BACKENDS)}")
        if self.rti.tightening and self.solver != "rti":
            raise ValueError(f"rti_tightening is for solver='rti' (got solver={self.solver!r})")
        object.__setattr__(self, "horizon", int(self.horizon))
        object.__setattr__(self, "Ts", float(self.Ts))
        object.__setattr__(self, "margin", float(self.margin))
        object.__setattr__(self, "substeps", int(self.substeps))
        object.__setattr__(self, "max_substeps", max(int(self.max_substeps), int(self.substeps)))
        object.__setattr__(self, "trust_region", float(self.trust_region))
        object.__setattr__(self, "accept_feasible_iterate", bool(self.accept_feasible_iterate))
        object.__setattr__(self, "feasibility_tol", float(self.feasibility_tol))
        for name in ("cautious", "cautious_cap"):
            value = float(getattr(self, name))
            if not (np.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number ≥ 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "weights", self.weights or MpccWeights())
        object.__setattr__(self, "bounds", self.bounds or MpccBounds())
        if self.solver_options is not None:
            object.__setattr__(self, "solver_options", dict(self.solver_options))

    @property
    def is_rti(self) -> bool:
        return self.solver == "rti"

    @property
    def qp_warm_start(self) -> int:
        """QPs of the lean NLP path's warm start (always 0 in RTI mode)."""
        return 0 if self.is_rti else self.nlp.qp_warm_start

    @property
    def band_margin(self) -> float:
        """The distance from each edge that the program keeps: ``margin`` plus the RTI tightening."""
        return self.margin + self.rti.tightening

    def replace(self, **changes) -> "MpccSettings":
        """A copy with ``changes``: fields, whole groups, or the flat names of :meth:`make`."""
        if "qp_warm_start" in changes and changes["qp_warm_start"] is None:  # None: the default
            changes["qp_warm_start"] = DEFAULT_QP_WARM_START
        groups = {}
        for group, names in _GROUPS.items():
            picked = {names[k]: changes.pop(k) for k in list(changes) if k in names}
            if picked:
                groups[group] = (changes.pop(group, None) or getattr(self, group)).replace(**picked)
        return dataclasses.replace(self, **changes, **groups)

    @classmethod
    def make(cls, **changes) -> "MpccSettings":
        """The default settings with ``changes`` (see :meth:`replace`)."""
        return cls().replace(**changes)

    def qp_settings(self) -> "MpccSettings":
        """The settings of the lean NLP path's warm-start QP program: the same problem (model,
        track, weights, bounds, band, trust region), solved by ``nlp.qp_warm_start`` RTI QPs about
        the guess's track linearization, with the QP solver's default options."""
        return dataclasses.replace(
            self, solver="rti", solver_options=None,
            rti=self.rti.replace(iterations=self.nlp.qp_warm_start, relinearize_track=False,
                                 extra_iterations=0, tightening=0.0))
