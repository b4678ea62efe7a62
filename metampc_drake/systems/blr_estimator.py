"""Online BLR estimator LeafSystem (paper Algorithm 1, line 11).

At each periodic update it forms a measurement from consecutive states and the input applied in
between, ``(z, y) = observe(x_prev, u_prev, x)`` (z: the feature input(s), y: one value per
learned output), and updates one estimate per output, all over the shared feature map Φ.

Feature inputs
--------------
* shared: ``z`` of shape ``(d,)`` (or a scalar when d = 1) — one Φ(z) for all D outputs (the
  mountain car);
* per output: ``z`` of shape ``(D, d)`` — row k is output k's feature input, φ_k = Φ(z[k]) (the
  race car's front/rear tire: ``z = [[s_f], [s_r]]``).

A 2-D ``z`` is always read as per-output rows (its first dimension must be D).

Update rules
------------
* default, exact recursive BLR (``blr.multi_info_update``, the update of
  :class:`~metampc_drake.learning.blr.MultiOutputBLR` and :func:`~metampc_drake.learning.replay.replay`;
  optional exponential forgetting λ = ``forgetting``): the discrete state holds one information state ``[b, vec(Λ)]`` per
  output; ``alpha_mean``/``alpha_cov`` are the exact posterior moments (``blr.info_to_moments``).
* ``sequential=(eta, sigma_w)``: the paper's sequential mean update
  ``μ ← μ + η((y − μᵀφ)φ − σ_w²μ)`` (``blr.sequential_mean_update``; MINUS sign, docs/method.md);
  the discrete state holds the D means, starting at the prior means; ``alpha_cov`` is the prior
  covariance, NOT updated (as ``blr.SequentialMeanBLR.cov``).  Forgetting does not apply
  (``forgetting`` must be 1).

With ``change_test`` (a :class:`~metampc_drake.learning.change_test.ChangeTest`, exact BLR only) each
output's normalized innovations are tested over a window before every update. When any output's
test fires, the task has changed: every output's data are dropped (the estimates are back at the
prior) before the sample is assimilated, and ``resets`` counts it. This follows a changing task
(grip) without a forgetting that makes the estimate jitter between changes.

Either way the Context fully describes the estimate.

Measurements with a non-finite state, input, z or y, of the wrong shape, or that ``observe``
declares meaningless by returning ``None``, are rejected and counted; the estimate is left
unchanged (bit for bit).
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from .. import compiled
from ..learning import blr
from ..learning.change_test import ChangeTest
from ..learning.featuremap import FeatureModel, SoRFeatures

#: layout of the ``estimator_stats`` output
STATS = ("updates", "rejected", "resets")


def _sor_arguments(model: FeatureModel):
    """(Z, c, scale, noise variances) of the compiled update
    (:func:`metampc_drake.compiled.blr.multi_info_update`) for ``model``, or None: another basis, or
    a noise variance the numpy path rejects."""
    fm = model.features
    noise_var = np.asarray(model.noise_var, dtype=float).reshape(-1)
    if not (isinstance(fm, SoRFeatures) and fm.input_dim == 1 and np.ndim(fm.lengthscale) == 0
            and noise_var.size == model.output_dim and np.isfinite(noise_var).all() and (noise_var > 0.0).all()):
        return None
    return np.ascontiguousarray(fm.Z[:, 0], dtype=float), float(fm.exponent), float(fm.outputscale), noise_var


def _is_float_array(a, shape) -> bool:
    return isinstance(a, np.ndarray) and a.dtype == np.float64 and a.shape == shape


class BlrEstimator(LeafSystem):
    """Inputs ``state`` (nx) and ``control`` (nu, the input held since the previous update).

    Outputs ``alpha_mean`` (D·E, output d's weights at [d·E:(d+1)·E]), ``alpha_cov`` (D·E·E,
    row-major per output) and ``estimator_stats`` (see ``STATS``).

    ``sequential=None`` (default): exact recursive BLR; ``sequential=(eta, sigma_w)``: the
    paper's sequential mean update (see the module docstring); ``change_test``: reset every output
    to its prior when any output's innovations fail the test.
    """

    def __init__(self, model: FeatureModel, observe, nx: int, nu: int, period: float,
                 offset: float = 0.0, forgetting: float = 1.0, sequential=None,
                 change_test: ChangeTest | None = None):
        super().__init__()
        self.model, self.observe = model, observe
        self.forgetting = float(forgetting)
        self.change_test = change_test
        if change_test is not None and sequential is not None:
            raise ValueError("the change test applies to the exact BLR, not the sequential mean update")
        if not (0.0 < self.forgetting <= 1.0):
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        E, D = model.num_features, model.output_dim
        self._E, self._D, self._nx = E, D, nx
        if sequential is None:
            self.sequential = None
            self._prior_info = [blr.prior_info_vector(model.prior_mean[d], model.prior_cov[d])
                                for d in range(D)]
            initial = np.concatenate(self._prior_info)
        else:
            eta, sigma_w = (float(v) for v in sequential)
            if not (np.isfinite(eta) and eta > 0.0 and np.isfinite(sigma_w)):
                raise ValueError(f"sequential=(eta, sigma_w) needs eta > 0 and finite sigma_w, "
                                 f"got {sequential!r}")
            if self.forgetting != 1.0:
                raise ValueError("forgetting does not apply to the sequential mean update")
            self.sequential = (eta, sigma_w)
            self._prior_info = None
            self._prior_cov_flat = np.concatenate([model.prior_cov[d].ravel() for d in range(D)])
            initial = np.asarray(model.prior_mean, dtype=float).reshape(-1).copy()
        #: the compiled update's arguments (:mod:`metampc_drake.compiled.blr`, the same floats, on the
        #: numba backend) where it applies: exact BLR, no forgetting or change test, SoR features of a
        #: scalar input; else None
        self._sor = None
        if sequential is None and change_test is None and self.forgetting == 1.0:
            self._sor = _sor_arguments(model)
        self.DeclareVectorInputPort("state", nx)
        self.DeclareVectorInputPort("control", nu)
        # exact: [b_d, vec(Λ_d)] per output; sequential: [μ_d] per output
        self._info = self.DeclareDiscreteState(BasicVector(initial))
        # memory: [x_prev (nx), have_prev]
        self._memory = self.DeclareDiscreteState(nx + 1)
        self._stats = self.DeclareDiscreteState(len(STATS))
        if change_test is not None:  # per output [ν²_1..ν²_W, count]
            self._window = self.DeclareDiscreteState(np.tile(change_test.initial_state(), D))
        self.DeclareVectorOutputPort("alpha_mean", D * E, self._calc_mean,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._info)})
        self.DeclareVectorOutputPort("alpha_cov", D * E * E, self._calc_cov,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._info)})
        self.DeclareStateOutputPort("estimator_stats", self._stats)
        self.DeclareInitializationDiscreteUpdateEvent(self._remember)
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._update)

    def moments(self, context):
        """Per-output posterior ``[(mean (E,), cov (E, E)), ...]`` of this context.

        Sequential mode: ``(μ_d, prior covariance of output d)``.
        """
        info = context.get_discrete_state(self._info).get_value()
        E = self._E
        if self.sequential is not None:
            return [(info[d * E:(d + 1) * E].copy(), self.model.prior_cov[d].copy())
                    for d in range(self._D)]
        n = blr.state_size(E)
        return [blr.info_to_moments(info[d * n:(d + 1) * n], E) for d in range(self._D)]

    def _calc_mean(self, context, output):
        info = context.get_discrete_state(self._info).get_value()
        if self.sequential is not None:
            output.SetFromVector(info)
            return
        kernels = compiled.twin("blr")
        if kernels is not None:  # compiled (equal to round-off); a failure takes the numpy path's error
            mean = np.empty(self._D * self._E)
            if kernels.info_to_mean(info, self._D, self._E, mean):
                output.SetFromVector(mean)
                return
        n = blr.state_size(self._E)
        output.SetFromVector(np.concatenate([blr.info_to_mean(info[d * n:(d + 1) * n], self._E)
                                             for d in range(self._D)]))

    def _calc_cov(self, context, output):
        if self.sequential is not None:
            output.SetFromVector(self._prior_cov_flat)
            return
        output.SetFromVector(np.concatenate([S.ravel() for _, S in self.moments(context)]))

    def _remember(self, context, discrete_state):
        x = self.get_input_port(0).Eval(context)
        discrete_state.get_mutable_vector(self._memory).SetFromVector(self._memory_of(x, bool(np.isfinite(x).all())))

    def _memory_of(self, x, x_ok: bool) -> np.ndarray:
        """The memory ``[x (non-finite entries zeroed, as nan_to_num), x finite]``."""
        out = np.empty(self._nx + 1)
        out[:self._nx] = x if x_ok else np.nan_to_num(x)
        out[self._nx] = float(x_ok)
        return out

    def _update(self, context, discrete_state):
        x = self.get_input_port(0).Eval(context)
        u = self.get_input_port(1).Eval(context)
        memory = context.get_discrete_state(self._memory).get_value()
        x_prev, have_prev = memory[:self._nx], memory[self._nx] > 0
        stats = context.get_discrete_state(self._stats).get_value().copy()
        x_ok = bool(np.isfinite(x).all())
        if have_prev:
            measurement = self.observe(x_prev, u, x) if x_ok and np.isfinite(u).all() else None
            info = context.get_discrete_state(self._info).get_value()
            window = (None if self.change_test is None
                      else context.get_discrete_state(self._window).get_value())
            new = self._assimilate(info, measurement, window)
            if new is None:
                stats[1] += 1
            else:
                new_info, new_window, resets = new
                stats[0] += 1
                stats[2] += resets
                discrete_state.get_mutable_vector(self._info).SetFromVector(new_info)
                if new_window is not None:
                    discrete_state.get_mutable_vector(self._window).SetFromVector(new_window)
        discrete_state.get_mutable_vector(self._stats).SetFromVector(stats)
        discrete_state.get_mutable_vector(self._memory).SetFromVector(self._memory_of(x, x_ok))

    def _features(self, z):
        """Per-output feature vectors ``[φ_0, ..., φ_{D-1}]`` of ``z``, or None (reject)."""
        try:
            z = np.asarray(z, dtype=float)
        except (TypeError, ValueError):
            return None
        if not np.isfinite(z).all():
            return None
        try:
            if z.ndim == 2:  # per-output feature inputs, one row per output
                if z.shape[0] != self._D:
                    return None
                phis = [self.model.features(z[d]) for d in range(self._D)]
            else:  # one feature input shared by all outputs
                phis = [self.model.features(z)] * self._D
        except ValueError:  # wrong feature-input dimension
            return None
        if not all(np.isfinite(phi).all() for phi in phis):
            return None
        return phis

    def _assimilate(self, info, measurement, window=None):
        """(updated estimator state, updated change-test window or None, resets), or None when
        the measurement is rejected."""
        if measurement is None:
            return None
        z, y = measurement
        kernels = compiled.twin("blr") if self._sor is not None else None
        if kernels is not None and _is_float_array(z, (self._D, 1)) and _is_float_array(y, (self._D,)):
            out = np.empty(info.size)
            ok = kernels.multi_info_update(info, z.reshape(-1), y, *self._sor, out)
            return (out, None, 0) if ok else None
        y = np.atleast_1d(np.asarray(y, dtype=float))
        if y.shape != (self._D,) or not np.isfinite(y).all():
            return None
        phis = self._features(z)
        if phis is None:
            return None
        try:
            if self.sequential is not None:
                E = self._E
                eta, sigma_w = self.sequential
                return np.concatenate([
                    blr.sequential_mean_update(info[d * E:(d + 1) * E], phis[d], y[d], eta, sigma_w)
                    for d in range(self._D)]), None, 0
            n = blr.state_size(self._E)
            parts = [info[d * n:(d + 1) * n] for d in range(self._D)]
            windows, resets = None, 0
            if self.change_test is not None:
                m = self.change_test.state_size
                tested = [self.change_test.push(window[d * m:(d + 1) * m],
                                                blr.normalized_innovation(parts[d], phis[d], y[d],
                                                                          self.model.noise_var[d]))
                          for d in range(self._D)]
                windows = [w for w, _ in tested]
                if any(fired for _, fired in tested):  # a new task: every output back to its prior
                    parts = list(self._prior_info)
                    windows = [self.change_test.initial_state()] * self._D
                    resets = 1
            new = blr.multi_info_update(np.concatenate(parts), phis, y, self.model.noise_var, self.forgetting,
                                        self._prior_info)
            return new, (np.concatenate(windows) if windows else None), resets
        except ValueError:  # e.g. |φ|²/σ² overflows: reject, as for any meaningless measurement
            return None
