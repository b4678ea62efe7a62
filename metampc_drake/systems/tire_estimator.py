"""Online learning of the race car's lateral tire forces (paper §4.2, Algorithm 1; docs/race_car.md).

Front and rear tire are two outputs of one :class:`~metampc_drake.learning.featuremap.FeatureModel`
(shared basis Φ over the slip angle, input dimension 1, one BLR per tire), fed by
:class:`~metampc_drake.systems.blr_estimator.BlrEstimator` with per-output feature inputs
``z = [[s_f], [s_r]]``.

Measurement (:func:`tire_observation`)
--------------------------------------
From consecutive plant states ``x_prev → x`` (``dt`` apart, ``u_prev = [T, δ]`` held in
between) the lateral dynamics are inverted at the step midpoint, exactly as
:func:`metampc_drake.models.race_car.lateral_forces_from_states` does::

    x_m = (x_prev + x) / 2,  v̇_y ≈ (v_y − v_y,prev)/dt,  ω̇ ≈ (ω − ω_prev)/dt
    F_r + F_f cosδ = m (v̇_y + v_x,m ω_m),   F_f l_f cosδ − F_r l_r = I_z ω̇

and paired with the slips at the same midpoint, ``(s_f, s_r) = slip_angles(x_m, u_prev)``.
On noise-free steps the observed forces equal the tire curves at those slips up to an O(dt²)
error (central differences about the step midpoint).

Rejected (``None``, counted by the estimator): ``v_x < vx_min`` at either state (the slip angles
are meaningless at low speed and the force noise, ∝ 1/dt, dominates), any non-finite state,
input, force or slip, or ``|s_f|`` or ``|s_r|`` above ``max_slip`` (rad).

Where numba is installed, float states and inputs take the compiled twin
(``compiled.race_car.tire_observation``, on the numba backend: the same floats and rejections, tested).
"""

from __future__ import annotations

import numpy as np

from ..learning.featuremap import FeatureModel
from .. import compiled
from ..models import race_car as rc
from ..models.race_car import PAPER_PARAMS, CarParams, is_float_vector
from .blr_estimator import BlrEstimator

__all__ = ["TIRE_DT", "tire_observation", "TireForceEstimator"]

#: default estimator period: the plant's 120 Hz
TIRE_DT = 1.0 / 120.0


def tire_observation(params: CarParams = PAPER_PARAMS, dt: float = TIRE_DT, vx_min: float = 0.3,
                     max_slip: float = 0.6):
    """``observe(x_prev, u_prev, x) -> (z, y) | None`` for :class:`BlrEstimator`.

    ``z = [[s_f], [s_r]]`` (midpoint slips, rad), ``y = [F_f, F_r]`` (N); see the module
    docstring for the formulas and the rejection rules.
    """
    dt, vx_min, max_slip = float(dt), float(vx_min), float(max_slip)
    if not dt > 0.0:
        raise ValueError(f"dt must be > 0, got {dt!r}")
    car = rc.car_array(params)

    def observe(x_prev, u_prev, x):
        kernels = compiled.twin("race_car")
        if kernels is not None and is_float_vector(x_prev, 6) and is_float_vector(x, 6) and is_float_vector(u_prev, 2):
            ok, s_f, s_r, F_f, F_r = kernels.tire_observation(x_prev, x, u_prev, dt, vx_min, max_slip, car)
            return (np.array([[s_f], [s_r]]), np.array([F_f, F_r])) if ok else None
        x_prev = np.asarray(x_prev, dtype=float).reshape(6)
        x = np.asarray(x, dtype=float).reshape(6)
        u = np.asarray(u_prev, dtype=float).reshape(2)
        if not (np.isfinite(x_prev).all() and np.isfinite(x).all() and np.isfinite(u).all()):
            return None
        if x_prev[3] < vx_min or x[3] < vx_min:
            return None
        with np.errstate(all="ignore"):
            F_f, F_r = rc.lateral_forces_from_states(x_prev, x, u, dt, params)
            s_f, s_r = rc.slip_angles(0.5 * (x_prev + x), u, params, vx_min=None)
        z = np.array([[s_f], [s_r]], dtype=float)
        y = np.array([F_f, F_r], dtype=float)
        if not (np.isfinite(z).all() and np.isfinite(y).all()):
            return None
        if np.max(np.abs(z)) > max_slip:
            return None
        return z, y

    return observe


class TireForceEstimator(BlrEstimator):
    """:class:`BlrEstimator` of the front/rear tire forces: inputs ``state`` (6), ``control`` (2).

    ``model`` has D = 2 outputs (0: front, 1: rear) over a 1-D slip basis.  ``offset`` defaults to
    ``period / 3``: after the plant's step at k·period (offset 0) and before a controller at
    2·period/3, so the ``control`` input read is the one the plant held over the step.
    ``sequential=(eta, sigma_w)`` selects the paper's sequential mean update, ``change_test`` the
    reset on a failed innovation test (see BlrEstimator).
    """

    def __init__(self, model: FeatureModel, params: CarParams = PAPER_PARAMS,
                 period: float = TIRE_DT, offset: float | None = None, forgetting: float = 1.0,
                 *, vx_min: float = 0.3, max_slip: float = 0.6, sequential=None, change_test=None):
        if model.output_dim != 2:
            raise ValueError(f"the tire model needs 2 outputs (front, rear), got {model.output_dim}")
        if model.features.input_dim != 1:
            raise ValueError(f"the tire basis takes the slip angle (input_dim 1), got "
                             f"{model.features.input_dim}")
        self.params = params
        super().__init__(model, tire_observation(params, period, vx_min, max_slip), nx=6, nu=2,
                         period=period, offset=period / 3.0 if offset is None else offset,
                         forgetting=forgetting, sequential=sequential, change_test=change_test)
