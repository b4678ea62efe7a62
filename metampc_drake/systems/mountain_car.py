"""The mountain-car plant as a discrete Drake LeafSystem (paper §4.1)."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from ..models import mountain_car as mc


class MountainCarPlant(LeafSystem):
    """x = [p, v], updated every Ts by ``models.mountain_car.step`` with the true slope residual.

    Input ports: ``u`` (1), ``process_noise`` (1, a unit-normal sample scaled by σ_w here; leave it
    unconnected for a noise-free plant).  Output port: ``state`` (2).
    Numeric parameter ``[θ1, θ2, σ_w]`` (index ``theta_index``): the task is a context parameter.
    """

    def __init__(self, theta1: float = 0.5, time_step: float = mc.TS, offset: float = 0.0,
                 x0=(mc.P0, mc.V0)):
        super().__init__()
        self.time_step = float(time_step)
        self.theta_index = self.DeclareNumericParameter(BasicVector([theta1, mc.THETA2, mc.NOISE_STD]))
        self.DeclareVectorInputPort("u", 1)
        self.DeclareVectorInputPort("process_noise", 1)
        state = self.DeclareDiscreteState(BasicVector(np.asarray(x0, dtype=float)))
        self.DeclareStateOutputPort("state", state)
        self.DeclarePeriodicDiscreteUpdateEvent(self.time_step, offset, self._update)

    def set_theta1(self, context, theta1: float):
        params = context.get_mutable_numeric_parameter(self.theta_index)
        params.SetAtIndex(0, float(theta1))

    def _update(self, context, discrete_state):
        theta1, theta2, sigma_w = context.get_numeric_parameter(self.theta_index).get_value()
        x = context.get_discrete_state_vector().get_value()
        u = self.get_input_port(0).Eval(context)[0]
        noise_port = self.get_input_port(1)
        w = sigma_w * noise_port.Eval(context)[0] if noise_port.HasValue(context) else 0.0
        residual = mc.true_residual(x[0], theta1, self.time_step)
        x_next = mc.step(x, u, residual, w=w, Ts=self.time_step, theta2=theta2)
        discrete_state.get_mutable_vector().SetFromVector(x_next)
