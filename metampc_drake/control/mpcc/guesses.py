"""Where each MPCC solve starts (paper §4.2; docs/mpcc.md, "Variables"): the cold start (a
pure-pursuit rollout of the prediction model), the shifted previous plan, and the preparation of a
guess (pinned parameters, inputs clipped to the bounds, steering limits, RK4 substeps, the track
linearization about its θ).  The preparation is a value, so that two programs of the same settings
(the lean NLP path's NLP and its warm-start QP) can be prepared identically from one computation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...models.race_car import CarParams
from ...models.track import Track
from . import cautious
from . import compiled
from .contouring import TrackLinearization, linearize_track
from .layout import PlanLayout
from .model import FeatureBicycle
from .settings import MpccBounds, MpccSettings

__all__ = ["Preparation", "prepare_guess", "reproject", "cold_start", "shift", "steer_limit",
           "safe_input", "wrap_diff"]


@dataclass(frozen=True)
class Preparation:
    """The data a program is prepared with for one solve (:meth:`MpccProgram.prepare`)."""

    x0: np.ndarray
    theta0: float
    u_prev: np.ndarray
    alpha: np.ndarray
    steer_limit: np.ndarray  #: |δ_k| bounds, k = 0..N−1
    substeps: int  #: RK4 substeps per stage
    linearization: TrackLinearization
    band_margin: float | np.ndarray  #: the band's distance from each edge (per stage: cautious)
    slip_bound: np.ndarray | None  #: the slip bound per tire (front, rear), None: no bound


def wrap_diff(d: float, length: float) -> float:
    """``d`` wrapped into ``(−length/2, length/2]``."""
    return float((d + 0.5 * length) % length - 0.5 * length)


def steer_limit(bounds: MpccBounds, vx) -> np.ndarray:
    """Low-speed steering limit |δ| ≤ δ_max·clip((v − lo)/(hi − lo), 0, 1) (MpccBounds)."""
    b = bounds
    vx = np.asarray(vx, dtype=float)
    if b.steer_speed_hi <= b.steer_speed_lo:
        return np.full(vx.shape, b.delta_max)
    r = (vx - b.steer_speed_lo) / (b.steer_speed_hi - b.steer_speed_lo)
    return b.delta_max * np.clip(r, 0.0, 1.0)


def caution(settings: MpccSettings, model: FeatureBicycle, X, U, alpha, alpha_cov, band_margin: float):
    """The cautious mode's (slip bound per tire, band margin per stage) for a guess (X, U) and the
    tire posterior (``alpha``, ``alpha_cov`` = (Σ_f, Σ_r)) (:mod:`.cautious`), about the controller's
    ``band_margin``."""
    s = settings
    a_f, a_r = model.split_alpha(alpha)
    feats = (model.features_front, model.features_rear)
    bound = None
    slip_max = s.bounds.slip_max
    if slip_max is not None:
        bound = np.array([cautious.slip_tightening(f, a, c, slip_max, s.cautious)
                          for f, a, c in zip(feats, (a_f, a_r), alpha_cov)])
    slips = model.slip_angles(np.asarray(X)[:len(U)], U)
    sigma = np.hypot(*(cautious.force_std(f, c, slips[:, t]) for t, (f, c) in enumerate(zip(feats, alpha_cov))))
    extra = cautious.band_tightening(sigma, s.Ts, model.params.m, s.cautious, s.cautious_cap)
    return bound, band_margin + extra


def prepare_guess(settings: MpccSettings, layout: PlanLayout, model: FeatureBicycle, track: Track, z, x0, theta0,
                  u_prev, alpha, band_margin: float, alpha_cov=None) -> Preparation:
    """Pin x_0, α, u_prev in the guess ``z`` and clip its inputs to the bounds and rate bounds (in
    place); the steering limits and substeps from its speeds, the track linearized about its θ with
    the band ``band_margin`` from each edge; with ``settings.cautious`` and the tire posterior's
    ``alpha_cov`` (Σ_f, Σ_r), the cautious slip bound and band (:func:`caution`)."""
    p, s = layout, settings
    z[p.ix[:6]] = x0
    z[p.ia] = alpha
    z[p.iup] = u_prev
    N, Ts, b = p.N, s.Ts, s.bounds
    X = z[p.ix].reshape(N + 1, 6)
    lim = steer_limit(b, X[:-1, 3])
    U = z[p.iu].reshape(N, 2).copy()
    u_prev = np.asarray(u_prev, dtype=float)
    pT, pd = float(u_prev[0]), float(u_prev[1])
    dT, dd = float(b.dT_max) * Ts, float(b.ddelta_max) * Ts
    kernels = compiled.kernels()  # the clipping compiled where numba is installed: the same floats
    if kernels is not None:
        Uc = np.empty((N, 2))
        kernels.clip_guess_inputs(U, np.ascontiguousarray(lim, dtype=float), pT, pd, dT, dd, float(b.T_min),
                                  float(b.T_max), Uc)
        z[p.iu] = Uc.ravel()
    else:
        Ul = U.tolist()
        for k, (T, d) in enumerate(Ul):  # sequential clipping, plain floats (N small numpy calls cost more)
            lk = float(lim[k])
            pT = min(max(min(max(T, pT - dT), pT + dT), b.T_min), b.T_max)
            pd = min(max(min(max(d, pd - dd), pd + dd), -lk), lk)
            Ul[k] = (pT, pd)
        z[p.iu] = np.asarray(Ul).ravel()
    z[p.ivs] = np.minimum(np.maximum(z[p.ivs], 0.0), b.v_max)  # np.clip's values, at a third of its cost
    # substeps from the clipped guess: the RTI then linearizes at the same points
    substeps = model.stable_substeps(X[:-1], z[p.iu].reshape(N, 2), alpha)
    bound = None if s.bounds.slip_max is None else np.full(2, s.bounds.slip_max)
    margin = float(band_margin)
    if s.cautious > 0.0 and alpha_cov is not None:
        bound, margin = caution(s, model, X, z[p.iu].reshape(N, 2), alpha, alpha_cov, margin)
    lin = linearize_track(track, s.weights, margin, z[p.ith])
    return Preparation(x0, theta0, u_prev, alpha, lim, substeps, lin, margin, bound)


def reproject(layout: PlanLayout, track: Track, guess, x0, reproject_lag: float):
    """The guess with θ_0 ← the guess's θ_0, re-projected locally (the whole θ shifted) if the lag
    error of ``x0`` there exceeds ``reproject_lag``; returns ``(z, θ_0)``."""
    ith = layout.ith
    z = guess.copy()
    theta0 = float(guess[ith[0]])
    _, e_l = track.errors(x0[0], x0[1], theta0)
    e_l = float(e_l)
    if abs(e_l) > reproject_lag:
        s, _, _ = track.project(x0[0], x0[1], s_guess=theta0, window=1.0)
        d = wrap_diff(float(s) - theta0, track.length)
    else:
        d = 0.0
    if d != 0.0:
        z[ith] += d
        theta0 += d
    z[ith[0]] = theta0
    return z, theta0


def _pure_pursuit(track: Track, x, theta, v_ref, wheelbase, bounds: MpccBounds,
                  steer_max: float, lookahead: float = 0.25):
    goal = track.position(theta + lookahead)
    a = np.arctan2(goal[1] - x[1], goal[0] - x[0]) - x[2]
    a = (a + np.pi) % (2.0 * np.pi) - np.pi
    d = float(np.clip(np.arctan(2.0 * wheelbase * np.sin(a) / lookahead),
                      -steer_max, steer_max))
    T = float(np.clip(0.2 + 2.0 * (v_ref - x[3]), bounds.T_min, bounds.T_max))
    return np.array([T, d])


def cold_start(settings: MpccSettings, layout: PlanLayout, model: FeatureBicycle, track: Track, x0, alpha,
               theta0=None) -> np.ndarray:
    """A guess from scratch: a pure-pursuit rollout of the prediction model (in the substeps that
    x_0 needs) with a speed target from the curvature ahead (``ColdStart.speed`` on the tightest
    corner, scaled by sqrt of the radius), progress from projecting it, zero slack."""
    x0 = np.asarray(x0, dtype=float)
    if theta0 is None:
        theta0 = float(track.project(x0[0], x0[1])[0])
    s = settings
    b, N, p, Ts = s.bounds, layout.N, model.params, s.Ts
    X = np.zeros((N + 1, 6))
    U = np.zeros((N, 2))
    th = np.zeros(N + 1)
    X[0], th[0] = x0, theta0
    kmax = 1.0 / track.min_radius
    substeps = model.stable_substeps(x0[None, :], np.zeros((1, 2)), alpha)
    for k in range(N):
        ahead = th[k] + np.linspace(0.0, 0.5 + 0.3 * max(X[k, 3], 0.0), 8)
        kappa = float(np.max(np.abs(track.curvature(ahead))))
        v_ref = s.cold.speed * np.sqrt(kmax / max(kappa, 1e-3))
        v_ref = min(v_ref, b.v_max)
        U[k] = _pure_pursuit(track, X[k], th[k], v_ref, p.lf + p.lr, b,
                             float(steer_limit(b, X[k, 3])))
        if k > 0:  # respect the rate bounds
            du = np.array([b.dT_max, b.ddelta_max]) * Ts
            U[k] = np.clip(U[k], U[k - 1] - du, U[k - 1] + du)
        X[k + 1] = model.step(X[k], U[k], alpha, substeps)
        X[k + 1, 3] = max(X[k + 1, 3], b.v_min)
        sk, _, _ = track.project(X[k + 1, 0], X[k + 1, 1], s_guess=th[k], window=0.5)
        th[k + 1] = th[k] + max(wrap_diff(float(sk) - th[k], track.length), 0.0)
    vs = np.clip(np.diff(th) / Ts, 0.0, b.v_max)
    th = theta0 + np.concatenate([[0.0], np.cumsum(vs * Ts)])
    z = np.zeros(layout.num_vars)
    L = layout
    z[L.ix], z[L.ith], z[L.iu], z[L.ivs] = X.ravel(), th, U.ravel(), vs
    z[L.ia] = np.asarray(alpha, float)
    return z


def shift(layout: PlanLayout, model: FeatureBicycle, z, substeps: int) -> np.ndarray:
    """The plan ``z`` shifted by one stage: the next warm start.

    States, progress, inputs, v_θ and slacks move one stage forward; the last stage is extended by
    propagating the prediction model (``substeps`` RK4 steps) with the last input (and θ with the
    last v_θ).  ``u_prev`` becomes the plan's first input (the one that was applied) and ``θ_0`` the
    plan's ``θ_1``.
    """
    p = layout
    z = np.asarray(z, dtype=float)
    out = z.copy()
    N = p.N
    X = z[p.ix].reshape(N + 1, 6)
    th = z[p.ith]
    U = z[p.iu].reshape(N, 2)
    vs, sl, a = z[p.ivs], z[p.isl], z[p.ia]
    with model.quiet():
        x_ext = model.step(X[-1], U[-1], a, substeps)
    if not np.isfinite(x_ext).all():
        x_ext = X[-1].copy()
    out[p.ix] = _shifted(X, x_ext).ravel()
    out[p.ith] = _shifted(th, th[-1] + model.Ts * vs[-1])
    out[p.iu] = _shifted(U, U[-1]).ravel()
    out[p.ivs] = _shifted(vs, vs[-1])
    out[p.isl] = _shifted(sl, sl[-1])
    out[p.iup] = U[0]
    return out


def _shifted(a, last):
    """``a`` one entry (row) forward, ``last`` appended."""
    out = np.empty_like(a)
    out[:-1] = a[1:]
    out[-1] = last
    return out


def safe_input(params: CarParams, bounds: MpccBounds, x0, stop_speed: float = 0.2) -> np.ndarray:
    """Brake (T = T_min) and steer straight; below ``stop_speed`` instead the throttle that
    cancels the drivetrain resistance (the model's rolling friction has no sign(v_x), so braking
    at standstill would drive the car backwards)."""
    x0 = np.asarray(x0, dtype=float).ravel()
    vx = float(x0[3]) if x0.size > 3 and np.isfinite(x0[3]) else 0.0
    if vx > stop_speed:
        return np.array([bounds.T_min, 0.0])
    p = params
    v = max(vx, 0.0)
    T = (p.Cr0 + p.Cr2 * v * v) / (p.Cm1 - p.Cm2 * v)
    return np.array([float(np.clip(T, bounds.T_min, bounds.T_max)), 0.0])
