"""Drake symbolic expressions turned, once, into vectorized numpy evaluators with their Jacobian.

A ``pydrake.symbolic.Expression`` is evaluated by Drake by walking its tree, one point at a time;
an MPC needs its dynamics and their derivatives at all N stages at every solver iteration.
:class:`CompiledExpressions` differentiates the expressions symbolically (``symbolic.Jacobian``)
at build time and generates one numpy function (via SymPy's ``lambdify``, common subexpressions
eliminated) that evaluates values and Jacobian at N points in one call: for the cart-pole's
dynamics about 30 µs for 40 stages.
"""

from __future__ import annotations

import numpy as np
import pydrake.symbolic as sym

__all__ = ["CompiledExpressions", "as_expressions"]


def as_expressions(values) -> np.ndarray:
    """A 1-D object array of ``Expression`` (floats and Variables promoted), for any array-like."""
    flat = np.asarray(values, dtype=object).reshape(-1)
    return np.array([v if isinstance(v, sym.Expression) else sym.Expression(v) for v in flat], dtype=object)


class CompiledExpressions:
    """Values ``f(v)`` (m,) and Jacobian ``∂f/∂v`` (m, n) of m expressions in n variables.

    ``__call__(V)`` takes V (N, n) and returns (N, m), and with ``jacobian=True`` also (N, m, n).
    Every variable an expression uses must be among ``variables`` (else a ``ValueError`` names it).
    """

    def __init__(self, expressions, variables, jacobian: bool = True):
        import sympy  # a dependency of torch; only needed at build time

        exprs = as_expressions(expressions)
        variables = np.asarray(variables, dtype=object).reshape(-1)
        known = {v.get_id() for v in variables}
        for e in exprs:
            missing = [v for v in e.GetVariables() if v.get_id() not in known]
            if missing:
                raise ValueError(f"expression {str(e)[:80]} uses the variable {missing[0]}, which is not an "
                                 f"input ({', '.join(str(v) for v in variables)})")
        self.num_outputs, self.num_inputs = len(exprs), len(variables)
        self.has_jacobian = bool(jacobian)
        rows = list(exprs)
        if jacobian:
            rows += list(np.asarray(sym.Jacobian(exprs, variables), dtype=object).reshape(-1)) if len(exprs) else []
        # a name per variable that lambdify accepts (Drake names such as "x(0)" are not identifiers)
        symbols = [sympy.Symbol(f"v{i}") for i in range(self.num_inputs)]
        substitution = {sym.to_sympy(v): s for v, s in zip(variables, symbols)}
        converted = [sym.to_sympy(e).xreplace(substitution) for e in rows]
        self._values = sympy.lambdify(symbols, converted[:self.num_outputs], modules="numpy", cse=True)
        self._full = sympy.lambdify(symbols, converted, modules="numpy", cse=True) if jacobian else None

    def __call__(self, V, jacobian: bool = False):
        V = np.asarray(V, dtype=float)
        if V.ndim != 2 or V.shape[1] != self.num_inputs:
            raise ValueError(f"inputs must have shape (N, {self.num_inputs}), got {V.shape}")
        N, m, n = V.shape[0], self.num_outputs, self.num_inputs
        if jacobian and not self.has_jacobian:
            raise ValueError("these expressions were compiled without their Jacobian")
        out = (self._full if jacobian else self._values)(*V.T)
        flat = np.empty((N, len(out)))
        for i, value in enumerate(out):  # constant entries come back as scalars
            flat[:, i] = value
        if not jacobian:
            return flat
        return flat[:, :m], flat[:, m:].reshape(N, m, n)

    def split(self, V, nx: int, jacobian: bool = False):
        """For inputs ordered ``[x, u]`` (V (N, n), x the first ``nx``): the values (N, m), and with
        ``jacobian`` also ∂f/∂x (N, m, nx) and ∂f/∂u (N, m, n − nx)."""
        if not jacobian:
            return self(V)
        values, J = self(V, jacobian=True)
        return values, J[:, :, :nx], J[:, :, nx:]
