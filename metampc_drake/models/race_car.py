"""Dynamic bicycle model of the 1:43 miniature race car (paper §4.2; see docs/race_car.md).

Plain numpy; no Drake systems.  Every function here evaluates on

* float numpy arrays (optionally batched: state of shape ``(6, N)``, input ``(2, N)``),
* object arrays of ``pydrake.autodiffutils.AutoDiffXd``,
* object arrays of ``pydrake.symbolic.Expression``,

because only element-dispatching numpy operations are used (``np.sin``, ``np.cos``,
``np.arctan2`` and arithmetic), plus an element-wise ``max`` that calls the element's own
``.max`` method for AutoDiffXd/Expression.  Checked against pydrake 1.51: ``np.sin``,
``np.cos``, ``np.arctan``, ``np.arctan2`` all work on object arrays of both types, but
``np.arctan2(float, object)`` fails (numpy calls ``float.arctan2``) and ``np.maximum`` /
``np.fmax`` fail on Expression (they need ``bool(Formula)``).  :func:`_atan2` and
:func:`_clamp_below` work around both.  Also, with numpy 2.4 every ufunc on an object array
of pydrake symbolic elements emits a spurious "RuntimeWarning: invalid value encountered"
(the results are correct); the public functions silence ``invalid`` with ``np.errstate``
while they evaluate on object inputs only (:func:`quiet_on_objects`).  pydrake is not
imported here.

Conventions
-----------
State ``x = [X, Y, psi, v_x, v_y, omega]``: position of the centre of mass in the world frame
(m), yaw (rad, counter-clockwise positive), body-frame longitudinal and lateral velocity
(m/s, ``v_y`` positive to the car's left), yaw rate (rad/s, counter-clockwise positive).
Input ``u = [T, delta]``: drivetrain command (PWM duty, dimensionless, in [-0.1, 1] on the
real car) and steering angle (rad, positive = steer left).

Slip angles (Liniger's convention)::

    s_f = delta - atan2(v_y + omega * l_f, v_x)
    s_r =       - atan2(v_y - omega * l_r, v_x)

A positive slip gives a positive lateral tire force, i.e. a force towards the car's left
(body +y).  So a left steer (``delta > 0``) of a car driving straight produces ``s_f > 0``,
``F_f > 0`` and a counter-clockwise yaw acceleration.

Low speed
---------
The slip angles, and hence the model, are meaningful only for ``v_x > 0`` (the drivetrain
friction ``-C_r0`` also has no ``sign(v_x)``).  To keep evaluation finite at or below zero
speed, the ``v_x`` inside the slip angles is clamped from below at ``vx_min`` (default
:data:`VX_MIN` = 0.05 m/s; ``vx_min=None`` disables the clamp, then ``v_x > 0`` is the
caller's responsibility, e.g. an MPCC constraint ``v_x >= vx_min``).  The clamp only
changes the slip angles (the kinematic and Coriolis terms use the true ``v_x``).  It is a
hard ``max`` (AutoDiffXd: zero derivative below the threshold; Expression: a ``max(...)``
node, differentiable piecewise by Drake).  Normal racing speeds are 0.5 - 3.5 m/s, so the
clamp is inactive there.
"""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass, replace
from typing import Callable, Tuple

import numpy as np

from .. import compiled

__all__ = [
    "CarParams",
    "PAPER_PARAMS",
    "ORCA_PARAMS",
    "VX_MIN",
    "STATE_NAMES",
    "INPUT_NAMES",
    "drivetrain_force",
    "slip_angles",
    "slip_angle_jacobians",
    "SLIP_JACOBIAN_SUPPORT",
    "tire_forces",
    "bicycle_dynamics",
    "continuous_dynamics",
    "rk4_step",
    "compiled_pacejka",
    "pacejka_arrays",
    "compiled_inputs",
    "lateral_forces_from_derivatives",
    "lateral_forces_from_states",
    "quiet_on_objects",
]

#: Minimum longitudinal speed used inside the slip angles (m/s), see module docstring.
VX_MIN = 0.05

