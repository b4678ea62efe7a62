"""A user's Drake system run as a sampled plant: x_{k+1} = Φ(x_k, u_k) + σ ⊙ w_k every period.

The controller's model and the plant must discretize the same way for the perfect-model MPC to
be perfect.  So the user's system is not integrated by the diagram's error-controlled integrator
(whose steps depend on the other systems' events) but advanced here one period at a time with the
input held: a continuous system by classic Runge–Kutta 4 on its own ``EvalTimeDerivatives``
(``substeps`` steps per period, the scheme of
:class:`~metampc_drake.control.learned.dynamics.NominalDynamics`; Drake's integrators offer RK2,
RK3 and RK5, no RK4), a discrete system by its own periodic update (its ``Simulator``).  Process noise σ ⊙ w (w a unit-normal sample from the ``process_noise`` port,
σ = ``noise_std``) is added after the step.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.analysis import InitializeParams, Simulator
from pydrake.systems.framework import BasicVector, LeafSystem

from ..control.learned.dynamics import input_port_of

__all__ = ["SampledPlant"]


class SampledPlant(LeafSystem):
    """Input ports ``u`` (nu) and ``process_noise`` (nx; unconnected: no noise); output ``state`` (nx).

    ``system``: the user's Drake system (continuous, or discrete with one periodic update of
    ``period``); ``context``: a context of it whose parameters are the task's (default: its
    defaults); ``input_port``: the port the controller drives (index or name; default the
    MultibodyPlant's actuation port or the only vector input port); ``x0``: the initial state.
    """

    def __init__(self, system, period: float, *, context=None, input_port=None, substeps: int = 1,
                 noise_std=None, x0=None, offset: float = 0.0):
        super().__init__()
        self.system, self.period, self.substeps = system, float(period), int(substeps)
        if not (np.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period must be positive, got {period!r}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be ≥ 1, got {substeps!r}")
        self._simulator = Simulator(system)
        self._context = self._simulator.get_mutable_context()
        if context is not None:
            self._context.SetTimeStateAndParametersFrom(context)
        self._port = input_port_of(system, input_port)
        self.nu = self._port.size()
        self.continuous = self._context.num_continuous_states() > 0
        if self.continuous and self._context.num_discrete_state_groups() > 0:
            raise ValueError("the plant needs one kind of state (continuous, or one discrete group)")
        if self.continuous:
            self.nx = self._context.num_continuous_states()
        else:
            if self._context.num_discrete_state_groups() != 1:
                raise ValueError("a discrete plant needs exactly one discrete state group")
            attribute = system.GetUniquePeriodicDiscreteUpdateAttribute()
            if attribute is None or not np.isclose(attribute.period_sec(), self.period, rtol=1e-12, atol=0.0):
                raise ValueError(f"the discrete plant must update every period = {self.period:g} s")
            self.nx = self._context.get_discrete_state(0).size()
        self._quiet = InitializeParams(suppress_initialization_events=True)
        self._simulator.Initialize()
        self.noise_std = np.zeros(self.nx) if noise_std is None else np.broadcast_to(
            np.asarray(noise_std, dtype=float), (self.nx,)).copy()
        if not (np.isfinite(self.noise_std).all() and (self.noise_std >= 0).all()):
            raise ValueError("noise_std must be finite and non-negative")
        x0 = self._state() if x0 is None else np.asarray(x0, dtype=float).reshape(self.nx)
        self.DeclareVectorInputPort("u", self.nu)
        self.DeclareVectorInputPort("process_noise", self.nx)
        state = self.DeclareDiscreteState(BasicVector(x0))
        self.DeclareStateOutputPort("state", state)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, offset, self._update)

    def _state(self) -> np.ndarray:
        if self.continuous:
            return self._context.get_continuous_state_vector().CopyToVector()
        return self._context.get_discrete_state(0).CopyToVector()

    def derivatives(self, x, u) -> np.ndarray:
        """ẋ = f(x, u) of a continuous system, by its own ``EvalTimeDerivatives``."""
        ctx = self._context
        ctx.SetContinuousState(x)
        self._port.FixValue(ctx, u)
        return self.system.EvalTimeDerivatives(ctx).CopyToVector()

    def transition(self, x, u) -> np.ndarray:
        """Φ(x, u): the system advanced by one period from x with u held (no noise).  The system is
        taken as time-invariant: every period starts at t = 0."""
        x, u = np.array(x, dtype=float), np.asarray(u, dtype=float)
        ctx = self._context
        ctx.SetTime(0.0)
        if self.continuous:
            h = self.period / self.substeps
            for _ in range(self.substeps):
                k1 = self.derivatives(x, u)
                k2 = self.derivatives(x + 0.5 * h * k1, u)
                k3 = self.derivatives(x + 0.5 * h * k2, u)
                k4 = self.derivatives(x + h * k3, u)
                x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            return x
        ctx.SetDiscreteState(0, x)
        self._port.FixValue(ctx, u)
        self._simulator.Initialize(self._quiet)
        self._simulator.AdvanceTo(self.period)
        return self._state()

    def _update(self, context, discrete_state):
        x = context.get_discrete_state_vector().get_value()
        u = self.get_input_port(0).Eval(context)
        noise = self.get_input_port(1)
        x_next = self.transition(x, u)
        if noise.HasValue(context):
            x_next = x_next + self.noise_std * noise.Eval(context)
        discrete_state.get_mutable_vector().SetFromVector(x_next)

    def set_state(self, context, x) -> None:
        """Set the plant's state in its (sub)context of a diagram."""
        context.get_mutable_discrete_state_vector().SetFromVector(np.asarray(x, dtype=float).reshape(self.nx))
