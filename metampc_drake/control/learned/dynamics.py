"""A user's nominal model as a discrete-time map x⁺ = F(x, u) with batched analytic Jacobians.

The model comes from the user's Drake ``System`` itself (:meth:`NominalDynamics.from_system`: its
symbolic scalar conversion, ``ToSymbolic()``) or from a Python function that works on symbolic
scalars (:meth:`NominalDynamics.from_function`).  Continuous dynamics ẋ = f(x, u) are discretized
here by classic Runge–Kutta 4 with the input held over the step (``substeps`` RK4 steps per
period); a discrete system's own update is used as it is.  f and ∂f/∂(x, u) are differentiated
symbolically once and compiled to numpy (:mod:`.compile`), and the RK4 step's Jacobians follow by
the chain rule, so :meth:`NominalDynamics.batch` evaluates F, ∂F/∂x and ∂F/∂u at all N stages of
an MPC horizon in one vectorized call.

A ``MultibodyPlant`` (continuous, ``time_step = 0``) is read through its manipulator equations,
M(q) v̇ = B u + τ_fe(q, v) − C(q, v) v, q̇ = N(q) v (mass matrix, bias term, actuation matrix;
the force elements' generalized forces τ_fe hold gravity and the joints' damping), solved for v̇ symbolically by
an LDLᵀ factorization without pivoting (M is symmetric positive definite): the plant's own
``CalcTimeDerivatives`` takes an articulated-body path that does not run on symbolic scalars.
"""

from __future__ import annotations

import numpy as np
import pydrake.symbolic as sym

from .compile import CompiledExpressions, as_expressions

__all__ = ["NominalDynamics", "symbolic_dynamics", "input_port_of"]


def _spd_solve(M, b):
    """x with M x = b for a symmetric positive definite object matrix M (LDLᵀ, no pivoting)."""
    n = M.shape[0]
    L = np.empty((n, n), dtype=object)
    d = np.empty(n, dtype=object)
    for j in range(n):
        d[j] = M[j, j] - sum(L[j, k] * L[j, k] * d[k] for k in range(j))
        L[j, j] = sym.Expression(1.0)
        for i in range(j + 1, n):
            L[i, j] = (M[i, j] - sum(L[i, k] * L[j, k] * d[k] for k in range(j))) / d[j]
    y = np.empty(n, dtype=object)
    for i in range(n):  # L y = b
        y[i] = b[i] - sum(L[i, k] * y[k] for k in range(i))
    x = np.empty(n, dtype=object)
    for i in reversed(range(n)):  # D Lᵀ x = y
        x[i] = y[i] / d[i] - sum(L[k, i] * x[k] for k in range(i + 1, n))
    return x


def input_port_of(system, input_port=None):
    """The input port the MPC drives: ``input_port`` (index or name), a MultibodyPlant's actuation
    port, or the system's only vector input port."""
    if input_port is not None:
        return (system.get_input_port(input_port) if isinstance(input_port, int)
                else system.GetInputPort(input_port))
    if hasattr(system, "get_actuation_input_port"):
        return system.get_actuation_input_port()
    ports = [system.get_input_port(i) for i in range(system.num_input_ports())]
    ports = [p for p in ports if p.size() > 0]
    if len(ports) != 1:
        names = ", ".join(p.get_name() for p in ports) or "none"
        raise ValueError(f"{system.get_name() or type(system).__name__} has {len(ports)} vector input ports "
                         f"({names}): say which one the MPC drives (input_port=...)")
    return ports[0]


def _multibody_dynamics(plant, context, x, u):
    """ẋ of a continuous symbolic MultibodyPlant from its manipulator equations (module docstring)."""
    from pydrake.multibody.tree import MultibodyForces_

    nq, nv = plant.num_positions(), plant.num_velocities()
    q, v = x[:nq], x[nq:]
    plant.SetPositions(context, q)
    plant.SetVelocities(context, v)
    forces = MultibodyForces_[sym.Expression](plant)
    plant.CalcForceElementsContribution(context, forces)
    tau = np.array(plant.MakeActuationMatrix() @ u + plant.CalcGeneralizedForces(context, forces)
                   - plant.CalcBiasTerm(context), dtype=object)
    vdot = _spd_solve(np.array(plant.CalcMassMatrix(context), dtype=object), tau)
    qdot = np.array(plant.MapVelocityToQDot(context, v), dtype=object)
    return np.concatenate([qdot, vdot])