STATE_NAMES = ("X", "Y", "psi", "v_x", "v_y", "omega")
INPUT_NAMES = ("T", "delta")

TireFn = Callable[[object], object]


@dataclass(frozen=True)
class CarParams:
    """Chassis and drivetrain parameters.

    The drivetrain is the general form covering both sources::

        F_x = (Cm1 - Cm2 * v_x) * T - Cr0 - Cr2 * v_x**2

    The paper's ``F_x = C_m T - C_r - C_d v_x^2`` is ``Cm1 = C_m, Cm2 = 0, Cr0 = C_r,
    Cr2 = C_d``.  Tires are not part of this set (see :mod:`metampc_drake.models.tires`).
    """

    m: float = 0.041  # mass (kg)
    Iz: float = 2.78e-5  # yaw inertia (kg m^2)
    lf: float = 0.029  # CoM to front axle (m)
    lr: float = 0.033  # CoM to rear axle (m)
    Cm1: float = 0.2443  # drivetrain gain (N per unit command)
    Cm2: float = 0.0  # speed-dependent drivetrain loss (N s / m per unit command)
    Cr0: float = 0.0358  # rolling friction (N)
    Cr2: float = 0.0019  # aerodynamic drag (N s^2 / m^2)
    name: str = "paper"

    @classmethod
    def paper(cls) -> "CarParams":
        """The paper's parameter table (default)."""
        return cls()

    @classmethod
    def orca(cls) -> "CarParams":
        """Liniger's ORCA set (alexliniger/MPCC ``C++/Params/model.json``).

        Its tires (Bf = 2.579, Cf = 1.2, Df = 0.192, Br = 3.3852, Cr = 1.2691, Dr = 0.1737)
        are :meth:`metampc_drake.models.tires.TirePair.orca`.
        """
        return cls(Cm1=0.287, Cm2=0.0545, Cr0=0.0518, Cr2=0.00035, name="orca")

    @property
    def wheelbase(self) -> float:
        return self.lf + self.lr

    def replace(self, **changes) -> "CarParams":
        return replace(self, **changes)


PAPER_PARAMS = CarParams.paper()
ORCA_PARAMS = CarParams.orca()


# --------------------------------------------------------------------------- helpers
def _is_real_scalar(a) -> bool:
    return isinstance(a, numbers.Real)


def _has_objects(a) -> bool:
    """True for AutoDiffXd / Expression / Variable scalars or containers holding them."""
    if isinstance(a, np.ndarray):
        return a.dtype == object
    if isinstance(a, (list, tuple)):
        return any(_has_objects(e) for e in a)
    if isinstance(a, numbers.Real):
        return False
    return hasattr(a, "sin") and hasattr(a, "arctan2")


#: argument types that never hold Drake scalars (parameter dataclasses, tires, numpy scalars),
#: learned by :func:`quiet_on_objects` on first sight so that the generic check runs once per type
_PLAIN_TYPES: set = set()


