"""Online BLR estimator LeafSystem (paper Algorithm 1, line 11).

At each periodic update it forms a measurement from consecutive states and the input applied in
between, ``(z, y) = observe(x_prev, u_prev, x)`` (z: the feature input, y: one value per learned
output), and applies the exact recursive BLR update of ``blr.info_update`` to one information
state per output, all over the shared feature map Φ.  The information states ``[b, vec(Λ)]`` live
in the Context's discrete state, so a Context fully describes the estimate.

Measurements with a non-finite state, input, z or y, or that ``observe`` declares meaningless by
returning ``None``, are rejected and counted; the estimate is left unchanged.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from .. import blr
from ..features.featuremap import FeatureModel

#: layout of the ``estimator_stats`` output
STATS = ("updates", "rejected")


class BlrEstimator(LeafSystem):
    """Inputs ``state`` (nx) and ``control`` (nu, the input held since the previous update).

    Outputs ``alpha_mean`` (D·E, output d's weights at [d·E:(d+1)·E]), ``alpha_cov`` (D·E·E,
    row-major per output) and ``estimator_stats`` (see ``STATS``).
    """

    def __init__(self, model: FeatureModel, observe, nx: int, nu: int, period: float,
                 offset: float = 0.0, forgetting: float = 1.0):
        super().__init__()
        self.model, self.observe = model, observe
        self.forgetting = float(forgetting)
        E, D = model.num_features, model.output_dim
        self._E, self._D, self._nx = E, D, nx
        self._prior_info = [blr.prior_info_vector(model.prior_mean[d], model.prior_cov[d]) for d in range(D)]
        self.DeclareVectorInputPort("state", nx)
        self.DeclareVectorInputPort("control", nu)
        self._info = self.DeclareDiscreteState(BasicVector(np.concatenate(self._prior_info)))
        # memory: [x_prev (nx), have_prev]
        self._memory = self.DeclareDiscreteState(nx + 1)
        self._stats = self.DeclareDiscreteState(len(STATS))
        self.DeclareVectorOutputPort("alpha_mean", D * E, self._calc_mean,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._info)})
        self.DeclareVectorOutputPort("alpha_cov", D * E * E, self._calc_cov,
                                     prerequisites_of_calc={self.discrete_state_ticket(self._info)})
        self.DeclareStateOutputPort("estimator_stats", self._stats)
        self.DeclareInitializationDiscreteUpdateEvent(self._remember)
        self.DeclarePeriodicDiscreteUpdateEvent(period, offset, self._update)

    def moments(self, context):
        """Per-output posterior ``[(mean (E,), cov (E, E)), ...]`` of this context."""
        info = context.get_discrete_state(self._info).get_value()
        n = blr.state_size(self._E)
        return [blr.info_to_moments(info[d * n:(d + 1) * n], self._E) for d in range(self._D)]

    def _calc_mean(self, context, output):
        output.SetFromVector(np.concatenate([m for m, _ in self.moments(context)]))

    def _calc_cov(self, context, output):
        output.SetFromVector(np.concatenate([S.ravel() for _, S in self.moments(context)]))

    def _remember(self, context, discrete_state):
        x = self.get_input_port(0).Eval(context)
        ok = float(np.all(np.isfinite(x)))
        discrete_state.get_mutable_vector(self._memory).SetFromVector(np.r_[np.nan_to_num(x), ok])

    def _update(self, context, discrete_state):
        x = self.get_input_port(0).Eval(context)
        u = self.get_input_port(1).Eval(context)
        memory = context.get_discrete_state(self._memory).get_value()
        x_prev, have_prev = memory[:self._nx], memory[self._nx] > 0
        stats = context.get_discrete_state(self._stats).get_value().copy()
        x_ok = bool(np.all(np.isfinite(x)))
        if have_prev:
            measurement = self.observe(x_prev, u, x) if x_ok and np.all(np.isfinite(u)) else None
            info = context.get_discrete_state(self._info).get_value()
            new_info = self._assimilate(info, measurement)
            if new_info is None:
                stats[1] += 1
            else:
                stats[0] += 1
                discrete_state.get_mutable_vector(self._info).SetFromVector(new_info)
        discrete_state.get_mutable_vector(self._stats).SetFromVector(stats)
        discrete_state.get_mutable_vector(self._memory).SetFromVector(np.r_[np.nan_to_num(x), float(x_ok)])

    def _assimilate(self, info, measurement):
        """The updated information states, or None when the measurement is rejected."""
        if measurement is None:
            return None
        z, y = measurement
        y = np.atleast_1d(np.asarray(y, dtype=float))
        if y.shape != (self._D,) or not np.all(np.isfinite(y)) or not np.all(np.isfinite(z)):
            return None
        phi = self.model.features(np.asarray(z, dtype=float))
        if not np.all(np.isfinite(phi)):
            return None
        n = blr.state_size(self._E)
        try:
            return np.concatenate([
                blr.info_update(info[d * n:(d + 1) * n], phi, y[d], self.model.noise_var[d],
                                self.forgetting, self._prior_info[d])
                for d in range(self._D)])
        except ValueError:  # e.g. |φ|²/σ² overflows: reject, as for any meaningless measurement
            return None