def symbolic_dynamics(system, context=None, input_port=None):
    """``(x, u, expressions, continuous, period)`` of a Drake system: its state and input as
    symbolic variables and ẋ = f(x, u) (continuous) or x⁺ = F(x, u) (a discrete system with one
    periodic update of ``period`` seconds).

    ``context``: a context of ``system`` whose parameters (masses, damping, ...) the model takes;
    default: the system's default parameters.  The system must convert to symbolic scalars
    (``ToSymbolic``); one state kind only (continuous, or one discrete group).
    """
    with np.errstate(invalid="ignore"):  # numpy's object loops warn spuriously on Expressions
        return _symbolic_dynamics(system, context, input_port)


def _symbolic_dynamics(system, context, input_port):
    from pydrake.multibody.plant import MultibodyPlant_

    try:
        symbolic = system.ToSymbolic()
    except (RuntimeError, AttributeError) as e:
        raise ValueError(f"{type(system).__name__} does not convert to symbolic scalars ({e}); give the nominal "
                         "model as a function instead (NominalDynamics.from_function)") from None
    ctx = symbolic.CreateDefaultContext()
    if context is not None:
        ctx.SetTimeStateAndParametersFrom(context)
    port = input_port_of(symbolic, input_port)
    nu = port.size()
    u = sym.MakeVectorContinuousVariable(nu, "u")
    nxc, groups = ctx.num_continuous_states(), ctx.num_discrete_state_groups()
    is_multibody = isinstance(symbolic, MultibodyPlant_[sym.Expression])
    if is_multibody and symbolic.time_step() > 0:
        raise ValueError("a discrete MultibodyPlant (time_step > 0) has no symbolic update: build it with "
                         "time_step=0 and let the package discretize it (dt, substeps)")
    if nxc > 0 and groups == 0:
        x = sym.MakeVectorContinuousVariable(nxc, "x")
        if is_multibody:
            return x, u, _multibody_dynamics(symbolic, ctx, x, u), True, None
        ctx.SetContinuousState(x)
        port.FixValue(ctx, u)
        return x, u, np.array(symbolic.EvalTimeDerivatives(ctx).CopyToVector(), dtype=object), True, None
    if nxc == 0 and groups == 1:
        attribute = symbolic.GetUniquePeriodicDiscreteUpdateAttribute()
        if attribute is None:
            raise ValueError(f"{type(system).__name__}: its discrete state has no unique periodic update")
        nx = ctx.get_discrete_state(0).size()
        x = sym.MakeVectorContinuousVariable(nx, "x")
        ctx.SetDiscreteState(0, x)
        port.FixValue(ctx, u)
        update = symbolic.EvalUniquePeriodicDiscreteUpdate(ctx)
        return x, u, np.array(update.get_vector(0).CopyToVector(), dtype=object), False, attribute.period_sec()
    raise ValueError(f"{type(system).__name__} has {nxc} continuous states and {groups} discrete state groups: "
                     "the model needs one kind (continuous, or one discrete group)")