def quiet_on_objects(func):
    """Decorator: evaluate under ``np.errstate(invalid="ignore")`` when any positional
    argument holds Drake scalar objects (spurious numpy FP warnings, see module doc)."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        for a in args:
            kind = type(a)
            if kind is float or kind in _PLAIN_TYPES or (kind is np.ndarray and a.dtype != object):
                continue  # the common numeric case, without the generic checks
            if _has_objects(a):
                with np.errstate(invalid="ignore"):
                    return func(*args, **kwargs)
            if kind not in (list, tuple, np.ndarray) and not hasattr(kind, "sin"):
                _PLAIN_TYPES.add(kind)  # e.g. the method's self, CarParams, TirePair
        return func(*args, **kwargs)

    return wrapper


def _clamp_below(v, lo):
    """Element-wise ``max(v, lo)`` for float, AutoDiffXd and Expression elements.

    Uses the element's own ``.max`` (``+ 0.0`` first turns a symbolic Variable, whose
    ``max`` only takes Variables, into an Expression).
    """
    if isinstance(v, np.ndarray) and v.dtype != object:
        return np.maximum(v, lo)
    if _is_real_scalar(v):
        return max(float(v), lo)
    if isinstance(v, np.ndarray):  # object array
        out = np.empty(v.shape, dtype=object)
        for idx, a in np.ndenumerate(v):
            out[idx] = max(float(a), lo) if _is_real_scalar(a) else (a + 0.0).max(lo)
        return out
    return (v + 0.0).max(lo)  # AutoDiffXd / Expression / Variable scalar


def _is_object(a) -> bool:
    if isinstance(a, np.ndarray):
        return a.dtype == object
    return not _is_real_scalar(a)


def _atan2(y, x):
    """``np.arctan2`` that also works when ``y`` is float and ``x`` is AutoDiff/Expression."""
    if _is_object(x) and not _is_object(y):
        y = y + 0.0 * x  # promote y to the element type of x (value unchanged)
    return np.arctan2(y, x)


def _as_array(a):
    """asarray that keeps object arrays (AutoDiffXd / Expression) as objects.

    Object arrays get ``+ 0.0`` so that symbolic Variables become Expressions (values and
    AutoDiffXd derivatives unchanged); the outputs are then Expressions throughout.
    """
    a = np.asarray(a)
    if a.dtype.kind in "iub":
        a = a.astype(float)
    elif a.dtype == object:
        a = a + 0.0
    return a


def _split_tires(tires) -> Tuple[TireFn, TireFn]:
    """Accept a TirePair (anything with .front/.rear) or a ``(front, rear)`` tuple."""
    if hasattr(tires, "front") and hasattr(tires, "rear"):
        return tires.front, tires.rear
    front, rear = tires
    return front, rear


def _stack(rows):
    return np.stack(np.broadcast_arrays(*rows))


# --------------------------------------------------------------------------- model
@quiet_on_objects
def drivetrain_force(vx, T, params: CarParams = PAPER_PARAMS):
    """Longitudinal force ``F_x = (Cm1 - Cm2 v_x) T - Cr0 - Cr2 v_x^2`` (N); valid for v_x > 0."""
    return (params.Cm1 - params.Cm2 * vx) * T - params.Cr0 - params.Cr2 * vx * vx


@quiet_on_objects
def slip_angles(x, u, params: CarParams = PAPER_PARAMS, vx_min: float | None = VX_MIN):
    """Front and rear slip angles ``(s_f, s_r)`` (rad), convention in the module docstring."""
    x = _as_array(x)
    u = _as_array(u)
    vx, vy, omega = x[3], x[4], x[5]
    delta = u[1]
    vxs = vx if vx_min is None else _clamp_below(vx, vx_min)
    s_f = delta - _atan2(vy + omega * params.lf, vxs)
    s_r = -_atan2(vy - omega * params.lr, vxs)
    return s_f, s_r


def slips_and_forces(x, u, tires, params: CarParams = PAPER_PARAMS, vx_min: float | None = VX_MIN):
    """``(s_f, s_r, F_f, F_r)``: :func:`slip_angles` and the tire forces there (the plant's ``tire``
    output). Finite float states with Pacejka tires take the compiled twin where numba is
    installed (``compiled.race_car.slips_and_forces``: the same floats)."""
    front, rear = _split_tires(tires)
    packed = compiled_pacejka(tires, params) if compiled_inputs(x, u) else None
    if packed is not None:
        kernels, tire, car = packed
        return kernels.slips_and_forces(x, float(u[1]), tire, car, math.nan if vx_min is None else float(vx_min))
    s_f, s_r = slip_angles(x, u, params, vx_min)
    return s_f, s_r, front(s_f), rear(s_r)


#: the columns of ``∂s_f/∂[x, u]`` and ``∂s_r/∂[x, u]`` that are not identically zero (the slip
#: angles depend on v_x, v_y, ω and, at the front, δ only): the rest are structural zeros the RTI
#: QP's stage form drops
SLIP_JACOBIAN_SUPPORT = ((3, 4, 5, 7), (3, 4, 5))


def slip_angle_jacobians(x, u, params: CarParams = PAPER_PARAMS, vx_min: float | None = VX_MIN):
    """Slip angles ``(s_f, s_r)`` (B,) of float ``x`` (6, B), ``u`` (2, B) and their gradients
    ``∂s_f/∂[x, u]``, ``∂s_r/∂[x, u]`` (B, 8): the derivatives :func:`bicycle_dynamics` uses (the
    clamp's derivative is 0 below ``vx_min``), for slip-angle constraints."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    vx, vy, omega = x[3], x[4], x[5]
    if vx_min is None:
        vxs, dvxs = vx, np.ones_like(vx)
    else:
        vxs, dvxs = np.maximum(vx, vx_min), (vx > vx_min).astype(float)
    lf, lr = params.lf, params.lr
    yf, yr = vy + omega * lf, vy - omega * lr
    rf, rr = 1.0 / (yf * yf + vxs * vxs), 1.0 / (yr * yr + vxs * vxs)
    Jf = np.zeros((x.shape[1], 8))
    Jr = np.zeros((x.shape[1], 8))
    Jf[:, 3], Jf[:, 4], Jf[:, 5], Jf[:, 7] = yf * rf * dvxs, -vxs * rf, -lf * vxs * rf, 1.0
    Jr[:, 3], Jr[:, 4], Jr[:, 5] = yr * rr * dvxs, -vxs * rr, lr * vxs * rr
    return u[1] - np.arctan2(yf, vxs), -np.arctan2(yr, vxs), Jf, Jr


@quiet_on_objects
def tire_forces(x, u, tires, params: CarParams = PAPER_PARAMS, vx_min: float | None = VX_MIN):
    """Lateral tire forces ``(F_f, F_r)`` (N) = ``(tire_front(s_f), tire_rear(s_r))``.

    ``tires`` is a :class:`~metampc_drake.models.tires.TirePair` or any ``(front, rear)``
    pair of callables ``slip -> force`` (e.g. learned ``Φ(s)ᵀμ``).
    """
    front, rear = _split_tires(tires)
    s_f, s_r = slip_angles(x, u, params, vx_min)
    return front(s_f), rear(s_r)


@quiet_on_objects
def bicycle_dynamics(x, u, lateral, params: CarParams = PAPER_PARAMS, vx_min: float | None = VX_MIN,
                     jacobian: bool = False):
    """``ẋ = f(x, u)`` of the dynamic bicycle (Liniger, Domahidi, Morari 2015) with the lateral
    tire forces of ``lateral(s_f, s_r) -> (F_f, F_r)``: the one place these equations are written::

        Ẋ = v_x cosψ − v_y sinψ          v̇_x = (F_x − F_f sinδ) / m + v_y ω
        Ẏ = v_x sinψ + v_y cosψ          v̇_y = (F_r + F_f cosδ) / m − v_x ω
        ψ̇ = ω                            ω̇  = (F_f l_f cosδ − F_r l_r) / I_z

    ``x`` has shape ``(6,)`` or ``(6, B)``, ``u`` ``(2,)`` or ``(2, B)``; float, AutoDiffXd or
    Expression elements.  With ``jacobian`` (float ``(6, B)``, ``(2, B)`` only) ``lateral`` returns
    ``(F_f, F_r, dF_f/ds_f, dF_r/ds_r)`` and the result is ``(f, ∂f/∂x (B, 6, 6), ∂f/∂u (B, 6, 2),
    ∂f/∂(F_f, F_r) (B, 6, 2))``; the last is the caller's chain rule to its tire parameters.  The
    slip clamp's derivative is 0 below ``vx_min``.
    """
    x = _as_array(x)
    u = _as_array(u)
    psi, vx, vy, omega = x[2], x[3], x[4], x[5]
    T, delta = u[0], u[1]
    # (the undecorated functions: this function's own decorator has set the error state)
    s_f, s_r = slip_angles.__wrapped__(x, u, params, vx_min)
    forces = lateral(s_f, s_r)
    F_f, F_r = forces[0], forces[1]
    F_x = drivetrain_force.__wrapped__(vx, T, params)
    m, Iz, lf, lr = params.m, params.Iz, params.lf, params.lr
    cpsi, spsi = np.cos(psi), np.sin(psi)
    cd, sd = np.cos(delta), np.sin(delta)
    f = _stack([
        vx * cpsi - vy * spsi,
        vx * spsi + vy * cpsi,
        omega,
        (F_x - F_f * sd) / m + vy * omega,
        (F_r + F_f * cd) / m - vx * omega,
        (F_f * lf * cd - F_r * lr) / Iz,
    ])
    if not jacobian:
        return f
    p = params
    nb = x.shape[1]
    dF_f, dF_r = forces[2], forces[3]
    if vx_min is None:
        vxs, dvxs = vx, np.ones(nb)
    else:
        vxs, dvxs = np.maximum(vx, vx_min), (vx > vx_min).astype(float)
    yf, yr = vy + omega * lf, vy - omega * lr
    rf, rr = 1.0 / (yf * yf + vxs * vxs), 1.0 / (yr * yr + vxs * vxs)
    sf_vx, sf_vy = yf * rf * dvxs, -vxs * rf  # ∂s_f/∂v_x, ∂s_f/∂v_y (∂s_f/∂δ = 1)
    sf_om = lf * sf_vy
    sr_vx, sr_vy = yr * rr * dvxs, -vxs * rr
    sr_om = -lr * sr_vy
    A = np.zeros((nb, 6, 6))
    A[:, 0, 2] = -vx * spsi - vy * cpsi
    A[:, 0, 3] = cpsi
    A[:, 0, 4] = -spsi
    A[:, 1, 2] = vx * cpsi - vy * spsi
    A[:, 1, 3] = spsi
    A[:, 1, 4] = cpsi
    A[:, 2, 5] = 1.0
    g = dF_f * sd / m
    A[:, 3, 3] = (-p.Cm2 * T - 2.0 * p.Cr2 * vx) / m - g * sf_vx
    A[:, 3, 4] = -g * sf_vy + omega
    A[:, 3, 5] = -g * sf_om + vy
    h = dF_f * cd
    A[:, 4, 3] = (dF_r * sr_vx + h * sf_vx) / m - omega
    A[:, 4, 4] = (dF_r * sr_vy + h * sf_vy) / m
    A[:, 4, 5] = (dF_r * sr_om + h * sf_om) / m - vx
    A[:, 5, 3] = (lf * h * sf_vx - lr * dF_r * sr_vx) / Iz
    A[:, 5, 4] = (lf * h * sf_vy - lr * dF_r * sr_vy) / Iz
    A[:, 5, 5] = (lf * h * sf_om - lr * dF_r * sr_om) / Iz
    B = np.zeros((nb, 6, 2))
    B[:, 3, 0] = (p.Cm1 - p.Cm2 * vx) / m
    B[:, 3, 1] = -(dF_f * sd + F_f * cd) / m
    dd = dF_f * cd - F_f * sd
    B[:, 4, 1] = dd / m
    B[:, 5, 1] = lf * dd / Iz
    D = np.zeros((nb, 6, 2))
    D[:, 3, 0] = -sd / m
    D[:, 4, 0] = cd / m
    D[:, 5, 0] = lf * cd / Iz
    D[:, 4, 1] = 1.0 / m
    D[:, 5, 1] = -lr / Iz
    return f, A, B, D


@quiet_on_objects
def continuous_dynamics(x, u, tires, params: CarParams = PAPER_PARAMS,
                        vx_min: float | None = VX_MIN):
    """:func:`bicycle_dynamics` with the lateral forces ``(tire_front(s_f), tire_rear(s_r))``
    (``tires``: a :class:`~metampc_drake.models.tires.TirePair` or a ``(front, rear)`` pair)."""
    front, rear = _split_tires(tires)
    return bicycle_dynamics(x, u, lambda s_f, s_r: (front(s_f), rear(s_r)), params, vx_min)


@quiet_on_objects
def rk4_step(x, u, dt: float, tires, params: CarParams = PAPER_PARAMS, n_substeps: int = 1,
             vx_min: float | None = VX_MIN):
    """Advance ``x`` by ``dt`` with ``n_substeps`` classical RK4 steps, ``u`` held constant.

    The tires are held fixed over the step (a grip schedule that depends on the track
    progress is re-evaluated by the caller each step).
    """
    if n_substeps < 1:
        raise ValueError("n_substeps must be >= 1")
    if is_float_vector(x, 6) and is_float_vector(u, 2):
        packed = compiled_pacejka(tires, params) if compiled_inputs(x, u) else None
        if packed is not None:
            kernels, tire, car = packed
            return kernels.rk4_step(x, u[0], u[1], tire, car, float(dt), int(n_substeps),
                                    math.nan if vx_min is None else float(vx_min))
        return _rk4_step_floats(x, u, dt, tires, params, n_substeps, vx_min)
    h = dt / n_substeps
    x = _as_array(x)

    def f(z):
        return continuous_dynamics(z, u, tires, params, vx_min)

    for _ in range(n_substeps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def compiled_inputs(x, u) -> bool:
    """Are ``x`` and ``u`` a finite float state (6,) and input (2,), what the compiled plant paths
    take?  Non-finite values keep the Python paths: ``math.sin`` raises where numba's gives NaN."""
    return (is_float_vector(x, 6) and is_float_vector(u, 2) and all(map(math.isfinite, x.tolist()))
            and math.isfinite(u[0]) and math.isfinite(u[1]))


def _is_pacejka(tire) -> bool:
    """Is ``tire`` exactly a Pacejka curve (its class declares ``PACEJKA``: :class:`.tires.PacejkaTire`)?"""
    return type(tire).__dict__.get("PACEJKA") is True


def compiled_pacejka(tires, params: CarParams = PAPER_PARAMS):
    """``(kernels, tire array, car array)`` of the compiled plant paths for Pacejka ``tires`` on the
    numba backend, else None: a caller that steps one parameter set many times (the plant) packs
    them once and calls the kernels :func:`rk4_step` and :func:`slips_and_forces` call where
    :func:`compiled_inputs` holds (the same floats)."""
    kernels = compiled.twin("race_car")
    arrays = pacejka_arrays(tires, params) if kernels is not None else None
    return None if arrays is None else (kernels, *arrays)


def pacejka_arrays(tires, params: CarParams = PAPER_PARAMS):
    """``(tire array, car array)`` of Pacejka ``tires`` for the compiled plant paths, else None."""
    front, rear = _split_tires(tires)
    if not (_is_pacejka(front) and _is_pacejka(rear)):
        return None
    return pacejka_array(front, rear), car_array(params)


def is_float_vector(a, n: int) -> bool:
    """Is ``a`` a float64 array of shape (n,) (what the compiled float paths take)?"""
    return type(a) is np.ndarray and a.dtype == np.float64 and a.shape == (n,)


@functools.lru_cache(maxsize=64)
def pacejka_array(front, rear) -> np.ndarray:
    """``[B_f, C_f, D_f, B_r, C_r, D_r]`` for the compiled plant paths."""
    return np.array([front.B, front.C, front.D, rear.B, rear.C, rear.D], dtype=float)


@functools.lru_cache(maxsize=8)
def car_array(params) -> np.ndarray:
    """``[m, I_z, l_f, l_r, C_m1, C_m2, C_r0, C_r2]`` for the compiled plant paths."""
    p = params
    return np.array([p.m, p.Iz, p.lf, p.lr, p.Cm1, p.Cm2, p.Cr0, p.Cr2], dtype=float)


def _rk4_step_floats(x, u, dt, tires, params, n_substeps, vx_min):
    """:func:`rk4_step` for one float state (6,) and input (2,) in plain Python floats: a fast
    path of :func:`bicycle_dynamics` for the 120 Hz plant, which steps one state at a time (~10×
    faster than the array code).  It keeps the plant's own order of operations in v̇_x, v̇_y
    (``(F_x − F_f sinδ + m v_y ω)/m``), so it equals the array code to round-off, not to the bit
    (pinned by tests/test_race_car_model.py)."""
    front, rear = _split_tires(tires)
    p = params
    m, Iz, lf, lr = p.m, p.Iz, p.lf, p.lr
    T, delta = float(u[0]), float(u[1])
    cd, sd = math.cos(delta), math.sin(delta)
    lo = None if vx_min is None else float(vx_min)

    def f(z):
        _, _, psi, vx, vy, om = z
        vxs = vx if lo is None else max(vx, lo)
        F_f = float(front(delta - math.atan2(vy + om * lf, vxs)))
        F_r = float(rear(-math.atan2(vy - om * lr, vxs)))
        F_x = (p.Cm1 - p.Cm2 * vx) * T - p.Cr0 - p.Cr2 * vx * vx
        cpsi, spsi = math.cos(psi), math.sin(psi)
        return (vx * cpsi - vy * spsi, vx * spsi + vy * cpsi, om,
                (F_x - F_f * sd + m * vy * om) / m,
                (F_r + F_f * cd - m * vx * om) / m,
                (F_f * lf * cd - F_r * lr) / Iz)

    h = dt / n_substeps
    z = tuple(float(v) for v in x)
    for _ in range(n_substeps):
        k1 = f(z)
        k2 = f(tuple(a + 0.5 * h * b for a, b in zip(z, k1)))
        k3 = f(tuple(a + 0.5 * h * b for a, b in zip(z, k2)))
        k4 = f(tuple(a + h * b for a, b in zip(z, k3)))
        z = tuple(a + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                  for a, b1, b2, b3, b4 in zip(z, k1, k2, k3, k4))
    return np.array(z)


@quiet_on_objects
def lateral_forces_from_derivatives(x, u, vy_dot, omega_dot, params: CarParams = PAPER_PARAMS):
    """Invert the lateral dynamics: recover ``(F_f, F_r)`` from ``v̇_y`` and ``ω̇``.

    Solves the 2×2 system ::

        F_r + F_f cosδ        = m (v̇_y + v_x ω)  =: a
        F_f l_f cosδ − F_r l_r = I_z ω̇            =: b

    giving ``F_f = (a l_r + b) / ((l_f + l_r) cosδ)`` and ``F_r = (a l_f − b)/(l_f + l_r)``.
    Exact for the model's own derivatives; singular only at ``cosδ = 0``.
    """
    x = _as_array(x)
    u = _as_array(u)
    vx, omega = x[3], x[5]
    delta = u[1]
    lf, lr = params.lf, params.lr
    a = params.m * (vy_dot + vx * omega)
    b = params.Iz * omega_dot
    F_f = (a * lr + b) / ((lf + lr) * np.cos(delta))
    F_r = (a * lf - b) / (lf + lr)
    return F_f, F_r


@quiet_on_objects
def lateral_forces_from_states(x0, x1, u, dt: float, params: CarParams = PAPER_PARAMS):
    """Tire forces observed from two consecutive states ``x0 → x1`` (``dt`` apart, ``u`` held).

    Uses the finite differences ``v̇_y ≈ (v_y1 − v_y0)/dt``, ``ω̇ ≈ (ω1 − ω0)/dt`` with the
    midpoint state ``(x0 + x1)/2`` in :func:`lateral_forces_from_derivatives`.  The result
    is the force at the step midpoint with an O(dt²) error; return it together with the
    midpoint slips, e.g. ``slip_angles((x0 + x1) / 2, u)``, as training/adaptation data.
    """
    x0 = _as_array(x0)
    x1 = _as_array(x1)
    xm = 0.5 * (x0 + x1)
    return lateral_forces_from_derivatives(
        xm, u, (x1[4] - x0[4]) / dt, (x1[5] - x0[5]) / dt, params)

