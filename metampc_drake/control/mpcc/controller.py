"""Model predictive contouring control (MPCC, Liniger, Domahidi & Morari 2015) as a Drake
MathematicalProgram that is built once and updated in place (DESIGN.md §2, paper §4.2).

:class:`Mpcc` implements the problem protocol of
:class:`metampc_drake.systems.mpc_controller.MpcController` (``num_vars``, ``nx`` = 6,
``nu`` = 2, ``num_features``, ``N``, ``shift``, ``solve``, ``inputs_of``, ``safe_input``), so
``MpcController(Mpcc(...), period=1/30)`` runs it unchanged.

Prediction model
----------------
The dynamic bicycle of :mod:`metampc_drake.models.race_car` (same equations, slip convention,
drivetrain and low-speed clamp of the slip angles at ``vx_min``) with the lateral tire forces
replaced by the feature model::

    F_f = Φ_f(s_f)ᵀ α_f,      F_r = Φ_r(s_r)ᵀ α_r,      α = [α_f (E_f), α_r (E_r)]

Φ_f, Φ_r are :class:`~metampc_drake.features.featuremap.FeatureMap` objects of the 1-D slip.
α is a vector of decision variables pinned by a bounding box (lower = upper) that
:meth:`Mpcc.solve` moves each step (``UpdateLowerBound/UpdateUpperBound``), so a new estimate
never rebuilds the program.  With :class:`PacejkaFeatures` (φ(s) = sin(C atan(B s)), E = 1)
and α = [D_f, D_r] the model *is* the true Pacejka pair: :func:`ground_truth_mpcc`.

Discretization: explicit RK4 of the continuous dynamics over each Ts = 1/30 s stage, input
held (multiple shooting: every stage's state is a decision variable, ``x_{k+1} =
RK4(x_k, u_k, α)`` are equality constraints).  One RK4 step per stage at racing speed.
Against ``models.race_car.rk4_step`` with 128 substeps, on 1000 states of a closed-loop run
at 0.3–2.5 m/s (with slides), the one-step position error is median 6e-6 m, max 2e-4 m
(2 substeps: 2e-7 / 4e-6 m; the plant's 4 × 1/120 s: 1e-8 / 2e-7 m); implicit midpoint and
trapezoidal collocation were 3–5× less accurate at 1/30 s.  The lateral/yaw modes are stiff at
low speed (eigenvalues ≈ −53/v_x 1/s with the base tire) and RK4 is stable only for
|λ|h ≤ 2.78, i.e. v_x ≳ 0.64 m/s at one step per stage; so each solve picks the number of RK4
substeps from the spectral radius of the lateral Jacobian along the guess
(:meth:`Mpcc.stable_substeps`: 1 at racing speed, up to ``max_substeps`` = 16 at the standing
start).  The discretization is thus the same for every stage of one solve but may differ
between solves; the program is not rebuilt for it.

Evaluation: the dynamics constraint is ONE Python evaluator over all stages (states, inputs
and α), vectorized in numpy across the stages, with an analytic Jacobian (the continuous-time
Jacobians propagated through the RK4 stages in forward mode) and a declared gradient sparsity
pattern; ~0.7 ms per evaluation with Jacobian for N = 25 (+0.4 ms of AutoDiff conversion in
pydrake).  The slip derivative of the features is the analytic ``features.batch_derivative`` that
every feature map has.  Symbolic ``Expression`` constraints (no Python in SNOPT's loop, as
issue 6 proposed) were measured and are slower: Drake evaluates them and their symbolic
Jacobians by walking the expression trees.  ``benchmarks/symbolic_dynamics.py`` (SNOPT, N = 30,
the same 6 perturbed warm starts, quiet 2-core machine) gives median solve times of 263 ms for
this evaluator, 593 ms for RK4 with its stage derivatives as variables (each expression one
evaluation of the model) and 331 ms for the implicit midpoint rule (one model evaluation per
stage, a different discretization); the RK4 step as one nested expression per stage took
300-780 s per solve (``--nested``).  Per-stage Python constraints pay the Python call
overhead N times per evaluation.

Variables
---------
Per stage: the plant state ``x_k = [X, Y, ψ, v_x, v_y, ω]`` (k = 0..N), the progress ``θ_k``
(k = 0..N), the applied input ``u_k = [T_k, δ_k]`` and the virtual speed ``v_θ,k``
(k = 0..N−1), a track slack ``σ_k ≥ 0`` (k = 1..N); plus ``u_prev`` (the input applied during
the previous control period) and α.  ``θ_{k+1} = θ_k + Ts v_θ,k``.  The rate penalties and rate
bounds act on ``u_k − u_{k−1}`` with ``u_{−1} = u_prev``: Liniger's augmented state
[x, θ, T, δ] with inputs [ΔT, Δδ, v_θ], written with the inputs themselves as variables (the
same program with fewer equality constraints).  ``x_0``, ``θ_0``, ``u_prev`` and α are pinned
by bounding boxes.

The controller passes only the measured 6-state and α.  ``θ_0`` and ``u_prev`` come from the
guess, the shifted previous plan (:meth:`Mpcc.shift`: ``θ_0`` ← the plan's ``θ_1``, ``u_prev``
← the plan's ``u_0``, which is what was applied).  If the lag error of the measured position
at that ``θ_0`` exceeds ``reproject_lag`` (0.05 m; e.g. after failures) ``θ_0`` is re-projected
locally.  On a cold start (``guess=None``) ``θ_0`` is the projection of the position on the
centre line, ``u_prev = [0, 0]``, and the guess a pure-pursuit rollout of the prediction model
at a curvature-dependent speed; the NLP is solved ``cold_iterations`` times, re-linearizing
the track about the previous answer (RTI: ``rti_cold_iterations`` QPs).

Cost (e_c, e_l linearized about the guess's θ̄_k)
------------------------------------------------
::

    Σ_{k=1..N}   q_c e_c,k² + q_l e_l,k²             (stage N × terminal_factor)
    Σ_{k=0..N-1} − q_v Ts v_θ,k                      (progress = θ_N − θ_0)
               + r_T T_k² + r_δ δ_k² + r_v v_θ,k²    (inputs)
               + r_dT ΔT_k² + r_dδ Δδ_k²             (rates, ΔT_0 = T_0 − T_prev)
               + r_dv Δv_θ,k²                         (k ≥ 1)
    Σ_{k=1..N}   ρ_1 σ_k + ρ_2 σ_k²                  (soft track constraint)

Weights in :class:`MpccWeights` (tuned on both tracks, see ``benchmarks/mpcc_lap.py``).  The
centre line is linearized about θ̄_k: reference point ``c̄ = c(θ̄)``, unit tangent ``t̄`` and
left normal ``n̄`` at θ̄, ``c(θ) ≈ c̄ + t̄ (θ − θ̄)``, so (signs of
:mod:`metampc_drake.models.track`: e_c > 0 left of the centre line, e_l > 0 behind)::

    e_c = n̄ᵀ(p − c̄),      e_l = −t̄ᵀ(p − c̄) + (θ − θ̄)

both affine in (X, Y, θ).  Each stage has its own 3-variable QuadraticCost whose (Q, b, c) are
replaced each step with ``Binding.evaluator().UpdateCoefficients``.  A trust region
``|θ_k − θ̄_k| ≤ trust_region`` (0.2 m, a bounding box moved in place) keeps the solution where
the linearization holds (Liniger's ORCA code uses the same 0.2 m).

Constraints
-----------
* dynamics (above); ``θ_{k+1} = θ_k + Ts v_θ,k``;
* track, soft, k = 1..N:  ``−(w_r(θ̄_k) − margin) − σ_k ≤ e_c,k ≤ w_l(θ̄_k) − margin + σ_k``,
  a 2-row LinearConstraint on (X_k, Y_k, σ_k) updated in place (``UpdateCoefficients``).
  ``margin`` (0.03 m) keeps the car's centre that far from each edge: about half the width of
  the 1:43 car (Liniger's ORCA parameters: ``car_w`` = 0.03 m; the Kyosho dNaNo body is
  ~0.045 m wide) plus a few millimetres for the linearization of the edges and the yaw of the
  car's corners;
* inputs (Liniger's ORCA ``bounds.json``): T ∈ [−0.1, 1], |δ| ≤ 0.35 rad,
  |ΔT|, |Δδ| ≤ 15/s · Ts (0.5 per step); v_θ ∈ [0, v_max]; v_x ∈ [0.05, v_max] for k = 1..N
  (the measured x_0 is never bounded); v_max = 5 m/s.  An optional low-speed steering limit
  (``MpccBounds.steer_speed_lo/hi``) is off by default.

Solvers
-------
``solver=`` ``"snopt"`` (default) or ``"ipopt"`` solve the full NLP (options:
:data:`DEFAULT_SNOPT_OPTIONS`, :data:`DEFAULT_IPOPT_OPTIONS`, each overridable through the
``solver_options`` dict); ``"rti"`` is the real-time iteration of DESIGN §2: the same program
with the dynamics replaced by their linearization about the guess (a 6-row linear equality per
stage, updated in place) is a convex QP, solved by Clarabel (default) or OSQP
(``qp_solver``), ``rti_iterations`` times per control step (1 by default: the classic real-time iteration,
median ≈ 4–5 ms at N = 30 on 2 cores, see ``metampc bench``; with more, the track and the
dynamics are re-linearized about each QP solution), with step bounds on the inputs and the
velocities (``rti_step_u``, ``rti_step_x``) moved with the iterate, because the linearized tire
force has no saturation and the unbounded QP step would exploit it.  The step bounds are soft by
default (``rti_soft_steps``; slack at the track slack's exact-penalty weights).  Measured trade-off,
2-lap races, seed 0:

* hard bounds made the QP infeasible whenever the measured state left the plan by more than a
  step: 20 failures on the unseen tire with MMPC;
* hard bounds softened only to re-solve an infeasible QP (``rti_soft_steps=False``): ground truth
  3.92 / 3.64 s, MMPC on the unseen tire 8 failures, but under the paper's grip change 55-65
  failures and 2-12 cm off the track on 4 of 5 seeds;
* soft bounds (default): ground truth 4.02 / 4.17 s (slower), MMPC on the grip change 18-37
  failures and at most 4 mm off the track on 4 of 5 seeds (at commit 86aca46; a change of the
  plant's round-off alone moved seed 1 from 0 to 38 mm, and seeds 0..9 of the current code
  leave the track by a median of 27 mm).  The slower ground-truth lap is not the softness but
  the QP's early stop in the plan's variables: see "RTI QP variables".

RTI QP variables
----------------
With ``rti_deviation=True`` (the default) the QP's variables are the deviations ``Δ = z − z̄``
from the linearization point (the shifted plan, or the last iterate): before each QP every bound
is shifted by ``A z̄`` and every cost re-expanded about ``z̄`` (:meth:`Mpcc._write_deviation`;
``_Rows``, ``_Quadratic`` keep each binding's data in the plan's variables), and the plan is
``z̄ + Δ``.  The QP then solves to its tolerance wherever the track lies.  In the plan's own
variables (``rti_deviation=False``) it does not: Clarabel's objective leaves out the constants of
the linearized contouring/lag costs (Σ c ≈ 3e4-2e5 along a lap of the paper track, more on a
track far from the origin), so it is ≈ −1e5 + O(1) and the relative duality-gap test stops the
interior point after ~7 of its ~11 iterations at a centred point (``benchmarks/rti_qp_tolerance.py``,
150 QPs of a lap: cost above the optimum median 0.22, first input off by 0.053; in deviation
variables 1e-5 and 1.5e-5, 10 iterations).  Measured (``metampc bench``, ground truth, N = 30):
deviation form lap 3.896 s (+0.2 % on the converged CasADi + IPOPT lap), median 4.3 ms per step;
plan variables 4.030 s (+3.7 %), 3.6 ms; the paper track moved by (10, 10) m: 4.31 s, by
(100, 100) m: 4.71 s (plan variables), unchanged in deviation variables (tested).  But for the
controllers with model error that early stop is a margin: the MMPC race under the paper's grip
change (λ = 0.9, seeds 0..9, 2 laps) leaves the track by a median of 18 mm in plan variables and
88 mm in deviation variables (no choice of λ, damping of Δ, track margin or looser gap in
deviation variables recovered it), and over 100 unseen-tire realizations MMPC-GP crashed 11 times
against 6.  So ``experiments.race.make_controller`` keeps the plan-variable QP for the nominal
and learned controllers and the deviation form for the ground truth.

RTI constraint tightening
-------------------------
The one-QP plan is not the NLP's optimum: at a corner it rides the band's edge where the
converged plan keeps 1-2 mm inside, and the car, driven by its first input, ends up beyond
the band more often than under the NLP.  ``rti_tightening`` t (m, RTI mode only, default 0)
narrows the band the program keeps by t on each side; ``margin`` stays the nominal distance
that the boundary violation is measured against.  Measured (ground truth, N = 30, paper track,
one lap from standstill, seeds 0..6; ``metampc bench`` reports ``rti_tight`` with t = 1.5 mm):

=====================  ===============================  =====================  ==============
controller             max violation per seed (mm)      mean / max (mm)        lap (mean, s)
=====================  ===============================  =====================  ==============
SNOPT (lean NLP)       0.47 2.54 0.36 1.14 0 1.69 2.41  1.23 / 2.54            3.904
RTI                    2.17 3.76 0.01 1.04 0 1.21 3.32  1.64 / 3.76            3.906
RTI, t = 1 mm          0 2.99 0 0 0 0.46 2.42           0.84 / 2.99            3.910
RTI, t = 1.5 mm        0 2.44 0 0 0 0 1.98              0.63 / 2.44            3.905
RTI, 2 QPs per step    0.55 0.92 0 (seeds 0..2)         (8.6 ms median step)
=====================  ===============================  =====================  ==============

With t = 1.5 mm every seed's violation is at most the NLP's, the median step time is unchanged
(4.5-5.1 ms) and the laps are within 0.3 % of the untightened RTI's.  Tried and rejected: a
second QP only when the plan comes within the accumulated dynamics defect (+ 0-4 mm) of the
band's edge at its own θ_k (all stages: median 7-8 ms; the first 3 or 8 stages: the violation
stayed at 2-4 mm: the line into the corner is set by the far stages).  Off by default, so the
learned controllers' RTI figures (README) stay as measured; ``--rti-tightening`` on ``metampc race``
and ``metampc evaluate``.

A plan whose nonlinear dynamics residual exceeds ``rti_max_residual`` is
re-linearized and solved again, up to ``rti_extra_iterations`` more QPs (off by default: on the
learned tire the extra iterates that passed the residual test were worse plans, and the car
spun in one of the races tried).

Why RTI: SNOPT and IPOPT only get first derivatives from Drake and build their Hessian by
quasi-Newton updates from scratch at every solve; with the stiff lag term and the input→position
integrator chains the reduced Hessian is badly conditioned, so even a warm start from the
shifted optimal plan needs ~40 (SNOPT, optimality 1e-2) to ~100 (1e-3) major iterations, and
SNOPT needs 45 even on the linearized QP.  At ~2.5 ms per major iteration (1.1 ms evaluator,
1.4 ms SNOPT) that is ~100–250 ms per solve, against ~10 ms for RTI with the exact (constant)
cost Hessian.  See the report of ``benchmarks/mpcc_lap.py`` for closed-loop numbers.

Lean NLP path (issue 6; the default, ``qp_warm_start`` = :data:`DEFAULT_QP_WARM_START` = 2; 0
turns it off): a warm NLP solve first runs ``qp_warm_start`` RTI
QPs (Clarabel, in deviation variables) of the *same* problem (the track stays linearized about
the guess's θ̄, ``rti_relinearize_track=False``; same bounds and trust region) and starts SNOPT
from the last QP plan (IPOPT: one solve from there); with ``warm_major_iterations`` (default
(3, 3, 3, 3)) SNOPT runs passes
capped at that many major iterations, each continued from the previous iterate, stopping at
the first converged or feasible (``feasibility_tol``) iterate, then one uncapped pass.  No time
limits: deterministic.  SNOPT options are unchanged (optimality 1e-2).  The cold start is the
plain SNOPT one (starting it from the RTI's cold plan took 0.4 s instead of 6 s on the bench
lap, but the learned controllers then left the track by up to 33 mm in the main job's race).

Measured (``metampc bench``, N = 30, ground truth, one lap, quiet 2-core machine; five more
runs of ``--solvers snopt`` alone: median 26.0–27.2 ms, p95 28.6–35.1 ms): the lean path
27.1 / 31.3 / 44.3 ms median / p95 / p99, lap 3.891 s (+0.1 % vs CasADi + IPOPT's converged
3.887 s), 0.5 mm beyond the band; SNOPT from the shifted plan (``snopt_full``) 131 / 534 / 681
ms, lap 3.895 s.  Per warm step (``benchmarks/step_profile.py --solver snopt``): the two QPs
4.9 ms, the Python around all solves 4.4 ms, the NLP's ``Solve`` 16.8 ms, of it the dynamics
callback 3.1 ms (5.2 evaluations) and ≈ 6.6 ms that every ``Solve`` pays even from the
converged plan (Drake's set-up and SNOPT's start on a new basis for ~700 constraints: Drake
passes no warm basis).  ``Verify level`` -1 (in :data:`DEFAULT_SNOPT_OPTIONS`), the one-point
memo of the dynamics values, the QP program taking over the NLP's preparation
(``_prepare(like=...)``) and the type memo of ``quiet_on_objects`` took the median from 31 to
27 ms with the same plans bit for bit.  One QP instead of two: 25.5 / 28.1 ms, lap +0.2 %, but in the main job's race
(MMPC, N = 25, seeds 0..2) 1-3 failures and a larger RMSE (17.8 / 16.6 / 17.1 mm against
14.6 / 11.0 / 16.1 mm with two).  Before the QPs were solved in deviation variables this path
missed the 1 % lap target (2 QPs + caps: 35 / 78 ms, lap +4.4 %): the plan-variable QP stops
early (see "RTI QP variables"), and SNOPT's loose optimality test accepted plans near that
start.  IPOPT from the QP plan (one solve, its default options): ground truth, N = 25, one lap,
386 / 1743 ms median / p95 and lap 3.64 s against 1191 / 3343 ms, 3.89 s and 2 failures from
the shifted plan (``metampc race --controller ground-truth --laps 1 --solver ipopt``); its cold
start (≈ 23 s) is unchanged.  On the learned tire (MMPC, N = 25) SNOPT's p95 is ≈ 260 ms: where the capped passes find no
feasible iterate, the uncapped pass runs.  Profiling SNOPT from the shifted plan (cProfile, 22
warm solves): ~40 major iterations of ~4 ms under load, the Python callback ~1.5 ms and SNOPT +
pydrake's AutoDiff conversion ~2.1 ms each; the iteration count, not the per-iteration cost,
dominates.

Failures: a solve that the solver does not report as successful (or with non-finite values)
returns ``success=False``; it never raises.  ``accept_feasible_iterate`` (default on): an NLP
stopped by its iteration limit at a point that satisfies every constraint to
``feasibility_tol`` counts as a success (status suffix "(feasible iterate)").  RTI fails if the
QP fails or the plan's nonlinear dynamics residual exceeds ``rti_max_residual``.  After
``cold_restart_after`` consecutive failures the next solve is retried from a cold start.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Optional

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import (BoundingBoxConstraint, ClarabelSolver, LinearEqualityConstraint,
                             MathematicalProgram, OsqpSolver, SolutionResult, SolverOptions)

from ...features.featuremap import FeatureMap
from ...features.pacejka import PacejkaFeatures, feature_tire, pacejka_alpha
from ...models.race_car import PAPER_PARAMS, VX_MIN, CarParams
from ...models.tires import TirePair
from ...models.track import Track
from ..solution import MpccSolution, make_solver
from .settings import (DEFAULT_IPOPT_OPTIONS, DEFAULT_QP_OPTIONS, DEFAULT_QP_WARM_START,
                       DEFAULT_SNOPT_OPTIONS, QP_SOLVERS, RTI_TIGHT_QP_OPTIONS, SOLVERS, MpccBounds,
                       MpccWeights, default_solver_options)

__all__ = [
    "PacejkaFeatures",
    "MpccWeights",
    "MpccBounds",
    "MpccSolution",
    "Mpcc",
    "ground_truth_mpcc",
    "pacejka_alpha",
    "feature_tire",
    "SOLVERS",
    "QP_SOLVERS",
    "DEFAULT_SNOPT_OPTIONS",
    "DEFAULT_IPOPT_OPTIONS",
    "DEFAULT_QP_OPTIONS",
    "DEFAULT_QP_WARM_START",
    "RTI_TIGHT_QP_OPTIONS",
    "default_solver_options",
]

def _features_with_derivative(features: FeatureMap, s: np.ndarray):
    """``Φ(s)`` (B, E) and ``dΦ/ds`` (B, E) for a batch of slips ``s`` (B,) (analytic, every map)."""
    return features.batch(s), features.batch_derivative(s)


# --------------------------------------------------------------------------- program data
class _Rows:
    """A linear binding ``lb ≤ A v ≤ ub`` (bounding box, equality or inequality) with its
    bounds kept in the plan's variables; :meth:`write` puts them into the program as they are,
    or shifted to the deviation variables ``Δ = z − z̄`` (``lb − A z̄_v ≤ A Δ_v ≤ ub − A z̄_v``)."""

    def __init__(self, binding):
        self.binding = binding
        self.ev = binding.evaluator()
        self.A = np.asarray(self.ev.GetDenseA())
        self.box = isinstance(self.ev, BoundingBoxConstraint)
        self.equality = isinstance(self.ev, LinearEqualityConstraint)
        self.lb, self.ub = np.array(self.ev.lower_bound()), np.array(self.ev.upper_bound())
        self.idx = None  #: the binding's decision-variable indices (set by Mpcc)

    def set(self, lb, ub):
        self.lb = np.broadcast_to(np.asarray(lb, dtype=float), self.lb.shape).copy()
        self.ub = np.broadcast_to(np.asarray(ub, dtype=float), self.ub.shape).copy()

    def write(self, zbar=None):
        lb, ub = self.lb, self.ub
        if zbar is not None:
            v = zbar[self.idx]
            shift = v if self.box else self.A @ v
            lb, ub = lb - shift, ub - shift
        if self.equality:
            self.ev.UpdateCoefficients(self.A, lb)
        else:
            self.ev.UpdateLowerBound(lb)
            self.ev.UpdateUpperBound(ub)


class _Quadratic:
    """A constant quadratic cost ``½ vᵀQv + bᵀv + c``; :meth:`write` shifts it to ``Δ = z − z̄``:
    ``½ ΔᵀQΔ + (b + Q z̄)ᵀΔ + (c + bᵀz̄ + ½ z̄ᵀQz̄)`` (the same value at ``z = z̄ + Δ``)."""

    def __init__(self, binding):
        self.binding = binding
        self.ev = binding.evaluator()
        self.Q, self.b, self.c = np.array(self.ev.Q()), np.array(self.ev.b()), float(self.ev.c())
        self.idx = None

    def write(self, zbar=None):
        b, c = self.b, self.c
        if zbar is not None:
            v = zbar[self.idx]
            Qv = self.Q @ v
            b, c = b + Qv, c + float(v @ (self.b + 0.5 * Qv))
        self.ev.UpdateCoefficients(self.Q, b, c, is_convex=True)


# --------------------------------------------------------------------------- the MPCC
class Mpcc:
    """MPCC with a feature-based tire model (see the module docstring).

    Parameters (all but the first three have defaults):

    * ``track``: :class:`~metampc_drake.models.track.Track`; ``front_features``,
      ``rear_features``: FeatureMaps of the slip; α = [α_f, α_r] arrives in :meth:`solve`.
    * ``params``: chassis/drivetrain (:class:`~metampc_drake.models.race_car.CarParams`),
      ``horizon`` N = 25 stages of ``Ts`` = 1/30 s (0.83 s ahead), ``vx_min`` the slip clamp.
    * ``solver``: "snopt" | "ipopt" (full NLP) | "rti" (QP per iteration, ``qp_solver``
      "clarabel" | "osqp"); ``solver_options`` override the defaults of the chosen solver.
    * ``weights`` (:class:`MpccWeights`), ``bounds`` (:class:`MpccBounds`), ``margin`` (m).
    * ``substeps`` / ``max_substeps``: range of RK4 substeps per stage (chosen per solve by
      :meth:`stable_substeps`); ``trust_region``: |θ − θ̄| bound (m).
    * cold start: ``cold_iterations`` NLP re-linearizations (stop once θ moves < 1 cm),
      ``cold_speed`` (m/s on the tightest corner of the guess), ``cold_restart_after``
      consecutive failures trigger a cold retry (0: never); ``reproject_lag`` (m).
    * ``accept_feasible_iterate``, ``feasibility_tol``: see "Failures" in the module docstring.
    * RTI: ``rti_iterations`` QPs per step, ``rti_cold_iterations`` on a cold start,
      ``rti_step_tol`` (early stop), ``rti_max_residual`` (failure), ``rti_step_u`` = (|ΔT|,
      |Δδ|) and ``rti_step_x`` = (|Δv_x|, |Δv_y|, |Δω|) step bounds per QP (soft, at the track
      slack's penalty weights); ``rti_extra_iterations``: QPs added (re-linearizing about the
      last plan) while the plan's nonlinear dynamics residual exceeds ``rti_max_residual``;
      ``rti_relinearize_track``: re-linearize the track about each RTI iterate;
      ``rti_deviation``: the QP in deviation variables Δ = z − z̄ (default) or in the plan's
      (module docstring, "RTI QP variables"); ``rti_tightening`` (m, RTI only): the band
      narrowed by this much more on each side (``margin`` stays the nominal one; module
      docstring, "RTI constraint tightening").
    * lean NLP path (the NLP's default): ``qp_warm_start`` QPs before a warm NLP solve (None:
      :data:`DEFAULT_QP_WARM_START`, 0: off), ``warm_major_iterations`` caps of SNOPT's first
      passes (module docstring).
    """

    nx = 6
    nu = 2

    def __init__(self, track: Track, front_features: FeatureMap, rear_features: FeatureMap,
                 params: CarParams = PAPER_PARAMS, horizon: int = 25, Ts: float = 1.0 / 30.0,
                 solver: str = "snopt", weights: Optional[MpccWeights] = None,
                 bounds: Optional[MpccBounds] = None, margin: float = 0.03, substeps: int = 1,
                 solver_options: Optional[dict] = None, vx_min: Optional[float] = VX_MIN,
                 max_substeps: int = 16, trust_region: float = 0.2,
                 cold_iterations: int = 5, cold_speed: float = 1.0,
                 cold_restart_after: int = 3, reproject_lag: float = 0.05,
                 accept_feasible_iterate: bool = True, feasibility_tol: float = 1e-5,
                 qp_solver: str = "clarabel", rti_iterations: int = 1,
                 rti_cold_iterations: int = 30, rti_step_tol: float = 1e-4,
                 rti_max_residual: float = 0.5, rti_extra_iterations: int = 0,
                 rti_soft_steps: bool = True, rti_step_u=(0.3, 0.05),
                 rti_step_x=(0.3, 0.1, 1.0), rti_relinearize_track: bool = True,
                 rti_deviation: bool = True, rti_tightening: float = 0.0,
                 qp_warm_start: Optional[int] = None, warm_major_iterations=(3, 3, 3, 3)):
        if horizon < 2:
            raise ValueError(f"horizon must be ≥ 2, got {horizon}")
        if substeps < 1:
            raise ValueError("substeps must be ≥ 1")
        for name, fm in (("front", front_features), ("rear", rear_features)):
            if getattr(fm, "input_dim", None) != 1:
                raise ValueError(f"{name} tire features must take the 1-D slip, got input_dim="
                                 f"{getattr(fm, 'input_dim', None)}")
        self.track = track
        self.features_front, self.features_rear = front_features, rear_features
        self.params = params
        self.N = N = int(horizon)
        self.Ts = float(Ts)
        self.min_substeps = self.substeps = int(substeps)
        self.max_substeps = max(int(max_substeps), self.min_substeps)
        self.vx_min = vx_min
        self.weights = weights or MpccWeights()
        self.bounds = bounds or MpccBounds()
        self.margin = float(margin)  #: nominal distance of the car's centre from each edge (m)
        if not (np.isfinite(rti_tightening) and rti_tightening >= 0.0):
            raise ValueError(f"rti_tightening must be a finite distance ≥ 0 m, got {rti_tightening!r}")
        if rti_tightening and solver != "rti":
            raise ValueError(f"rti_tightening is for solver='rti' (got solver={solver!r})")
        self.rti_tightening = float(rti_tightening)
        self.cold_iterations = int(cold_iterations)
        self.cold_theta_tol = 0.01  #: m; stop re-linearizing a cold start once θ moves less
        self.cold_speed = float(cold_speed)
        self.reproject_lag = float(reproject_lag)
        self.cold_restart_after = int(cold_restart_after)
        self.consecutive_failures = 0  #: failed solves since the last success
        self._gradient_evaluations = 0  #: of the dynamics constraint during the current Solve
        self.trust_region = float(trust_region)
        self.accept_feasible_iterate = bool(accept_feasible_iterate)
        self.feasibility_tol = float(feasibility_tol)
        self.safe_stop_speed = 0.2  #: m/s, see safe_input
        self._memo_key, self._memo_value = None, None  #: last continuous(..., jacobian=True)
        #: last _dynamics_values(v, jacobian=True): SNOPT evaluates some points twice (69 of 855
        #: evaluations over 61 steps of the bench lap, about one per warm solve)
        self._dyn_memo_key, self._dyn_memo_value = None, None
        self.E_f, self.E_r = front_features.num_features, rear_features.num_features
        self.num_features = E = self.E_f + self.E_r

        if solver not in SOLVERS:
            raise ValueError(f"unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
        if qp_solver not in QP_SOLVERS:
            raise ValueError(f"unknown qp_solver {qp_solver!r}; choose one of "
                             f"{', '.join(QP_SOLVERS)}")
        self.solver_name = solver
        self.rti = solver == "rti"
        self.qp_solver_name = qp_solver if self.rti else None
        self.rti_iterations = int(rti_iterations)
        self.rti_cold_iterations = int(rti_cold_iterations)
        self.rti_step_tol = float(rti_step_tol)
        self.rti_max_residual = float(rti_max_residual)
        self.rti_soft_steps = bool(rti_soft_steps)  #: step bounds always soft (else only on infeasibility)
        self.rti_extra_iterations = int(rti_extra_iterations)  #: SQP iterations added while the residual is too large
        self.rti_step_u = np.asarray(rti_step_u, dtype=float)  #: |ΔT|, |Δδ| per RTI step
        self.rti_step_x = np.asarray(rti_step_x, dtype=float)  #: |Δv_x|, |Δv_y|, |Δω|
        #: re-linearize the track about each RTI iterate (False: keep θ̄ of the guess, so the
        #: QPs are the local models of the NLP's own problem, as in the SQP warm start)
        self.rti_relinearize_track = bool(rti_relinearize_track)
        #: RTI QPs in the deviation variables Δ = z − z̄ from the linearization point (module
        #: docstring, "RTI QP variables"); False: in the plan's own variables
        self.rti_deviation = bool(rti_deviation)
        self._deviation = self.rti and self.rti_deviation
        #: QPs of the SQP warm start of a warm NLP solve (0: the NLP from the shifted plan);
        #: None: DEFAULT_QP_WARM_START (see "Lean NLP path"); always 0 in RTI mode
        self.qp_warm_start = 0 if self.rti else int(DEFAULT_QP_WARM_START if qp_warm_start is None
                                                    else qp_warm_start)
        #: major-iteration caps of the SNOPT passes after the SQP warm start (each continues
        #: from the previous pass's iterate; then one uncapped pass); () : no cap
        caps = np.atleast_1d(warm_major_iterations if warm_major_iterations is not None else [])
        self.warm_major_iterations = tuple(int(c) for c in caps if int(c) > 0)
        if self.rti:
            self._solver = ClarabelSolver() if qp_solver == "clarabel" else OsqpSolver()
            if not self._solver.available() or not self._solver.enabled():
                raise RuntimeError(f"QP solver {qp_solver!r} is not available in this Drake build")
        else:
            self._solver = make_solver(solver)
        self._solver_id = self._solver.solver_id()
        self._options_dict = default_solver_options(solver, qp_solver)
        self._options_dict.update(solver_options or {})
        self._options = SolverOptions()
        for k, v in self._options_dict.items():
            self._options.SetOption(self._solver_id, k, v)
        self._qp = None  #: the SQP warm start's RTI program (same problem, linearized dynamics)
        if not self.rti and self.qp_warm_start > 0:
            self._qp = Mpcc(track, front_features, rear_features, params=params, horizon=N,
                            Ts=Ts, solver="rti", weights=weights, bounds=bounds, margin=margin,
                            substeps=substeps, vx_min=vx_min, max_substeps=max_substeps,
                            trust_region=trust_region, qp_solver=qp_solver,
                            rti_iterations=self.qp_warm_start, rti_step_tol=rti_step_tol,
                            rti_max_residual=rti_max_residual, rti_step_u=rti_step_u,
                            rti_step_x=rti_step_x, rti_relinearize_track=False,
                            rti_deviation=rti_deviation)
        self._capped_options = []  #: SNOPT options of the capped passes
        if self._qp is not None and solver == "snopt":
            for cap in self.warm_major_iterations:
                o = SolverOptions()
                for k, v in self._options_dict.items():
                    o.SetOption(self._solver_id, k, v)
                o.SetOption(self._solver_id, "Major iterations limit", cap)
                self._capped_options.append(o)

        w, b = self.weights, self.bounds
        prog = MathematicalProgram()
        self.x = prog.NewContinuousVariables(N + 1, 6, "x")
        self.th = prog.NewContinuousVariables(N + 1, "theta")
        self.u = prog.NewContinuousVariables(N, 2, "u")
        self.vs = prog.NewContinuousVariables(N, "vs")
        self.sl = prog.NewContinuousVariables(N, "slack")
        self.u_prev = prog.NewContinuousVariables(2, "u_prev")
        self.alpha = prog.NewContinuousVariables(E, "alpha")

        # pinned parameters (bounding boxes moved by solve)
        self._x0_box = _Rows(prog.AddBoundingBoxConstraint(np.zeros(6), np.zeros(6), self.x[0]))
        self._th0_box = _Rows(prog.AddBoundingBoxConstraint(0.0, 0.0, self.th[0]))
        self._uprev_box = _Rows(prog.AddBoundingBoxConstraint(np.zeros(2), np.zeros(2), self.u_prev))
        self._alpha_box = _Rows(prog.AddBoundingBoxConstraint(np.zeros(E), np.zeros(E), self.alpha))

        # dynamics: one vectorized evaluator with analytic Jacobian (NLP), or its
        # linearization, one 6-row linear equality per stage updated in place (RTI)
        self._dyn_vars = np.concatenate([self.x.ravel(), self.u.ravel(), self.alpha])
        self._build_dynamics_pattern()
        self._dyn_binding = None
        self._dyn_lin = []
        #: variables shared by the NLP and RTI programs (RTI adds its step slacks after them):
        #: a plan of either mode is a warm start of the other
        self.num_core_vars = prog.num_vars()
        if self.rti:
            # step bounds (trust region) of the RTI iterations, moved with the iterate, SOFT:
            # |v − v̄| ≤ Δ + ε, ε ≥ 0 at the track slack's exact-penalty weights, so that a
            # measured state off the plan (noise, a changed tire) never makes the QP infeasible
            self._step_slack_boxes, self._step_costs = [], []
            self._rti_u_box = self._add_soft_box(prog, self.u.ravel(), "u_step_slack")
            self._rti_x_box = self._add_soft_box(prog, self.x[1:, 3:].ravel(), "x_step_slack")
            # rows over [x_k, u_k, x_{k+1}] only: α is pinned, so its column S_α(α − ᾱ) is 0
            # (the learned model's E = 28 dense α columns would otherwise enter every KKT row)
            A0 = np.zeros((6, 14))
            A0[:, 8:14] = np.eye(6)
            for k in range(N):
                v = np.concatenate([self.x[k], self.u[k], self.x[k + 1]])
                self._dyn_lin.append(prog.AddLinearEqualityConstraint(A0, np.zeros(6), v).evaluator())
        else:
            dyn = prog.AddConstraint(self._dynamics_constraint, np.zeros(6 * N), np.zeros(6 * N),
                                     self._dyn_vars, "rk4_dynamics")
            dyn.evaluator().SetGradientSparsityPattern(self._pattern)
            self._dyn_binding = dyn

        # progress integrator θ_{k+1} = θ_k + Ts v_θ,k
        A = np.zeros((N, 2 * N + 1))
        for k in range(N):
            A[k, k], A[k, k + 1], A[k, N + 1 + k] = -1.0, 1.0, -self.Ts
        static = []  #: bindings whose data never change (written shifted in deviation form)
        static.append(_Rows(prog.AddLinearEqualityConstraint(A, np.zeros(N), np.concatenate([self.th, self.vs]))))

        # bounds
        static.append(_Rows(prog.AddBoundingBoxConstraint(b.T_min, b.T_max, self.u[:, 0])))
        self._delta_box = _Rows(prog.AddBoundingBoxConstraint(-b.delta_max * np.ones(N),
                                                              b.delta_max * np.ones(N), self.u[:, 1]))
        static.append(_Rows(prog.AddBoundingBoxConstraint(0.0, b.v_max, self.vs)))
        static.append(_Rows(prog.AddBoundingBoxConstraint(b.vx_min, b.v_max, self.x[1:, 3])))
        static.append(_Rows(prog.AddBoundingBoxConstraint(0.0, np.inf, self.sl)))
        # trust region of the track linearization: |θ_k − θ̄_k| ≤ trust_region (k = 1..N)
        self._th_box = _Rows(prog.AddBoundingBoxConstraint(-np.inf * np.ones(N), np.inf * np.ones(N),
                                                           self.th[1:]))
        # rate bounds on [u_prev, u_0, ..., u_{N-1}]
        D = np.zeros((2 * N, 2 * (N + 1)))
        for k in range(N):
            for j in range(2):
                D[2 * k + j, 2 * (k + 1) + j] = 1.0
                D[2 * k + j, 2 * k + j] = -1.0
        rate_max = np.tile([b.dT_max * self.Ts, b.ddelta_max * self.Ts], N)
        useq = np.concatenate([self.u_prev, self.u.ravel()])
        static.append(_Rows(prog.AddLinearConstraint(D, -rate_max, rate_max, useq)))

        # constant costs: inputs, rates, progress, slack
        R = np.tile([w.r_T, w.r_delta], N)
        Rd = np.tile([w.r_dT, w.r_ddelta], N)
        Qu = 2.0 * (np.diag(np.r_[0.0, 0.0, R]) + D.T @ np.diag(Rd) @ D)
        static.append(_Quadratic(prog.AddQuadraticCost(Qu, np.zeros(len(useq)), useq, is_convex=True)))
        Dv = np.diff(np.eye(N), axis=0)
        Qv = 2.0 * (w.r_vs * np.eye(N) + w.r_dvs * Dv.T @ Dv)
        static.append(_Quadratic(prog.AddQuadraticCost(Qv, -w.q_v * self.Ts * np.ones(N), self.vs,
                                                       is_convex=True)))
        static.append(_Quadratic(prog.AddQuadraticCost(2.0 * w.slack_l2 * np.eye(N), w.slack_l1 * np.ones(N),
                                                       self.sl, is_convex=True)))

        # per-stage contouring/lag costs and track constraints, updated each step
        self._err_costs, self._track_cons = [], []
        for k in range(1, N + 1):
            v = np.array([self.x[k, 0], self.x[k, 1], self.th[k]])
            self._err_costs.append(prog.AddQuadraticCost(np.eye(3), np.zeros(3), v,
                                                         is_convex=True).evaluator())
            vc = np.array([self.x[k, 0], self.x[k, 1], self.sl[k - 1]])
            self._track_cons.append(prog.AddLinearConstraint(
                np.array([[1.0, 0.0, -1.0], [1.0, 0.0, 1.0]]), [-np.inf, -1.0], [1.0, np.inf],
                vc).evaluator())

        self.prog = prog
        self.num_vars = prog.num_vars()
        idx = lambda v: np.asarray(prog.FindDecisionVariableIndices(np.ravel(v)))  # noqa: E731
        self._ix, self._ith, self._iu = idx(self.x), idx(self.th), idx(self.u)
        self._ivs, self._isl, self._iup, self._ia = idx(self.vs), idx(self.sl), idx(self.u_prev), idx(self.alpha)
        self.theta_bar = np.zeros(N + 1)  #: linearization points of the last solve

        # every binding's data in the plan's variables, for the deviation form of the RTI QP
        self._rows = [self._x0_box, self._th0_box, self._uprev_box, self._alpha_box, self._delta_box,
                      self._th_box] + [r for r in static if isinstance(r, _Rows)]
        self._quadratics = [q for q in static if isinstance(q, _Quadratic)]
        if self.rti:
            self._rows += [self._rti_u_box, self._rti_x_box] + self._step_slack_boxes
            self._quadratics += self._step_costs
        for r in self._rows + self._quadratics:
            r.idx = np.asarray(prog.FindDecisionVariableIndices(r.binding.variables()))
        self._stage_idx = np.stack([idx([self.x[k, 0], self.x[k, 1], self.th[k]]) for k in range(1, N + 1)])
        self._track_idx = np.stack([idx([self.x[k, 0], self.x[k, 1], self.sl[k - 1]]) for k in range(1, N + 1)])
        self._dyn_idx = np.stack([idx(np.concatenate([self.x[k], self.u[k], self.x[k + 1]])) for k in range(N)])
        self._stage_data = self._track_data = self._dyn_data = None  #: set by _linearize*

    def _add_soft_box(self, prog, v, name):
        """Rows ``[v − ε ≤ ub; v + ε ≥ lb]`` with slack ``ε ≥ 0`` costing ρ_1 ε + ρ_2 ε²;
        bounds set by :meth:`_set_soft_box`."""
        n = len(v)
        eps = prog.NewContinuousVariables(n, name)
        eye = np.eye(n)
        rows = _Rows(prog.AddLinearConstraint(np.block([[eye, -eye], [eye, eye]]), -np.inf * np.ones(2 * n),
                                              np.inf * np.ones(2 * n), np.concatenate([v, eps])))
        # soft: ε ≥ 0; hard: ε ∈ [0, 0] until a QP comes back infeasible (see _run_rti)
        self._step_slack_boxes.append(_Rows(prog.AddBoundingBoxConstraint(
            0.0, np.inf if self.rti_soft_steps else 0.0, eps)))
        w = self.weights
        self._step_costs.append(_Quadratic(prog.AddQuadraticCost(2.0 * w.slack_l2 * eye, w.slack_l1 * np.ones(n),
                                                                 eps, is_convex=True)))
        return rows

    def _soften_step_boxes(self, soft: bool):
        for box in self._step_slack_boxes:
            self._set(box, 0.0, np.inf if soft else 0.0)

    def _set(self, rows: _Rows, lb, ub):
        """New bounds (plan variables) of ``rows``; in deviation form they reach the program at
        the next :meth:`_write_deviation`."""
        rows.set(lb, ub)
        if not self._deviation:
            rows.write()

    def _set_soft_box(self, rows, centre, half_width):
        inf = np.full(len(centre), np.inf)
        self._set(rows, np.concatenate([-inf, centre - half_width]), np.concatenate([centre + half_width, inf]))

    # ------------------------------------------------------------------ options
    @property
    def solver_options(self) -> dict:
        return dict(self._options_dict)

    def set_solver_option(self, name: str, value) -> None:
        self._options_dict[name] = value
        self._options.SetOption(self._solver_id, name, value)
        if name != "Major iterations limit":
            for o in self._capped_options:
                o.SetOption(self._solver_id, name, value)

    # ------------------------------------------------------------------ model
    def _split_alpha(self, alpha):
        alpha = np.asarray(alpha, dtype=float).ravel()
        if alpha.shape != (self.num_features,):
            raise ValueError(f"alpha must have {self.num_features} entries, got {alpha.shape}")
        return alpha[:self.E_f], alpha[self.E_f:]

    def continuous(self, x, u, alpha, jacobian: bool = True):
        """``f(x, u)`` (6, B) of the feature model for x (6, B), u (2, B); with ``jacobian``
        also ``∂f/∂x`` (B, 6, 6), ``∂f/∂u`` (B, 6, 2), ``∂f/∂α`` (B, 6, E)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if jacobian:  # one-entry memo: stable_substeps and RK4's first stage share the points
            key = (x.shape, x.tobytes(), u.tobytes(), np.asarray(alpha, dtype=float).tobytes())
            if key == self._memo_key:
                return self._memo_value
            value = self._continuous(x, u, alpha, True)
            for a in value:
                a.flags.writeable = False
            self._memo_key, self._memo_value = key, value
            return value
        return self._continuous(x, u, alpha, False)

    def _continuous(self, x, u, alpha, jacobian):
        p = self.params
        a_f, a_r = self._split_alpha(alpha)
        psi, vx, vy, om = x[2], x[3], x[4], x[5]
        T, d = u[0], u[1]
        nb = x.shape[1]
        lf, lr, m, Iz = p.lf, p.lr, p.m, p.Iz
        if self.vx_min is None:
            vxs, dvxs = vx, np.ones(nb)
        else:
            vxs, dvxs = np.maximum(vx, self.vx_min), (vx > self.vx_min).astype(float)
        yf, yr = vy + om * lf, vy - om * lr
        s_f = d - np.arctan2(yf, vxs)
        s_r = -np.arctan2(yr, vxs)
        if jacobian:
            Pf, dPf = _features_with_derivative(self.features_front, s_f)
            Pr, dPr = _features_with_derivative(self.features_rear, s_r)
        else:
            Pf, Pr = self.features_front.batch(s_f), self.features_rear.batch(s_r)
        Ff, Fr = Pf @ a_f, Pr @ a_r
        Fx = (p.Cm1 - p.Cm2 * vx) * T - p.Cr0 - p.Cr2 * vx * vx
        c, s = np.cos(psi), np.sin(psi)
        cd, sd = np.cos(d), np.sin(d)
        f = np.stack([vx * c - vy * s, vx * s + vy * c, om,
                      (Fx - Ff * sd) / m + vy * om,
                      (Fr + Ff * cd) / m - vx * om,
                      (Ff * lf * cd - Fr * lr) / Iz])
        if not jacobian:
            return f
        Ffp, Frp = dPf @ a_f, dPr @ a_r
        rf, rr = 1.0 / (yf * yf + vxs * vxs), 1.0 / (yr * yr + vxs * vxs)
        sf_vx, sf_vy = yf * rf * dvxs, -vxs * rf
        sf_om = lf * sf_vy
        sr_vx, sr_vy = yr * rr * dvxs, -vxs * rr
        sr_om = -lr * sr_vy
        A = np.zeros((nb, 6, 6))
        A[:, 0, 2] = -vx * s - vy * c
        A[:, 0, 3] = c
        A[:, 0, 4] = -s
        A[:, 1, 2] = vx * c - vy * s
        A[:, 1, 3] = s
        A[:, 1, 4] = c
        A[:, 2, 5] = 1.0
        g = Ffp * sd / m
        A[:, 3, 3] = (-p.Cm2 * T - 2.0 * p.Cr2 * vx) / m - g * sf_vx
        A[:, 3, 4] = -g * sf_vy + om
        A[:, 3, 5] = -g * sf_om + vy
        h = Ffp * cd
        A[:, 4, 3] = (Frp * sr_vx + h * sf_vx) / m - om
        A[:, 4, 4] = (Frp * sr_vy + h * sf_vy) / m
        A[:, 4, 5] = (Frp * sr_om + h * sf_om) / m - vx
        A[:, 5, 3] = (lf * h * sf_vx - lr * Frp * sr_vx) / Iz
        A[:, 5, 4] = (lf * h * sf_vy - lr * Frp * sr_vy) / Iz
        A[:, 5, 5] = (lf * h * sf_om - lr * Frp * sr_om) / Iz
        Bu = np.zeros((nb, 6, 2))
        Bu[:, 3, 0] = (p.Cm1 - p.Cm2 * vx) / m
        Bu[:, 3, 1] = -(Ffp * sd + Ff * cd) / m
        dd = Ffp * cd - Ff * sd
        Bu[:, 4, 1] = dd / m
        Bu[:, 5, 1] = lf * dd / Iz
        G = np.zeros((nb, 6, self.num_features))
        G[:, 3, :self.E_f] = -(sd / m)[:, None] * Pf
        G[:, 4, :self.E_f] = (cd / m)[:, None] * Pf
        G[:, 4, self.E_f:] = Pr / m
        G[:, 5, :self.E_f] = (lf * cd / Iz)[:, None] * Pf
        G[:, 5, self.E_f:] = -(lr / Iz) * Pr
        return f, A, Bu, G

    def discrete(self, x, u, alpha, jacobian: bool = False):
        """One stage ``x⁺ = RK4(x, u)`` over ``Ts`` (``substeps`` RK4 steps) for x (6, B),
        u (2, B).  With ``jacobian`` also ``∂x⁺/∂[x, u, α]`` (B, 6, 8 + E)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        h = self.Ts / self.substeps
        if not jacobian:
            for _ in range(self.substeps):
                k1 = self.continuous(x, u, alpha, False)
                k2 = self.continuous(x + 0.5 * h * k1, u, alpha, False)
                k3 = self.continuous(x + 0.5 * h * k2, u, alpha, False)
                k4 = self.continuous(x + h * k3, u, alpha, False)
                x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            return x
        nb = x.shape[1]
        nz = 8 + self.num_features
        S = np.zeros((nb, 6, nz))
        S[:, :, :6] = np.eye(6)

        def stage(xs, dxs):
            f, A, Bu, G = self.continuous(xs, u, alpha, True)
            dk = np.matmul(A, dxs)
            dk[:, :, 6:8] += Bu
            dk[:, :, 8:] += G
            return f, dk

        for _ in range(self.substeps):
            k1, d1 = stage(x, S)
            k2, d2 = stage(x + 0.5 * h * k1, S + 0.5 * h * d1)
            k3, d3 = stage(x + 0.5 * h * k2, S + 0.5 * h * d2)
            k4, d4 = stage(x + h * k3, S + h * d3)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            S = S + (h / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
        return x, S

    def stable_substeps(self, X, U, alpha) -> int:
        """RK4 substeps per stage for stability along the states X (K, 6), inputs U (K, 2).

        The lateral/yaw modes of the bicycle are stiff at low speed (eigenvalues ≈ −53/v_x 1/s
        with the base tire), and explicit RK4 is stable for |λ| h ≤ 2.78.  This returns the
        smallest M in [substeps, max_substeps] with ρ(∂f/∂(v_x, v_y, ω)) · Ts / M ≤ 2.5 over
        the given stages (so the count is 1 at racing speed and grows at launch)."""
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        with np.errstate(all="ignore"):
            _, A, _, _ = self.continuous(X.T, U.T, alpha, True)
        A = A[:, 3:, 3:]
        finite = np.all(np.isfinite(A), axis=(1, 2))  # a diverged guess must not raise here
        rho = float(np.abs(np.linalg.eigvals(A[finite])).max()) if finite.any() else np.inf
        M = int(np.ceil(rho * self.Ts / 2.5)) if np.isfinite(rho) else self.max_substeps
        return int(np.clip(M, self.min_substeps, self.max_substeps))

    def step(self, x, u, alpha) -> np.ndarray:
        """The discretized prediction model for one state (6,) and input (2,)."""
        return self.discrete(np.asarray(x, float).reshape(6, 1),
                             np.asarray(u, float).reshape(2, 1), alpha)[:, 0]

    def dynamics_residual(self, z) -> np.ndarray:
        """``x_{k+1} − RK4(x_k, u_k, α)`` (N, 6) of a decision vector ``z``."""
        z = np.asarray(z, dtype=float)
        X = z[self._ix].reshape(self.N + 1, 6)
        U = z[self._iu].reshape(self.N, 2)
        return X[1:] - self.discrete(X[:-1].T, U.T, z[self._ia]).T

    # ------------------------------------------------------------------ dynamics evaluator
    def _build_dynamics_pattern(self):
        N, E = self.N, self.num_features
        nxv = 6 * (N + 1)
        rows, cols = [], []
        for k in range(N):
            for i in range(6):
                r = 6 * k + i
                rows.append(r)  # +I on x_{k+1}
                cols.append(6 * (k + 1) + i)
                for j in range(6):  # x_k block
                    rows.append(r)
                    cols.append(6 * k + j)
                for j in range(2):  # u_k block
                    rows.append(r)
                    cols.append(nxv + 2 * k + j)
                for j in range(E):  # α block
                    rows.append(r)
                    cols.append(nxv + 2 * N + j)
        self._jrows = np.array(rows)
        self._jcols = np.array(cols)
        self._pattern = list(zip(rows, cols))
        self._nv_dyn = nxv + 2 * N + E

    def _dynamics_values(self, v, jacobian):
        key = (v.tobytes(), self.substeps)
        if key == self._dyn_memo_key:
            r, J = self._dyn_memo_value
            return (r, J) if jacobian else r
        N = self.N
        X = v[:6 * (N + 1)].reshape(N + 1, 6)
        U = v[6 * (N + 1):6 * (N + 1) + 2 * N].reshape(N, 2)
        a = v[6 * (N + 1) + 2 * N:]
        if not jacobian:
            return (X[1:] - self.discrete(X[:-1].T, U.T, a).T).ravel()
        xn, S = self.discrete(X[:-1].T, U.T, a, jacobian=True)
        r = (X[1:] - xn.T).ravel()
        vals = np.concatenate([np.ones((N, 6, 1)), -S], axis=2).ravel()
        J = np.zeros((6 * N, self._nv_dyn))
        J[self._jrows, self._jcols] = vals
        r.flags.writeable = J.flags.writeable = False
        self._dyn_memo_key, self._dyn_memo_value = key, (r, J)
        return r, J

    def _dynamics_constraint(self, z):
        if z.dtype != object:
            return self._dynamics_values(np.asarray(z, dtype=float), False)
        self._gradient_evaluations += 1
        v = ExtractValue(z).ravel()
        r, J = self._dynamics_values(v, True)
        n = len(v)
        d0, d1 = z[0].derivatives(), z[-1].derivatives()
        identity = (d0.size == n and d0[0] == 1.0 and np.count_nonzero(d0) == 1
                    and d1[-1] == 1.0 and np.count_nonzero(d1) == 1)
        if not identity:  # general chain rule (solvers always pass the identity)
            grad = ExtractGradient(z)
            J = J @ grad if grad.size else np.zeros((len(r), 0))
        return InitializeAutoDiff(r, J)[:, 0]

    # ------------------------------------------------------------------ track linearization
    def _linearize(self, theta_bar, data=None):
        """Update the contouring/lag costs and track constraints about θ̄_1..θ̄_N (``data``: their
        coefficients as another program of the same track, weights and band computed them)."""
        if data is None:
            data = self._linearization(theta_bar)
        self._stage_data, self._track_data = data
        (Q, bvec, const), (A, lb, ub) = data
        if not self._deviation:
            for k in range(self.N):
                self._err_costs[k].UpdateCoefficients(Q[k], bvec[k], const[k], is_convex=True)
                self._track_cons[k].UpdateCoefficients(A[k], lb[k], ub[k])
        tb = np.asarray(theta_bar, dtype=float)[1:]
        self._set(self._th_box, tb - self.trust_region, tb + self.trust_region)
        self.theta_bar = np.asarray(theta_bar, dtype=float).copy()

    def _linearization(self, theta_bar):
        """The stage costs ``(Q, b, c)`` and track rows ``(A, lb, ub)`` about θ̄_1..θ̄_N."""
        w = self.weights
        tb = np.asarray(theta_bar, dtype=float)[1:]
        c = self.track.position(tb)
        t = self.track.tangent(tb)
        wl, wr = self.track.half_widths(tb)
        n = np.stack([-t[:, 1], t[:, 0]], axis=1)
        nc = np.sum(n * c, axis=1)
        tc = np.sum(t * c, axis=1)
        N = self.N
        qc = np.full(N, w.q_c)
        ql = np.full(N, w.q_l)
        qc[-1] *= w.terminal_factor
        ql[-1] *= w.terminal_factor
        # e_c = a_cᵀ[X, Y, θ] + b_c,  e_l = a_lᵀ[X, Y, θ] + b_l  (all stages at once)
        a_c = np.column_stack([n, np.zeros(N)])
        a_l = np.column_stack([-t, np.ones(N)])
        b_c, b_l = -nc, tc - tb
        Q = 2.0 * (qc[:, None, None] * a_c[:, :, None] * a_c[:, None, :]
                   + ql[:, None, None] * a_l[:, :, None] * a_l[:, None, :])
        bvec = 2.0 * ((qc * b_c)[:, None] * a_c + (ql * b_l)[:, None] * a_l)
        const = qc * b_c ** 2 + ql * b_l ** 2
        A = np.empty((N, 2, 3))
        A[:, :, :2] = n[:, None, :]
        A[:, 0, 2], A[:, 1, 2] = -1.0, 1.0
        m = self.margin + self.rti_tightening  # the band the program keeps
        lb = np.column_stack([np.full(N, -np.inf), nc - (wr - m)])
        ub = np.column_stack([nc + (wl - m), np.full(N, np.inf)])
        return (Q, bvec, const), (A, lb, ub)

    # ------------------------------------------------------------------ guesses
    def steer_limit(self, vx) -> np.ndarray:
        """Low-speed steering limit |δ| ≤ δ_max·clip((v − lo)/(hi − lo), 0, 1) (MpccBounds)."""
        b = self.bounds
        vx = np.asarray(vx, dtype=float)
        if b.steer_speed_hi <= b.steer_speed_lo:
            return np.full(vx.shape, b.delta_max)
        r = (vx - b.steer_speed_lo) / (b.steer_speed_hi - b.steer_speed_lo)
        return b.delta_max * np.clip(r, 0.0, 1.0)

    def cold_start(self, x0, alpha, theta0: Optional[float] = None) -> np.ndarray:
        """A guess from scratch: a pure-pursuit rollout of the prediction model with a speed
        target from the curvature ahead (``cold_speed`` on the tightest corner, scaled by
        sqrt of the radius), progress from projecting it, zero slack."""
        x0 = np.asarray(x0, dtype=float)
        if theta0 is None:
            theta0 = float(self.track.project(x0[0], x0[1])[0])
        b, N, p = self.bounds, self.N, self.params
        X = np.zeros((N + 1, 6))
        U = np.zeros((N, 2))
        th = np.zeros(N + 1)
        X[0], th[0] = x0, theta0
        kmax = 1.0 / self.track.min_radius
        self.substeps = self.stable_substeps(x0[None, :], np.zeros((1, 2)), alpha)
        for k in range(N):
            ahead = th[k] + np.linspace(0.0, 0.5 + 0.3 * max(X[k, 3], 0.0), 8)
            kappa = float(np.max(np.abs(self.track.curvature(ahead))))
            v_ref = self.cold_speed * np.sqrt(kmax / max(kappa, 1e-3))
            v_ref = min(v_ref, b.v_max)
            U[k] = _pure_pursuit(self.track, X[k], th[k], v_ref, p.lf + p.lr, b,
                                 float(self.steer_limit(X[k, 3])))
            if k > 0:  # respect the rate bounds
                du = np.array([b.dT_max, b.ddelta_max]) * self.Ts
                U[k] = np.clip(U[k], U[k - 1] - du, U[k - 1] + du)
            X[k + 1] = self.step(X[k], U[k], alpha)
            X[k + 1, 3] = max(X[k + 1, 3], b.vx_min)
            s, _, _ = self.track.project(X[k + 1, 0], X[k + 1, 1], s_guess=th[k], window=0.5)
            th[k + 1] = th[k] + max(_wrap_diff(float(s) - th[k], self.track.length), 0.0)
        vs = np.clip(np.diff(th) / self.Ts, 0.0, b.v_max)
        th = theta0 + np.concatenate([[0.0], np.cumsum(vs * self.Ts)])
        z = np.zeros(self.num_vars)
        self.prog.SetDecisionVariableValueInVector(self.x, X, z)
        self.prog.SetDecisionVariableValueInVector(self.th, th, z)
        self.prog.SetDecisionVariableValueInVector(self.u, U, z)
        self.prog.SetDecisionVariableValueInVector(self.vs, vs, z)
        self.prog.SetDecisionVariableValueInVector(self.alpha, np.asarray(alpha, float), z)
        return z

    def shift(self, z) -> np.ndarray:
        """The plan ``z`` shifted by one stage: the next warm start.

        States, progress, inputs, v_θ and slacks move one stage forward; the last stage is
        extended by propagating the prediction model with the last input (and θ with the last
        v_θ).  ``u_prev`` becomes the plan's first input (the one that was applied) and
        ``θ_0`` the plan's ``θ_1``.
        """
        z = np.asarray(z, dtype=float)
        out = z.copy()
        N = self.N
        X = z[self._ix].reshape(N + 1, 6)
        th = z[self._ith]
        U = z[self._iu].reshape(N, 2)
        vs, sl, a = z[self._ivs], z[self._isl], z[self._ia]
        with np.errstate(all="ignore"):
            x_ext = self.step(X[-1], U[-1], a)
        if not np.all(np.isfinite(x_ext)):
            x_ext = X[-1].copy()
        out[self._ix] = np.vstack([X[1:], x_ext]).ravel()
        out[self._ith] = np.r_[th[1:], th[-1] + self.Ts * vs[-1]]
        out[self._iu] = np.vstack([U[1:], U[-1:]]).ravel()
        out[self._ivs] = np.r_[vs[1:], vs[-1]]
        out[self._isl] = np.r_[sl[1:], sl[-1]]
        out[self._iup] = U[0]
        return out

    # ------------------------------------------------------------------ solve
    def solve(self, x0, alpha, guess=None):
        """Solve from the measured state ``x0`` (6,) with tire weights ``alpha`` (E,).

        ``guess``: a shifted previous plan (supplies θ_0, u_prev and the linearization
        points), or None for a cold start.  Returns ``(MpccSolution, z)``; ``solve_ms`` is
        the wall time of this call (all Solve calls and the in-place updates).
        """
        t_start = time.perf_counter()
        x0 = np.asarray(x0, dtype=float).ravel()
        alpha = np.asarray(alpha, dtype=float).ravel()
        self._split_alpha(alpha)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(alpha))):
            z = np.asarray(guess, float) if guess is not None else np.zeros(self.num_vars)
            return self._failure(x0, t_start, "non-finite input"), z
        sol = z = None
        if guess is not None:
            guess = np.asarray(guess, dtype=float).ravel()
            if guess.size in (self.num_core_vars, self.num_vars):  # an NLP plan in RTI, or back
                guess = np.concatenate([guess[:self.num_core_vars],
                                        np.zeros(self.num_vars - self.num_core_vars)])
            if guess.shape == (self.num_vars,) and np.all(np.isfinite(guess)):
                sol, z = self._warm_solve(x0, alpha, guess)
                restart = (self.cold_restart_after > 0
                           and self.consecutive_failures + 1 >= self.cold_restart_after)
                if sol.success or not restart:
                    return self._done(sol, z, t_start)
        sol2, z2 = self._cold_solve(x0, alpha)
        if sol is not None:
            sol2.solves += sol.solves
            sol2.iterations += sol.iterations
            if not sol2.success:  # keep the warm attempt's answer
                sol2, z2 = replace(sol, solves=sol2.solves, iterations=sol2.iterations), z
        return self._done(sol2, z2, t_start)

    def _done(self, sol, z, t_start):
        self.consecutive_failures = 0 if sol.success else self.consecutive_failures + 1
        sol.solve_ms = 1e3 * (time.perf_counter() - t_start)
        return sol, z

    def _prepare(self, z, x0, theta0, u_prev, alpha, like=None):
        """Pin the parameters, linearize about z's θ, steering limits from z's speeds.

        ``like``: an Mpcc of the same model, track, weights and band that has just prepared
        this plan (the lean path's NLP for its QPs): ``z`` is already its clipped guess, and
        its steering limits, substeps, model memo and track linearization are taken over (the
        same values, computed once)."""
        z[self._ix[:6]] = x0
        z[self._ia] = alpha
        z[self._iup] = u_prev
        self._set(self._x0_box, x0, x0)
        self._set(self._th0_box, theta0, theta0)
        self._set(self._uprev_box, u_prev, u_prev)
        self._set(self._alpha_box, alpha, alpha)
        if like is not None:
            self._steer_lim = like._steer_lim
            self._set(self._delta_box, -self._steer_lim, self._steer_lim)
            self.substeps = like.substeps
            self._memo_key, self._memo_value = like._memo_key, like._memo_value
            self._linearize(z[self._ith], (like._stage_data, like._track_data))
            return
        X = z[self._ix].reshape(self.N + 1, 6)
        lim = self._steer_lim = self.steer_limit(X[:-1, 3])
        self._set(self._delta_box, -lim, lim)
        # make the guess's inputs satisfy the bounds and the rate bounds (from u_prev)
        b = self.bounds
        U = z[self._iu].reshape(self.N, 2).copy()
        du = np.array([b.dT_max, b.ddelta_max]) * self.Ts
        pT, pd = (float(v) for v in np.asarray(u_prev, dtype=float))
        dT, dd = float(du[0]), float(du[1])
        Ul = U.tolist()
        for k, (T, d) in enumerate(Ul):  # sequential clipping, plain floats (N small numpy calls cost more)
            lk = float(lim[k])
            pT = min(max(min(max(T, pT - dT), pT + dT), b.T_min), b.T_max)
            pd = min(max(min(max(d, pd - dd), pd + dd), -lk), lk)
            Ul[k] = (pT, pd)
        z[self._iu] = np.asarray(Ul).ravel()
        z[self._ivs] = np.clip(z[self._ivs], 0.0, b.v_max)
        # substeps from the clipped guess: RTI then linearizes at the same points (memo hit)
        self.substeps = self.stable_substeps(X[:-1], z[self._iu].reshape(self.N, 2), alpha)
        self._linearize(z[self._ith])

    def _warm_solve(self, x0, alpha, guess):
        z = guess.copy()
        theta0 = float(guess[self._ith[0]])
        _, e_l = self.track.errors(x0[0], x0[1], theta0)
        e_l = float(e_l)
        if abs(e_l) > self.reproject_lag:
            s, _, _ = self.track.project(x0[0], x0[1], s_guess=theta0, window=1.0)
            shift = _wrap_diff(float(s) - theta0, self.track.length)
        else:
            shift = 0.0
        if shift != 0.0:
            z[self._ith] += shift
            theta0 += shift
        z[self._ith[0]] = theta0
        self._prepare(z, x0, theta0, guess[self._iup], alpha)
        start = None
        if self._qp is not None:  # SQP warm start: QPs of the same problem (same θ̄, bounds)
            zq = np.zeros(self._qp.num_vars)
            zq[:self.num_core_vars] = z[:self.num_core_vars]
            self._qp._prepare(zq, x0, theta0, guess[self._iup], alpha, like=self)
            qsol, zq = self._qp._run_rti(zq, cold=False)
            if qsol.success and np.all(np.isfinite(zq)):
                start = zq[:self.num_core_vars].copy()
        return self._run(z, cold=False) if start is None else self._run(z, cold=False, start=start)

    def _cold_solve(self, x0, alpha):
        theta0 = float(self.track.project(x0[0], x0[1])[0])
        z = self.cold_start(x0, alpha, theta0)
        solves = iterations = 0
        sol = z_new = None
        for _ in range(1 if self.rti else max(1, self.cold_iterations)):
            self._prepare(z, x0, theta0, np.zeros(2), alpha)
            sol, z_new = self._run(z, cold=True)
            solves += sol.solves
            iterations += sol.iterations
            if sol.success:
                moved = float(np.max(np.abs(z_new[self._ith] - z[self._ith])))
                z = z_new
                if moved < self.cold_theta_tol:  # the track linearization is consistent
                    break
        sol.solves, sol.iterations = solves, iterations
        return sol, (z if sol.success else z_new)

    def _linearize_dynamics(self, z):
        """RTI: replace each stage's dynamics by its linearization about ``z``:
        ``x_{k+1} = F(x̄_k, ū_k, ᾱ) + S_k ([x_k, u_k, α] − [x̄_k, ū_k, ᾱ])``."""
        N = self.N
        X = z[self._ix].reshape(N + 1, 6)
        U = z[self._iu].reshape(N, 2)
        a = z[self._ia]
        with np.errstate(all="ignore"):
            F, S = self.discrete(X[:-1].T, U.T, a, jacobian=True)
        if not (np.all(np.isfinite(F)) and np.all(np.isfinite(S))):
            return False
        S = S[:, :, :8]  # α is pinned at ᾱ: its term vanishes
        zbar = np.concatenate([X[:-1], U], axis=1)  # (N, 8)
        b = F.T - np.einsum("kij,kj->ki", S, zbar)
        A = np.zeros((N, 6, 14))
        A[:, :, :8] = -S
        A[:, :, 8:14] = np.eye(6)
        self._dyn_data = (A, b)
        if not self._deviation:
            for k in range(N):
                self._dyn_lin[k].UpdateCoefficients(A[k], b[k])
        self._set_soft_box(self._rti_u_box, U.ravel(), np.tile(self.rti_step_u, N))
        self._set_soft_box(self._rti_x_box, X[1:, 3:].ravel(), np.tile(self.rti_step_x, N))
        return True

    def _write_deviation(self, zbar):
        """Write the RTI QP in the deviation variables ``Δ = z − z̄`` (module docstring, "RTI
        QP variables"): every bound shifted by ``A z̄``, every cost re-expanded about ``z̄``."""
        for r in self._rows:
            r.write(zbar)
        for q in self._quadratics:
            q.write(zbar)
        Q, bq, cq = self._stage_data
        v = zbar[self._stage_idx]
        Qv = np.einsum("kij,kj->ki", Q, v)
        b2, c2 = bq + Qv, cq + np.einsum("ki,ki->k", v, bq + 0.5 * Qv)
        A, lb, ub = self._track_data
        sh = np.einsum("kij,kj->ki", A, zbar[self._track_idx])
        lb2, ub2 = lb - sh, ub - sh
        Ad, bd = self._dyn_data
        bd2 = bd - np.einsum("kij,kj->ki", Ad, zbar[self._dyn_idx])
        for k in range(self.N):
            self._err_costs[k].UpdateCoefficients(Q[k], b2[k], c2[k], is_convex=True)
            self._track_cons[k].UpdateCoefficients(A[k], lb2[k], ub2[k])
            self._dyn_lin[k].UpdateCoefficients(Ad[k], bd2[k])

    def _solve_qp(self, z):
        """One QP about the iterate ``z``: its result and plan (plan variables)."""
        if not self._deviation:
            result = self._solver.Solve(self.prog, z, self._options)
            return result, result.GetSolution()
        self._write_deviation(z)
        result = self._solver.Solve(self.prog, np.zeros(self.num_vars), self._options)
        return result, z + result.GetSolution()

    def _run(self, guess, cold, start=None):
        """The NLP from ``guess`` (prepared), or from ``start`` (the SQP warm start's plan):
        then first a pass capped at ``warm_major_iterations`` major iterations, accepted if
        converged or feasible, else continued from its iterate with the full options."""
        if self.rti:
            return self._run_rti(guess, cold)
        self._gradient_evaluations = 0
        if start is not None and self._capped_options:
            z = start
            for i, options in enumerate(self._capped_options + [self._options]):
                result = self._solver.Solve(self.prog, z, options)
                sol, z = self._pack(result, result.GetSolution(), cold, i + 1)
                if sol.success or not np.all(np.isfinite(z)):
                    break
        else:
            result = self._solver.Solve(self.prog, guess if start is None else start, self._options)
            sol, z = self._pack(result, result.GetSolution(), cold, 1)
        sol.iterations = self._gradient_evaluations
        return sol, z

    def _run_rti(self, z, cold):
        """Sequential QP with the exact (convex quadratic) cost Hessian and the dynamics
        linearized about the current iterate: ``rti_iterations`` QPs (``rti_cold_iterations``
        on a cold start), stopping early once a step moves no state or input by more than
        ``rti_step_tol``.  The track is re-linearized about each new iterate."""
        n_iter = max(1, self.rti_cold_iterations if cold else self.rti_iterations)
        result = None
        idx = np.concatenate([self._ix, self._iu])
        residual, best = np.inf, None
        for it in range(n_iter + self.rti_extra_iterations):
            if it > 0 and self.rti_relinearize_track:
                self._linearize(z[self._ith])
            if not self._linearize_dynamics(z):
                if result is None:
                    return self._failure(z[self._ix[:6]], time.perf_counter(), "non-finite linearization"), z
                break  # keep the last QP's plan (judged by _pack)
            result, z_new = self._solve_qp(z)
            if (not self.rti_soft_steps
                    and result.get_solution_result() == SolutionResult.kInfeasibleConstraints):
                # the measured state is off the plan by more than a step: solve again with the
                # step bounds soft (slack at the track slack's penalty weights)
                self._soften_step_boxes(True)
                result, z_new = self._solve_qp(z)
                self._soften_step_boxes(False)
            if not (result.is_success() and np.all(np.isfinite(z_new))):
                return self._pack(result, z_new, cold, it + 1)
            step = float(np.max(np.abs(z_new[idx] - z[idx])))
            z = z_new
            if it + 1 >= n_iter:
                # done unless the plan breaks the nonlinear dynamics: then re-linearize about
                # it (an extra SQP iteration), at most rti_extra_iterations times
                previous, residual = residual, float(np.max(np.abs(self.dynamics_residual(z))))
                if residual >= previous:  # the extra iteration did not help: keep the better plan
                    result, z, residual = best
                    break
                best = (result, z, residual)
                if residual <= self.rti_max_residual:
                    break
            elif step < self.rti_step_tol:
                residual = None
                break
        return self._pack(result, z, cold, it + 1, residual)

    def _pack(self, result, z, cold, solves, residual=None):
        """The MpccSolution of the plan ``z``; ``residual``: its dynamics residual if known."""
        N = self.N
        X = z[self._ix].reshape(N + 1, 6)
        U = z[self._iu].reshape(N, 2)
        finite = bool(np.all(np.isfinite(z)))
        ok = bool(result.is_success()) and finite
        status = result.get_solution_result().name
        if residual is None or not np.isfinite(residual):
            residual = float(np.max(np.abs(self.dynamics_residual(z)))) if finite else float("inf")
        if self.rti and ok and residual > self.rti_max_residual:
            ok, status = False, status + f"(dynamics residual {residual:.2g})"
        if (not ok and self.accept_feasible_iterate and np.all(np.isfinite(z))
                and result.get_solution_result() == SolutionResult.kIterationLimit
                and self.is_feasible(z)):
            ok, status = True, status + "(feasible iterate)"
        cost = float("nan")
        if ok:  # the solver's objective is the program's cost at z (EvalBindings costs ~0.6 ms)
            cost = float(result.get_optimal_cost())
            if not np.isfinite(cost):
                cost = self.cost(z)
        sol = MpccSolution(U[0].copy(), U, X, ok, 0.0, theta=z[self._ith], vs=z[self._ivs],
                           slack=z[self._isl], cost=cost, status=status, solves=solves, iterations=solves,
                           cold=cold, dynamics_residual=residual)
        return sol, z

    def is_feasible(self, z, tol: Optional[float] = None) -> bool:
        """All constraints of the program hold at ``z`` within ``tol`` (default
        ``feasibility_tol``); in RTI mode the nonlinear dynamics are checked too."""
        tol = self.feasibility_tol if tol is None else tol
        ok = bool(self.prog.CheckSatisfied(self.prog.GetAllConstraints(), self._program_point(z), tol))
        if self.rti:
            ok = ok and float(np.max(np.abs(self.dynamics_residual(z)))) <= tol
        return ok

    def cost(self, z) -> float:
        """Total cost of the decision vector ``z`` (the current linearization)."""
        return float(np.sum(self.prog.EvalBindings(self.prog.GetAllCosts(), self._program_point(z))))

    def _program_point(self, z):
        """The program's variables at the plan ``z``: z itself, or in deviation form Δ = 0 with the
        program written about z (the same constraint values and cost)."""
        z = np.asarray(z, dtype=float)
        if not self._deviation or self._dyn_data is None or self._stage_data is None:
            return z  # (before the first QP the program still holds its data in plan variables)
        self._write_deviation(z)
        return np.zeros_like(z)

    def _failure(self, x0, t_start, status):
        N = self.N
        return MpccSolution(self.safe_input(x0), np.tile(self.safe_input(x0), (N, 1)),
                            np.full((N + 1, 6), np.nan), False,
                            1e3 * (time.perf_counter() - t_start), status=status)

    # ------------------------------------------------------------------ protocol helpers
    def inputs_of(self, z) -> np.ndarray:
        """The planned inputs (N, 2) inside a decision vector."""
        return np.asarray(z)[self._iu].reshape(self.N, 2)

    def states_of(self, z) -> np.ndarray:
        return np.asarray(z)[self._ix].reshape(self.N + 1, 6)

    def theta_of(self, z) -> np.ndarray:
        return np.asarray(z)[self._ith]

    def safe_input(self, x0) -> np.ndarray:
        """Brake (T = T_min) and steer straight; below ``safe_stop_speed`` instead the
        throttle that cancels the drivetrain resistance (the model's rolling friction has no
        sign(v_x), so braking at standstill would drive the car backwards)."""
        x0 = np.asarray(x0, dtype=float).ravel()
        vx = float(x0[3]) if x0.size > 3 and np.isfinite(x0[3]) else 0.0
        if vx > self.safe_stop_speed:
            return np.array([self.bounds.T_min, 0.0])
        p = self.params
        v = max(vx, 0.0)
        T = (p.Cr0 + p.Cr2 * v * v) / (p.Cm1 - p.Cm2 * v)
        return np.array([float(np.clip(T, self.bounds.T_min, self.bounds.T_max)), 0.0])


# --------------------------------------------------------------------------- helpers
def _wrap_diff(d: float, length: float) -> float:
    """``d`` wrapped into ``(−length/2, length/2]``."""
    return float((d + 0.5 * length) % length - 0.5 * length)


def _pure_pursuit(track: Track, x, theta, v_ref, wheelbase, bounds: MpccBounds,
                  steer_max: float, lookahead: float = 0.25):
    goal = track.position(theta + lookahead)
    a = np.arctan2(goal[1] - x[1], goal[0] - x[0]) - x[2]
    a = (a + np.pi) % (2.0 * np.pi) - np.pi
    d = float(np.clip(np.arctan(2.0 * wheelbase * np.sin(a) / lookahead),
                      -steer_max, steer_max))
    T = float(np.clip(0.2 + 2.0 * (v_ref - x[3]), bounds.T_min, bounds.T_max))
    return np.array([T, d])


def ground_truth_mpcc(track: Track, tires: TirePair, params: CarParams = PAPER_PARAMS,
                      **kwargs):
    """The perfect-model MPCC for ``tires``: Pacejka features of the true (B, C) and
    α = [D_f, D_r].  Returns ``(mpcc, alpha)``; keyword arguments go to :class:`Mpcc`."""
    mpcc = Mpcc(track, PacejkaFeatures.of(tires.front), PacejkaFeatures.of(tires.rear),
                params=params, **kwargs)
    return mpcc, pacejka_alpha(tires)
