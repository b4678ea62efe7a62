"""A generic learned-residual MPC for a user's model (docs/your_own_system.md).

:class:`NominalDynamics` (the user's Drake system or function, discretized, with analytic
Jacobians), :class:`ResidualModel` (where the learned residual Φ(z)ᵀα enters), :class:`QuadraticCost`
and :class:`LearnedResidualMpc` (one MathematicalProgram, solved by SNOPT or IPOPT).
"""

from .compile import CompiledExpressions
from .dynamics import NominalDynamics, symbolic_dynamics
from .mpc import SOLVERS, LearnedResidualMpc, QuadraticCost
from .residual import ResidualModel

__all__ = ["CompiledExpressions", "NominalDynamics", "symbolic_dynamics", "ResidualModel", "QuadraticCost",
           "LearnedResidualMpc", "SOLVERS"]
