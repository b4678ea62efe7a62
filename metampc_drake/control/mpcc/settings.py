"""The MPCC's settings: cost weights, bounds and frozen option groups (paper §4.2; Liniger et al.
2015).  One :class:`MpccSettings` value describes a controller completely, so that two programs
built from the same settings (the lean NLP path's NLP and its warm-start QP) solve the same
problem.  Its defaults are the product's: ``MpccSettings()`` is the controller ``metampc race``
runs (the real-time iteration, two QPs a step, the races' band, slip and speed bounds, the fastest
QP solver and model backend installed).  Every field says what it accepts
(:mod:`metampc_drake.config.fields`: one place validates each value); docs/mpcc.md, "Settings",
lists them and the formulation the numbers refer to.
"""

from __future__ import annotations

from dataclasses import dataclass

from ...compiled import BACKENDS as MODEL_BACKENDS
from ...compiled import default_backend
from ...config.fields import Settings, setting
from ...models.race_car import VX_MIN
from ..qp import QP_SOLVERS, qp_solver_available

__all__ = [
    "MpccWeights", "MpccBounds", "NlpOptions", "RtiOptions", "ColdStart", "MpccSettings",
    "SOLVERS", "QP_SOLVERS", "MODEL_BACKENDS", "DEFAULT_SNOPT_OPTIONS", "DEFAULT_IPOPT_OPTIONS", "DEFAULT_QP_OPTIONS",
    "DEFAULT_QP_WARM_START", "default_solver_options", "default_qp_solver",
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


def default_qp_solver() -> str:
    """The fastest QP solver installed: the Riccati interior point (numba), else PIQP, else Clarabel
    (docs/mpcc.md, "QP solvers")."""
    return next(name for name in ("riccati", "piqp", "clarabel") if qp_solver_available(name))


@dataclass(frozen=True)
class MpccWeights(Settings):
    """Cost weights (docs/mpcc.md, "Cost"); errors in m, θ in m, v_θ in m/s, T unitless, δ in
    rad, rates per control step."""

    q_c: float = setting(0.3, lo=0.0, doc="weight of the contouring error²", unit="1/m²")
    q_l: float = setting(100.0, lo=0.0, doc="weight of the lag error²", unit="1/m²")
    q_v: float = setting(1.0, lo=0.0, doc="progress reward per metre", unit="1/m")
    terminal_factor: float = setting(1.0, lo=0.0, doc="multiplies q_c and q_l at stage N")
    r_T: float = setting(1e-3, lo=0.0, lo_open=True, doc="weight of the throttle T²")
    r_delta: float = setting(1e-2, lo=0.0, lo_open=True, doc="weight of the steering δ²", unit="1/rad²")
    r_vs: float = setting(1e-4, lo=0.0, lo_open=True, doc="weight of the virtual speed v_θ²", unit="s²/m²")
    r_dT: float = setting(1e-2, lo=0.0, doc="weight of the throttle's change per step²")
    r_ddelta: float = setting(1.0, lo=0.0, doc="weight of the steering's change per step²", unit="1/rad²")
    r_dvs: float = setting(1e-3, lo=0.0, doc="weight of v_θ's change per step²", unit="s²/m²")
    slack_l1: float = setting(100.0, lo=0.0, doc="ρ_1, linear exact-penalty weight of every slack (band, slip, steps)")
    slack_l2: float = setting(1e4, lo=0.0, lo_open=True, doc="ρ_2, quadratic penalty weight of every slack")


@dataclass(frozen=True)
class MpccBounds(Settings):
    """Input, rate and speed bounds (Liniger's ORCA ``bounds.json`` for T, δ, the rates and v_x)."""

    T_min: float = setting(-0.1, lo=-1.0, hi=1.0, doc="least throttle")
    T_max: float = setting(1.0, lo=-1.0, hi=1.0, doc="largest throttle")
    delta_max: float = setting(0.35, lo=0.0, hi=1.5, lo_open=True, doc="largest steering angle |δ|", unit="rad")
    dT_max: float = setting(15.0, lo=0.0, lo_open=True, doc="largest throttle rate (× Ts per step)", unit="1/s")
    ddelta_max: float = setting(15.0, lo=0.0, lo_open=True, doc="largest steering rate (× Ts per step)", unit="rad/s")
    v_min: float = setting(0.05, lo=0.0, doc="least speed v_x at stages 1..N", unit="m/s")
    steer_speed_lo: float = setting(0.0, lo=0.0, doc="low-speed steering limit: |δ_k| ≤ delta_max · clip((v̄_k − lo)/"
                                    "(hi − lo), 0, 1) at the guess's speed v̄_k (off when hi ≤ lo)", unit="m/s")
    steer_speed_hi: float = setting(0.0, lo=0.0, doc="the low-speed steering limit's upper speed", unit="m/s")
    v_max: float = setting(3.5, lo=0.5, hi=20.0, doc="largest speed v_x (stages 1..N) and v_θ (Liniger's ORCA MPCC's "
                           "bound on v_x)", unit="m/s")
    slip_max: float | None = setting(0.4, lo=0.0, hi=1.5, lo_open=True, hi_open=True, optional=True,
                                     doc="soft bound |s_f|, |s_r| ≤ slip_max on the slip angles of stages 0..N−1 "
                                         "(the slips the meta-training data cover; none: no bound)", unit="rad")

    def check(self):
        if self.T_min >= self.T_max:
            raise ValueError(f"T_min ({self.T_min:g}) must be below T_max ({self.T_max:g})")
        if self.v_min >= self.v_max:
            raise ValueError(f"v_min ({self.v_min:g}) must be below v_max ({self.v_max:g})")


@dataclass(frozen=True)
class NlpOptions(Settings):
    """The lean NLP path of SNOPT / IPOPT: ``qp_warm_start`` RTI QPs of the same problem before a
    warm solve (0: the NLP from the shifted plan), then SNOPT passes capped at
    ``warm_major_iterations`` major iterations (each continued from the last), then an uncapped one."""

    qp_warm_start: int = setting(DEFAULT_QP_WARM_START, kind=int, lo=0, hi=10,
                                 doc="RTI QPs that warm-start each warm NLP solve (0: from the shifted plan)")
    warm_major_iterations: tuple = setting((3.0, 3.0, 3.0, 3.0), kind=tuple, lo=1.0, hi=1000.0,
                                           doc="SNOPT's capped passes: their major-iteration limits")

    def check(self):
        object.__setattr__(self, "warm_major_iterations", tuple(int(c) for c in self.warm_major_iterations))


@dataclass(frozen=True)
class RtiOptions(Settings):
    """The real-time iteration (docs/mpcc.md, "RTI"): ``iterations`` QPs per step
    (``cold_iterations`` on a cold start, stopping once a step is below ``step_tol``), each solved by
    ``qp_solver``, failure above a dynamics residual of ``max_residual`` (``extra_iterations`` QPs
    added while it is), soft step bounds, the track re-linearized about each iterate, the band
    narrowed by ``band_tightening`` on each side, warm multipliers for the Riccati solver."""

    qp_solver: str = setting(kind=str, choices=QP_SOLVERS, default_factory=default_qp_solver,
                             default_text="riccati, else piqp, else clarabel",
                             doc="the QP solver: clarabel (through Drake), piqp or riccati (numba); default: the "
                                 "fastest installed")
    iterations: int = setting(2, kind=int, lo=1, hi=10, doc="QPs per control step (the second re-linearizes about "
                              "the first's plan)")
    cold_iterations: int = setting(30, kind=int, lo=1, hi=200, doc="QPs of a cold start")
    step_tol: float = setting(1e-4, lo=0.0, doc="stop a step's QPs once no state or input moves more than this")
    max_residual: float = setting(0.5, lo=0.0, lo_open=True, doc="a plan whose dynamics residual exceeds this fails")
    extra_iterations: int = setting(2, kind=int, lo=0, hi=10, doc="QPs added while a plan breaks the dynamics by more "
                                    "than max_residual (the SQP continued instead of a failed step)")
    step_u: tuple = setting((0.3, 0.05), kind=tuple, length=2, lo=0.0, lo_open=True,
                            doc="soft step bounds (|ΔT|, |Δδ|) of one QP")
    step_x: tuple = setting((0.3, 0.1, 1.0), kind=tuple, length=3, lo=0.0, lo_open=True,
                            doc="soft step bounds (|Δv_x|, |Δv_y|, |Δω|) of one QP")
    relinearize_track: bool = setting(True, kind=bool, doc="re-linearize the track about each QP's plan")
    band_tightening: float = setting(0.0, lo=0.0, hi=1.0, doc="narrow the band by this on each side (the violation is "
                                     "still measured against the untightened band)", unit="m")
    warm_multipliers: bool = setting(True, kind=bool, doc="a step's later QPs start the Riccati interior point from "
                                     "the multipliers of the one before")


@dataclass(frozen=True)
class ColdStart(Settings):
    """The cold start: up to ``iterations`` NLP solves re-linearizing the track about the last
    answer (stop once θ moves less than ``theta_tol``), a pure-pursuit guess at ``speed`` on the
    tightest corner, a cold retry after ``restart_after`` consecutive failures (0: never), a local
    re-projection of θ_0 when its lag error exceeds ``reproject_lag``."""

    iterations: int = setting(5, kind=int, lo=1, hi=50, doc="NLP solves of a cold start, each re-linearizing the track")
    speed: float = setting(1.0, lo=0.0, lo_open=True, doc="the pure-pursuit guess's speed on the tightest corner",
                           unit="m/s")
    restart_after: int = setting(3, kind=int, lo=0, hi=1000, doc="cold retry after this many consecutive failures "
                                 "(0: never)")
    reproject_lag: float = setting(0.05, lo=0.0, lo_open=True, doc="re-project θ_0 when its lag error exceeds this",
                                   unit="m")
    theta_tol: float = setting(0.01, lo=0.0, lo_open=True, doc="a cold start stops once θ moves less than this",
                               unit="m")


@dataclass(frozen=True)
class MpccSettings(Settings):
    """Everything that defines an MPCC besides the track, the tire features and the car (field by
    field in docs/mpcc.md, "Settings"; the defaults are the product's: module docstring).

    The band: the car's centre stays within ``band`` of the centre line (at the track's narrowest)
    and at least ``edge_margin`` from each edge (:meth:`edge_distance`).  ``replace`` takes fields
    and groups (``rti={"qp_solver": "piqp"}``), ``set`` one dotted path (``"rti.iterations"``)."""

    horizon: int = setting(25, kind=int, lo=2, hi=200, doc="N stages of the horizon")
    Ts: float = setting(1.0 / 30.0, lo=0.0, hi=1.0, lo_open=True, doc="the stage's time step (the control period)",
                        unit="s")
    band: float | None = setting(0.14, lo=0.0, lo_open=True, optional=True,
                                 doc="keep the car's centre within this of the centre line at the track's narrowest "
                                     "(Liniger's ORCA MPCC: 0.14 m); none: the whole track less edge_margin", unit="m")
    edge_margin: float = setting(0.03, lo=0.0, doc="the least distance of the car's centre from each edge", unit="m")
    substeps: int = setting(1, kind=int, lo=1, hi=64, doc="the least RK4 substeps per stage (chosen per solve)")
    max_substeps: int = setting(16, kind=int, lo=1, hi=64, doc="the most RK4 substeps per stage")
    trust_region: float = setting(0.2, lo=0.0, lo_open=True, doc="the bound on |θ − θ̄| about the track "
                                  "linearization", unit="m")
    vx_min: float | None = setting(VX_MIN, lo=0.0, lo_open=True, optional=True,
                                   doc="the model's slip-angle clamp max(v_x, vx_min) (none: no clamp)", unit="m/s")
    weights: MpccWeights = setting(kind=MpccWeights, doc="cost weights")
    bounds: MpccBounds = setting(kind=MpccBounds, doc="input, rate, speed and slip bounds")
    solver: str = setting("rti", kind=str, choices=SOLVERS, doc="rti (the real-time iteration), or the NLP by snopt "
                          "or ipopt")
    solver_options: dict | None = setting(None, kind=dict, optional=True,
                                          doc="options of the solver (of the QP solver with rti) over its defaults")
    accept_feasible_iterate: bool = setting(True, kind=bool, doc="an NLP or QP stopped by its iteration limit at a "
                                            "feasible point counts as a success")
    feasibility_tol: float = setting(1e-5, lo=0.0, lo_open=True, doc="the tolerance of that feasibility")
    nlp: NlpOptions = setting(kind=NlpOptions, doc="the lean NLP path")
    rti: RtiOptions = setting(kind=RtiOptions, doc="the real-time iteration")
    cold: ColdStart = setting(kind=ColdStart, doc="the cold start")
    cautious: float = setting(0.0, lo=0.0, doc="the cautious mode's κ: slip bound and band tightened by κ standard "
                              "deviations of the predicted tire force (0: off)")
    cautious_cap: float = setting(0.05, lo=0.0, doc="the most the cautious mode narrows the band", unit="m")
    model_backend: str = setting(kind=str, choices=MODEL_BACKENDS, default_factory=default_backend,
                                 default_text="numba where installed, else numpy",
                                 doc="numpy, or numba (compiled, equal to round-off); default: numba where installed")

    def check(self):
        if self.max_substeps < self.substeps:
            raise ValueError(f"max_substeps ({self.max_substeps}) must be at least substeps ({self.substeps})")
        if self.rti.band_tightening and self.solver != "rti":
            raise ValueError(f"rti.band_tightening is for solver rti (got solver {self.solver})")
        if self.model_backend == "numba" and not default_backend() == "numba":
            raise ValueError("model_backend numba needs the numba package: pip install numba")
        if not qp_solver_available(self.rti.qp_solver):
            package = {"piqp": "piqp", "riccati": "numba"}[self.rti.qp_solver]
            raise ValueError(f"rti.qp_solver {self.rti.qp_solver} needs the {package} package: pip install {package}")

    @property
    def is_rti(self) -> bool:
        return self.solver == "rti"

    @property
    def qp_warm_start(self) -> int:
        """QPs of the lean NLP path's warm start (always 0 in RTI mode)."""
        return 0 if self.is_rti else self.nlp.qp_warm_start

    def edge_distance(self, track) -> float:
        """The distance (m) of the car's centre from each edge that the band keeps on ``track``: the
        track's narrowest half width less ``band``, and at least ``edge_margin`` (the measure of a
        race's boundary violation)."""
        if self.band is None:
            return float(self.edge_margin)
        return float(max(self.edge_margin, track.narrowest_half_width() - self.band))

    def qp_settings(self) -> "MpccSettings":
        """The settings of the lean NLP path's warm-start QPs: the same problem (model, track,
        weights, bounds, band, trust region), solved by ``nlp.qp_warm_start`` RTI QPs about the
        guess's track linearization, with the QP solver's default options."""
        return self.replace(solver="rti", solver_options=None,
                            rti={"iterations": self.nlp.qp_warm_start, "relinearize_track": False,
                                 "extra_iterations": 0, "band_tightening": 0.0})
