"""The race-car plant as a discrete Drake LeafSystem (paper §4.2).

A thin wrapper around :mod:`metampc_drake.models.race_car` (dynamic bicycle, RK4) and
:mod:`metampc_drake.models.tires` (Pacejka tires, grip schedule); the track is used only to
measure the progress that selects the grip factor.

Discrete state (period ``time_step``, default 1/120 s)
------------------------------------------------------
* group ``state_index`` (6): ``x = [X, Y, psi, v_x, v_y, omega]``;
* group ``progress_index`` (2): ``[s, s_cum]``: ``s`` in ``[0, L)`` is the centre-line arc
  length of the orthogonal projection of ``(X, Y)``; ``s_cum`` is the cumulative progress,
  ``s_cum ≡ s (mod L)``, which keeps increasing across the start/finish line (laps
  completed = ``floor(s_cum / L)``; it decreases when the car drives backwards).

One update ``k → k+1``, input ``u_k = [T, delta]`` held (zero-order hold):

1. grip factor ``g_k = grip.factor_at(s_k, L)`` at the CURRENT progress, tires with ``D``
   scaled by ``g_k`` (front and rear), held over the step;
2. ``x_{k+1} = rk4_step(x_k, u_k, time_step, tires_k, params, n_substeps)``;
3. process noise ``x_{k+1}[3:6] += noise_std * w_k`` (``w_k`` = the ``process_noise``
   input, a unit-normal sample; unconnected means ``w_k = 0``);
4. ``s_{k+1} = track.project(X_{k+1}, Y_{k+1}, s_guess=s_k)`` (a local search within
   ``±projection_window`` m of ``s_k``), ``s_cum += `` the wrapped difference
   ``s_{k+1} − s_k`` in ``[−L/2, L/2)``.

The progress group must describe the pose in the state group.  The constructor's default
does; after writing a pose into a context directly, call :meth:`RaceCarPlant.set_state`
(which projects globally) instead of setting the state vector alone.

Ports
-----
Inputs: ``u`` (2: ``[T, delta]``), ``process_noise`` (3: unit normal, for
``[v_x, v_y, omega]``; feed it from Drake's ``RandomSource``).
Outputs: ``state`` (6), ``progress`` (2: ``[s, s_cum]``), ``tire`` (5:
``[s_f, s_r, F_f, F_r, grip_factor]``, the slip angles of the current state and input and
the true Pacejka forces with the grip factor at the current progress; for logging and
analysis only, it depends on ``u`` directly).

Numeric parameters (the task is a context parameter)
----------------------------------------------------
* ``tire_index`` (6): ``[B_f, C_f, D_f, B_r, C_r, D_r]`` (:meth:`set_tires`);
* ``grip_index`` (3): ``[factor, start, end]`` of the :class:`GripSchedule` (lap fractions;
  :meth:`set_grip`);
* ``noise_std_index`` (3): per-step standard deviations ``[σ_vx, σ_vy, σ_ω]``
  (:meth:`set_noise_std`).

Process noise level
-------------------
The paper does not state the process noise of its (ROS) race-car simulation.  The default
here is, per step of 1/120 s, ``σ = [0.005 m/s, 0.005 m/s, 0.05 rad/s]``
(:data:`NOISE_STD_120HZ`): in the lateral forces the learner infers from one-step differences
it is about 6 % of the base tire's peak force, visible but small against the differences
between the tasks (the reasoning is in docs/race_car.md, "Process noise").  For another
``time_step`` the default is scaled by ``sqrt(time_step · 120)`` (same diffusion); an
explicit ``noise_std`` is used per step as given.

Low speed
---------
The model needs ``v_x > 0`` (see :mod:`metampc_drake.models.race_car`); the default initial
state is therefore at rest "almost": ``v_x = VX_MIN = 0.05 m/s``.  The plant does not clamp
``v_x``; note that the drivetrain's rolling friction ``Cr0`` has no ``sign(v_x)``, so a
command ``T < Cr0/Cm1`` (0.147 for the paper's car) decelerates the car through zero into
reverse.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem, NumericParameterIndex

from .. import compiled
from ..models import race_car as rc
from ..models.race_car import PAPER_PARAMS, VX_MIN, CarParams
from ..models.tires import GripSchedule, PacejkaTire, TirePair, base_tire_pair
from ..models.track import Track

__all__ = ["RaceCarPlant", "GripScaledWeights", "TIME_STEP", "N_SUBSTEPS", "NOISE_STD_120HZ", "TIRE_OUTPUT_NAMES"]

#: Default plant period (s): 120 Hz.
TIME_STEP = 1.0 / 120.0
#: Default number of RK4 sub-steps per plant step.
N_SUBSTEPS = 4
#: Default process-noise standard deviations ``[σ_vx (m/s), σ_vy (m/s), σ_ω (rad/s)]`` per
#: 1/120 s step (module docstring).
NOISE_STD_120HZ = (0.005, 0.005, 0.05)
#: Entries of the ``tire`` output port.
TIRE_OUTPUT_NAMES = ("s_f", "s_r", "F_f", "F_r", "grip_factor")
#: Default half-width (m of arc length) of the local projection search around the last s.
PROJECTION_WINDOW = 0.5


def _tire_vector(tires: TirePair) -> np.ndarray:
    f, r = tires.front, tires.rear
    return np.array([f.B, f.C, f.D, r.B, r.C, r.D], dtype=float)


def _grip_vector(grip: GripSchedule) -> np.ndarray:
    return np.array([grip.factor, grip.start, grip.end], dtype=float)


class RaceCarPlant(LeafSystem):
    """Dynamic-bicycle race car on a track, stepped at ``time_step`` by RK4 (module docstring).

    Args:
        track: the :class:`~metampc_drake.models.track.Track` (default ``Track.paper()``);
            used for the progress (grip schedule, lap counting) and the default start.
        params: chassis and drivetrain :class:`CarParams` (fixed for the system).
        tires: default true :class:`TirePair` (numeric parameter; default the base tire
            pair of ``params``).
        grip: default :class:`GripSchedule` (numeric parameter; default
            ``GripSchedule.none()``, use ``GripSchedule.paper()`` for the paper's grip drop).
        time_step, offset: period and offset of the periodic discrete update (s).
        n_substeps: RK4 sub-steps per period.
        x0: default initial state (6); default: on the centre line at ``s = 0``, heading
            along the track, ``v_x = VX_MIN``, everything else zero.
        noise_std: per-step process-noise standard deviations for ``[v_x, v_y, omega]``
            (default :data:`NOISE_STD_120HZ` scaled by ``sqrt(time_step * 120)``).
        projection_window: half-width (m) of the local projection search.
    """

    def __init__(self, track: Track | None = None, params: CarParams = PAPER_PARAMS,
                 tires: TirePair | None = None, grip: GripSchedule | None = None,
                 time_step: float = TIME_STEP, offset: float = 0.0,
                 n_substeps: int = N_SUBSTEPS, x0=None, noise_std=None,
                 projection_window: float = PROJECTION_WINDOW):
        super().__init__()
        if int(n_substeps) < 1:
            raise ValueError("n_substeps must be >= 1")
        if not time_step > 0.0:
            raise ValueError("time_step must be > 0")
        self.track = Track.paper() if track is None else track
        self.params = params
        self.time_step = float(time_step)
        self.n_substeps = int(n_substeps)
        self.projection_window = float(projection_window)
        self.lap_length = float(self.track.length)
        self._tire_memo = None  #: (parameter values, tires, grip schedule, {factor: scaled tires})
        tires = base_tire_pair(params) if tires is None else tires
        grip = GripSchedule.none() if grip is None else grip
        if noise_std is None:
            noise_std = np.asarray(NOISE_STD_120HZ) * np.sqrt(self.time_step * 120.0)
        noise_std = np.asarray(noise_std, dtype=float).reshape(-1)
        if noise_std.shape != (3,) or (noise_std < 0.0).any():
            raise ValueError("noise_std must be 3 non-negative numbers [σ_vx, σ_vy, σ_ω]")

        if x0 is None:
            p = self.track.position(0.0)
            x0 = [p[0], p[1], float(self.track.heading(0.0)), VX_MIN, 0.0, 0.0]
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (6,):
            raise ValueError("x0 must have 6 entries [X, Y, psi, v_x, v_y, omega]")
        s0 = self._project_global(x0)
        self.x0 = x0.copy()

        self.tire_index = self.DeclareNumericParameter(BasicVector(_tire_vector(tires)))
        self.grip_index = self.DeclareNumericParameter(BasicVector(_grip_vector(grip)))
        self.noise_std_index = self.DeclareNumericParameter(BasicVector(noise_std))

        self.u_port = self.DeclareVectorInputPort("u", 2)
        self.noise_port = self.DeclareVectorInputPort("process_noise", 3)

        self.state_index = self.DeclareDiscreteState(BasicVector(x0))
        self.progress_index = self.DeclareDiscreteState(BasicVector([s0, s0]))
        self.DeclareStateOutputPort("state", self.state_index)
        # the tire output reads the state, the tire and grip parameters and u (not the noise)
        self.DeclareVectorOutputPort(
            "tire", len(TIRE_OUTPUT_NAMES), self._calc_tire,
            prerequisites_of_calc={
                self.discrete_state_ticket(self.state_index),
                self.discrete_state_ticket(self.progress_index),
                self.numeric_parameter_ticket(NumericParameterIndex(self.tire_index)),
                self.numeric_parameter_ticket(NumericParameterIndex(self.grip_index)),
                self.input_port_ticket(self.u_port.get_index())})
        self.DeclareStateOutputPort("progress", self.progress_index)
        self.DeclarePeriodicDiscreteUpdateEvent(self.time_step, offset, self._update)

    # ------------------------------------------------------------------ parameters
    def set_tires(self, context, tires: TirePair):
        """Set the true tire pair (the task) in ``context``."""
        context.get_mutable_numeric_parameter(self.tire_index).SetFromVector(
            _tire_vector(tires))

    def get_tires(self, context) -> TirePair:
        """The true (unscaled) tire pair in ``context``."""
        Bf, Cf, Df, Br, Cr, Dr = context.get_numeric_parameter(self.tire_index).get_value()
        return TirePair(PacejkaTire(float(Bf), float(Cf), float(Df)),
                        PacejkaTire(float(Br), float(Cr), float(Dr)))

    def set_grip(self, context, grip: GripSchedule):
        """Set the grip schedule in ``context``."""
        context.get_mutable_numeric_parameter(self.grip_index).SetFromVector(
            _grip_vector(grip))

    def get_grip(self, context) -> GripSchedule:
        factor, start, end = context.get_numeric_parameter(self.grip_index).get_value()
        return GripSchedule(float(factor), float(start), float(end))

    def set_noise_std(self, context, noise_std):
        """Set the per-step process-noise standard deviations ``[σ_vx, σ_vy, σ_ω]``."""
        noise_std = np.asarray(noise_std, dtype=float).reshape(3)
        if (noise_std < 0.0).any():
            raise ValueError("noise_std must be non-negative")
        context.get_mutable_numeric_parameter(self.noise_std_index).SetFromVector(noise_std)

    def get_noise_std(self, context) -> np.ndarray:
        return context.get_numeric_parameter(self.noise_std_index).CopyToVector()

    # ------------------------------------------------------------------ state
    def set_state(self, context, x, laps: int = 0):
        """Write the car state ``x`` (6) into ``context`` and the matching progress.

        ``s`` is the global projection of ``(X, Y)``; ``s_cum = s + laps * L``.
        """
        x = np.asarray(x, dtype=float).reshape(6)
        s = self._project_global(x)
        context.SetDiscreteState(self.state_index, x)
        context.SetDiscreteState(self.progress_index,
                                 np.array([s, s + int(laps) * self.lap_length]))

    def get_state(self, context) -> np.ndarray:
        return context.get_discrete_state(self.state_index).CopyToVector()

    def get_progress(self, context) -> np.ndarray:
        """``[s, s_cum]`` in ``context``."""
        return context.get_discrete_state(self.progress_index).CopyToVector()

    def pose_on_track(self, s: float, v_x: float = VX_MIN, e_contour: float = 0.0) -> np.ndarray:
        """A state at arc length ``s``, ``e_contour`` m left of the centre line, heading along
        the track, driving at ``v_x`` (``v_y = omega = 0``)."""
        p = self.track.position(s)
        n = self.track.normal(s)
        return np.array([p[0] + e_contour * n[0], p[1] + e_contour * n[1],
                         float(self.track.heading(s)), float(v_x), 0.0, 0.0])

    # ------------------------------------------------------------------ internals
    def _project_global(self, x) -> float:
        s, _, _ = self.track.project(float(x[0]), float(x[1]))
        s = float(s)
        # a point on the start line may project to L minus round-off: call that s = 0
        return 0.0 if self.lap_length - s < 1e-9 * self.lap_length else s

    def _current_tires(self, context):
        """``(tires scaled by the grip factor at the current progress, grip factor)``; the tire
        pairs of a parameter set are built once (a memo keyed by the parameters' values)."""
        s = context.get_discrete_state(self.progress_index).get_value()[0]
        key = (context.get_numeric_parameter(self.tire_index).get_value().tobytes(),
               context.get_numeric_parameter(self.grip_index).get_value().tobytes())
        if self._tire_memo is None or self._tire_memo[0] != key:
            self._tire_memo = (key, self.get_tires(context), self.get_grip(context), {})
        _, tires, grip, scaled = self._tire_memo
        factor = 1.0 if grip.factor == 1.0 else float(grip.factor_at(s, self.lap_length))  # no change: 1 anywhere
        if factor not in scaled:
            pair = tires.scaled(factor)
            scaled[factor] = (pair, rc.pacejka_arrays(pair, self.params))
        pair, arrays = scaled[factor]
        kernels = compiled.twin("race_car") if arrays is not None else None  # the backend now
        return pair, factor, None if kernels is None else (kernels, *arrays)

    def _calc_tire(self, context, output):
        x = context.get_discrete_state(self.state_index).get_value()
        u = self.u_port.Eval(context)
        tires, factor, packed = self._current_tires(context)
        if packed is not None and rc.compiled_inputs(x, u):  # rc.slips_and_forces' compiled path, packed once
            kernels, tire, car = packed
            s_f, s_r, F_f, F_r = kernels.slips_and_forces(x, float(u[1]), tire, car, float(VX_MIN))
        else:
            s_f, s_r, F_f, F_r = rc.slips_and_forces(x, u, tires, self.params)
        output.SetFromVector([s_f, s_r, F_f, F_r, factor])

    def _update(self, context, discrete_state):
        x = context.get_discrete_state(self.state_index).get_value()
        s_prev, s_cum = context.get_discrete_state(self.progress_index).get_value()
        u = self.u_port.Eval(context)
        tires, _, packed = self._current_tires(context)
        if packed is not None and rc.compiled_inputs(x, u):  # rc.rk4_step's compiled path, packed once
            kernels, tire, car = packed
            x_next = kernels.rk4_step(x, float(u[0]), float(u[1]), tire, car, self.time_step, self.n_substeps,
                                      float(VX_MIN))
        else:
            x_next = rc.rk4_step(x, u, self.time_step, tires, self.params, self.n_substeps)
        if self.noise_port.HasValue(context):
            sigma = context.get_numeric_parameter(self.noise_std_index).get_value()
            x_next[3:6] += sigma * self.noise_port.Eval(context)
        s_next, _, _ = self.track.project(x_next[0], x_next[1], s_guess=s_prev,
                                          window=self.projection_window)
        s_next = float(s_next)
        L = self.lap_length
        ds = (s_next - s_prev + 0.5 * L) % L - 0.5 * L
        discrete_state.get_mutable_vector(self.state_index).SetFromVector(x_next)
        discrete_state.get_mutable_vector(self.progress_index).SetFromVector(
            [s_next, s_cum + ds])


class GripScaledWeights(LeafSystem):
    """Tire weights of a controller that knows the grip schedule: ``α(s) = g(s) α₀``.

    For Pacejka features (``α = [D_f, D_r]``) this is the exact tire model of the plant at its
    current progress ``s`` (input ``progress`` = the plant's ``[s, s_cum]``), i.e. the paper's
    "ground truth MPCC which has perfect knowledge of the changing grip".  Output ``alpha``.
    """

    def __init__(self, alpha0, grip: GripSchedule, lap_length: float):
        super().__init__()
        self.alpha0 = np.asarray(alpha0, dtype=float).ravel().copy()
        self.grip, self.lap_length = grip, float(lap_length)
        self.DeclareVectorInputPort("progress", 2)
        self.DeclareVectorOutputPort("alpha", self.alpha0.size, self._calc_alpha)

    def _calc_alpha(self, context, output):
        s = self.get_input_port(0).Eval(context)[0]
        output.SetFromVector(self.grip.factor_at(float(s), self.lap_length) * self.alpha0)
