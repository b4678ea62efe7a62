"""The MPCC controller (paper §4.2; Liniger et al. 2015): the prediction model, the plan's layout and
a solve strategy composed, behind the problem protocol of
:class:`~metampc_drake.systems.mpc_controller.MpcController` (``num_vars``, ``nx``, ``nu``,
``num_features``, ``N``, ``shift``, ``solve``, ``inputs_of``, ``states_of``, ``safe_input``).
Each solve warm-starts from the shifted plan and falls back to a cold start after repeated
failures; the formulation is in docs/mpcc.md.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Callable, Optional

import numpy as np

from ...learning.featuremap import FeatureMap
from ...learning.pacejka import PacejkaFeatures, pacejka_alpha
from ...models.race_car import PAPER_PARAMS, CarParams
from ...models.tires import TirePair
from ...models.track import Track
from ..solution import MpccSolution
from . import guesses
from .layout import PlanLayout
from .model import FeatureBicycle
from .settings import MpccSettings
from .strategies import NlpStrategy, RtiStrategy, SolveStrategy

__all__ = ["Mpcc", "ground_truth_mpcc"]

#: a solve strategy's constructor: ``(settings, layout, model, track, safe_input) -> SolveStrategy``
Backend = Callable[[MpccSettings, PlanLayout, FeatureBicycle, Track, Callable], SolveStrategy]


class Mpcc:
    """MPCC of ``track`` with the tire features ``front_features``, ``rear_features`` (1-D slip;
    α = [α_f, α_r] arrives in :meth:`solve`), the car ``params`` and ``settings``
    (:class:`MpccSettings`; its defaults are the product's: ``MpccSettings(horizon=30)``,
    ``MpccSettings().replace(rti={"qp_solver": "piqp"})``).  The band keeps :attr:`margin` from
    each edge of ``track`` (:meth:`MpccSettings.edge_distance`), the program ``band_margin`` (the
    RTI's ``band_tightening`` added)

    ``model`` (:class:`FeatureBicycle`), ``layout`` (:class:`PlanLayout`: the plan's variables) and
    ``strategy`` (:class:`SolveStrategy`: RTI or NLP by ``settings.solver``, or ``backend(settings,
    layout, model, track, safe_input)``) are public; ``substeps`` are the RK4 substeps of the last
    solve (the next :meth:`shift` propagates with them)."""

    nx = 6
    nu = 2

    def __init__(self, track: Track, front_features: FeatureMap, rear_features: FeatureMap,
                 params: CarParams = PAPER_PARAMS, settings: Optional[MpccSettings] = None,
                 backend: Optional[Backend] = None):
        self.settings = s = settings if settings is not None else MpccSettings()
        self.track = track
        self.params = params
        self.model = FeatureBicycle(params, front_features, rear_features, s.Ts, s.vx_min,
                                    s.substeps, s.max_substeps, backend=s.model_backend)
        self.layout = PlanLayout(s.horizon, self.model.num_features, s.bounds.slip_max is not None)
        if backend is None:
            backend = RtiStrategy if s.is_rti else NlpStrategy
        self.strategy = backend(s, self.layout, self.model, track, self.safe_input)
        self.substeps = s.substeps
        #: the distance of the car's centre from each edge that the band keeps (the measure of a
        #: race's boundary violation), and the program's (with the RTI's band tightening)
        self.margin = s.edge_distance(track)
        self.band_margin = self.margin + s.rti.band_tightening
        self.consecutive_failures = 0  #: failed solves since the last success
        self.safe_stop_speed = 0.2  #: m/s, see safe_input
        #: the tire posterior's covariance (Σ_f, Σ_r) for the cautious mode (set_alpha_cov)
        self.alpha_cov = None
        #: a :class:`~.cold_starts.ColdStartMemo` for this controller's first cold start, or None
        self.cold_start_memo = None
        self._cold_started = False

    @property
    def uses_alpha_cov(self) -> bool:
        """Whether the controller takes the tire posterior's covariance (the cautious mode)."""
        return self.settings.cautious > 0.0

    @property
    def alpha_cov_size(self) -> int:
        """Entries of the covariance input: Σ_f (E_f × E_f) then Σ_r (E_r × E_r), row-major."""
        return self.model.E_f ** 2 + self.model.E_r ** 2

    def set_alpha_cov(self, cov) -> None:
        """The tire weights' posterior covariance for the next solves: the flat Σ_f then Σ_r (the
        tire estimator's ``alpha_cov``), or None (no caution)."""
        if cov is None:
            self.alpha_cov = None
            return
        cov = np.asarray(cov, dtype=float).ravel()
        Ef, Er = self.model.E_f, self.model.E_r
        if cov.size != Ef * Ef + Er * Er or not np.isfinite(cov).all():
            raise ValueError(f"alpha_cov must hold {Ef * Ef + Er * Er} finite entries, got {cov.size}")
        self.alpha_cov = (cov[:Ef * Ef].reshape(Ef, Ef), cov[Ef * Ef:].reshape(Er, Er))

    # ------------------------------------------------------------------ shortcuts
    N = property(lambda self: self.settings.horizon)
    Ts = property(lambda self: self.settings.Ts)
    bounds = property(lambda self: self.settings.bounds)
    weights = property(lambda self: self.settings.weights)
    num_features = property(lambda self: self.model.num_features)
    num_vars = property(lambda self: self.layout.num_vars)

    # ------------------------------------------------------------------ solve
    def solve(self, x0, alpha, guess=None):
        """Solve from the measured state ``x0`` (6,) with tire weights ``alpha`` (E,).

        ``guess``: a shifted previous plan (supplies θ_0, u_prev and the linearization
        points), or None for a cold start.  Returns ``(MpccSolution, z)``; ``solve_ms`` is
        the wall time of this call (all Solve calls and the in-place updates, without a
        strategy's one-off set-up).
        """
        t_start = time.perf_counter()
        x0 = np.asarray(x0, dtype=float).ravel()
        alpha = np.asarray(alpha, dtype=float).ravel()
        self.model.split_alpha(alpha)
        if not (np.isfinite(x0).all() and np.isfinite(alpha).all()):
            z = np.asarray(guess, float) if guess is not None else np.zeros(self.num_vars)
            return self._failure(x0, t_start, "non-finite input"), z
        sol = z = None
        if guess is not None:
            guess = np.asarray(guess, dtype=float).ravel()
            if guess.shape == (self.num_vars,) and np.isfinite(guess).all():
                z, theta0 = guesses.reproject(self.layout, self.track, guess, x0,
                                              self.settings.cold.reproject_lag)
                prep = self.prepare(z, x0, theta0, guess[self.layout.iup], alpha)
                sol, z = self.strategy.run(z, cold=False, prep=prep)
                restart_after = self.settings.cold.restart_after
                restart = restart_after > 0 and self.consecutive_failures + 1 >= restart_after
                if sol.success or not restart:
                    return self._done(sol, z, t_start)
        sol2, z2 = self._cold_solve(x0, alpha)
        if sol is not None:
            sol2.solves += sol.solves
            sol2.iterations += sol.iterations
            sol2.setup_s += sol.setup_s
            if not sol2.success:  # keep the warm attempt's answer
                sol2, z2 = replace(sol, solves=sol2.solves, iterations=sol2.iterations, setup_s=sol2.setup_s), z
        return self._done(sol2, z2, t_start)

    def _cold_solve(self, x0, alpha):
        memo = None if self._cold_started else self.cold_start_memo
        self._cold_started = True
        if memo is not None:
            key = memo.key(self, x0, alpha)
            hit = memo.get(key)
            if hit is not None:  # the answer, and the RK4 substeps the next shift propagates with
                sol, z, self.substeps = hit
                return sol, z
        sol, z = self._cold_solve_from_scratch(x0, alpha)
        if memo is not None:
            memo.put(key, sol, z, self.substeps)
        return sol, z

    def _cold_solve_from_scratch(self, x0, alpha):
        theta0 = float(self.track.project(x0[0], x0[1])[0])
        z = self.cold_start(x0, alpha, theta0)
        solves = iterations = 0
        sol = z_new = None
        for _ in range(self.strategy.cold_solves):
            prep = self.prepare(z, x0, theta0, np.zeros(2), alpha)
            sol, z_new = self.strategy.run(z, cold=True, prep=prep)
            solves += sol.solves
            iterations += sol.iterations
            if sol.success:
                moved = float(np.max(np.abs(z_new[self.layout.ith] - z[self.layout.ith])))
                z = z_new
                if moved < self.settings.cold.theta_tol:  # the track linearization is consistent
                    break
        sol.solves, sol.iterations = solves, iterations
        return sol, (z if sol.success else z_new)

    def _done(self, sol, z, t_start):
        self.consecutive_failures = 0 if sol.success else self.consecutive_failures + 1
        sol.solve_ms = 1e3 * (time.perf_counter() - t_start - sol.setup_s)
        return sol, z

    def _failure(self, x0, t_start, status):
        return MpccSolution.failure(self.safe_input(x0), self.N, 1e3 * (time.perf_counter() - t_start), status)

    def prepare(self, z, x0, theta0, u_prev, alpha) -> guesses.Preparation:
        """The preparation of a solve from the guess ``z`` (pinned and clipped in place): the
        parameters, steering limits, substeps and track linearization (:func:`guesses.prepare_guess`)."""
        prep = guesses.prepare_guess(self.settings, self.layout, self.model, self.track, z, x0, theta0, u_prev,
                                     alpha, self.band_margin, self.alpha_cov)
        self.substeps = prep.substeps
        return prep

    @property
    def program(self):
        """The NLP's :class:`~.program.MpccProgram` (SNOPT, IPOPT); the RTI has none (its QPs are in
        stage form: ``strategy.qp``)."""
        program = getattr(self.strategy, "program", None)
        if program is None:
            raise AttributeError("an RTI MPCC has no MathematicalProgram: its QPs are in stage form (strategy.qp)")
        return program

    @property
    def prog(self):
        """The NLP's MathematicalProgram (see :attr:`program`)."""
        return self.program.prog

    def is_feasible(self, z, tol: Optional[float] = None) -> bool:
        """All constraints of the NLP hold at ``z`` within ``tol`` (default ``feasibility_tol``)."""
        return self.program.is_feasible(z, tol)

    def cost(self, z) -> float:
        """The NLP's cost at ``z`` (its current track linearization)."""
        return self.program.cost(z)

    # ------------------------------------------------------------------ protocol helpers
    def cold_start(self, x0, alpha, theta0: Optional[float] = None) -> np.ndarray:
        """A guess from scratch (:func:`guesses.cold_start`)."""
        return guesses.cold_start(self.settings, self.layout, self.model, self.track, x0, alpha, theta0)

    def shift(self, z) -> np.ndarray:
        """The plan ``z`` shifted by one stage: the next warm start (:func:`guesses.shift`)."""
        return guesses.shift(self.layout, self.model, z, self.substeps)

    def inputs_of(self, z) -> np.ndarray:
        """The planned inputs (N, 2) inside a decision vector."""
        return self.layout.inputs_of(z)

    def states_of(self, z) -> np.ndarray:
        return self.layout.states_of(z)

    def theta_of(self, z) -> np.ndarray:
        return self.layout.theta_of(z)

    def step(self, x, u, alpha) -> np.ndarray:
        """The discretized prediction model for one state (6,) and input (2,) (the last solve's substeps)."""
        return self.model.step(x, u, alpha, self.substeps)

    def dynamics_residual(self, z) -> np.ndarray:
        """``x_{k+1} − RK4(x_k, u_k, α)`` (N, 6) of a decision vector ``z`` (the last solve's substeps)."""
        z = np.asarray(z, dtype=float)
        X, U = self.layout.states_of(z), self.layout.inputs_of(z)
        return X[1:] - self.model.discrete(X[:-1].T, U.T, z[self.layout.ia], self.substeps).T

    def safe_input(self, x0) -> np.ndarray:
        """Brake and steer straight; hold the car near standstill (:func:`guesses.safe_input`)."""
        return guesses.safe_input(self.params, self.bounds, x0, self.safe_stop_speed)


def ground_truth_mpcc(track: Track, tires: TirePair, params: CarParams = PAPER_PARAMS,
                      settings: Optional[MpccSettings] = None, **changes):
    """The perfect-model MPCC for ``tires``: Pacejka features of the true (B, C) and
    α = [D_f, D_r].  Returns ``(mpcc, alpha)``; ``changes`` (as :meth:`MpccSettings.replace` takes
    them) modify ``settings`` (default: :class:`MpccSettings`, the product's)."""
    settings = (settings if settings is not None else MpccSettings()).replace(**changes)
    mpcc = Mpcc(track, PacejkaFeatures.of(tires.front), PacejkaFeatures.of(tires.rear),
                params=params, settings=settings)
    return mpcc, pacejka_alpha(tires)