class NominalDynamics:
    """x⁺ = F(x, u) over one control period ``dt``, with ∂F/∂x and ∂F/∂u, batched over stages.

    ``f``: the expressions of ẋ (``continuous``) or of x⁺, in the variables ``x`` (nx) and ``u`` (nu).
    """

    def __init__(self, x, u, f, dt: float, *, continuous: bool = True, substeps: int = 1, name: str = ""):
        self.x_vars = np.asarray(x, dtype=object).reshape(-1)
        self.u_vars = np.asarray(u, dtype=object).reshape(-1)
        self.nx, self.nu = len(self.x_vars), len(self.u_vars)
        self.expressions = as_expressions(f)
        if len(self.expressions) != self.nx:
            raise ValueError(f"the model gives {len(self.expressions)} values for {self.nx} states")
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be positive, got {dt!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        if not continuous and substeps != 1:
            raise ValueError("a discrete model takes no substeps")
        self.dt, self.substeps, self.continuous, self.name = float(dt), int(substeps), bool(continuous), name
        self._f = CompiledExpressions(self.expressions, np.concatenate([self.x_vars, self.u_vars]))

    @classmethod
    def from_system(cls, system, dt: float, *, context=None, input_port=None, substeps: int = 1) -> "NominalDynamics":
        """The model of a Drake system (:func:`symbolic_dynamics`); a continuous one discretized by
        RK4 at ``dt``, a discrete one's update used as it is (its period must be ``dt``)."""
        x, u, f, continuous, period = symbolic_dynamics(system, context, input_port)
        if not continuous and not np.isclose(period, dt, rtol=1e-12, atol=0.0):
            raise ValueError(f"the system updates every {period:g} s, not every dt = {dt:g} s")
        return cls(x, u, f, dt, continuous=continuous, substeps=substeps,
                   name=system.get_name() or type(system).__name__)

    @classmethod
    def from_function(cls, f, nx: int, nu: int, dt: float, *, continuous: bool = True,
                      substeps: int = 1, name: str = "") -> "NominalDynamics":
        """The model ``f(x, u)`` (ẋ when ``continuous``, else x⁺), a function of numpy arrays whose
        entries may be floats, ``AutoDiffXd`` or ``symbolic.Expression``."""
        x = sym.MakeVectorContinuousVariable(nx, "x")
        u = sym.MakeVectorContinuousVariable(nu, "u")
        with np.errstate(invalid="ignore"):  # numpy's object loops warn spuriously on Expressions
            f_xu = f(x, u)
        return cls(x, u, f_xu, dt, continuous=continuous, substeps=substeps, name=name)

    def derivatives(self, X, U, jacobian: bool = False):
        """f at N points (continuous models: ẋ, else x⁺): (N, nx), and with ``jacobian`` also
        ∂f/∂x (N, nx, nx) and ∂f/∂u (N, nx, nu)."""
        return self._f.split(np.concatenate([np.atleast_2d(X), np.atleast_2d(U)], axis=1), self.nx, jacobian)

    def batch(self, X, U, jacobian: bool = False):
        """F(x_k, u_k) for X (N, nx), U (N, nu): (N, nx), and with ``jacobian`` also ∂F/∂x
        (N, nx, nx) and ∂F/∂u (N, nx, nu)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        U = np.atleast_2d(np.asarray(U, dtype=float))
        if not self.continuous:
            return self.derivatives(X, U, jacobian)
        h = self.dt / self.substeps
        if not jacobian:
            for _ in range(self.substeps):
                X = self._rk4(X, U, h)
            return X
        N = X.shape[0]
        A = np.broadcast_to(np.eye(self.nx), (N, self.nx, self.nx))
        B = np.zeros((N, self.nx, self.nu))
        for _ in range(self.substeps):
            X, Ax, Bu = self._rk4(X, U, h, jacobian=True)
            A, B = Ax @ A, Ax @ B + Bu
        return X, A, B

    def step(self, x, u) -> np.ndarray:
        """F(x, u) at one point: (nx,)."""
        return self.batch(np.reshape(x, (1, -1)), np.reshape(u, (1, -1)))[0]

    def _rk4(self, X, U, h, jacobian: bool = False):
        """One classic RK4 step of length h, input held; with ``jacobian`` the chain rule through
        its four stages (k_i = f(x + c_i h k_{i-1}, u))."""
        nx = self.nx
        V = np.empty((X.shape[0], nx + self.nu))  # [x, u] of the stage, u written once
        V[:, nx:] = U

        def f(x):
            V[:, :nx] = x
            return self._f.split(V, nx, jacobian)

        if not jacobian:
            k1 = f(X)
            k2 = f(X + 0.5 * h * k1)
            k3 = f(X + 0.5 * h * k2)
            k4 = f(X + h * k3)
            return X + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        eye = np.eye(nx)
        k1, A1, B1 = f(X)
        k2, A2, B2 = f(X + 0.5 * h * k1)
        dk2x, dk2u = A2 @ (eye + 0.5 * h * A1), A2 @ (0.5 * h * B1) + B2
        k3, A3, B3 = f(X + 0.5 * h * k2)
        dk3x, dk3u = A3 @ (eye + 0.5 * h * dk2x), A3 @ (0.5 * h * dk2u) + B3
        k4, A4, B4 = f(X + h * k3)
        dk4x, dk4u = A4 @ (eye + h * dk3x), A4 @ (h * dk3u) + B4
        c = h / 6.0
        Xn = X + c * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return Xn, eye + c * (A1 + 2.0 * dk2x + 2.0 * dk3x + dk4x), c * (B1 + 2.0 * dk2u + 2.0 * dk3u + dk4u)
