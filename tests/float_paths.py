"""Comparing a compiled kernel with the numpy path it twins.

The kernels call the C library's exp, sin, cos, atan and atan2 (as Python's ``math`` does). numpy
calls them too for float64 arrays, except where it dispatches them to its own SIMD code (exp and
atan on AVX-512 hosts: those differ from the C library in the last bit for some arguments). So a
kernel and its numpy twin are the same to the bit where numpy's functions are the C library's, and
to round-off elsewhere: :func:`assert_same_floats` asserts whichever holds on this host.
"""

from __future__ import annotations

import math

import numpy as np


def _numpy_is_libm() -> bool:
    x = np.random.default_rng(0).uniform(-3.0, 3.0, 4096)
    y = x[::-1].copy()
    for f, g in ((np.exp, math.exp), (np.sin, math.sin), (np.cos, math.cos), (np.arctan, math.atan)):
        if f(x).tobytes() != np.array([g(v) for v in x]).tobytes():
            return False
    return np.arctan2(y, x).tobytes() == np.array([math.atan2(a, b) for a, b in zip(y, x)]).tobytes()


#: whether numpy's float64 transcendental functions are the C library's on this host
NUMPY_IS_LIBM = _numpy_is_libm()


def assert_same_floats(a, b, rtol: float = 1e-12, what: str = ""):
    """``a`` equals ``b`` to the bit where :data:`NUMPY_IS_LIBM`; else the same entries are finite
    and each finite one is within ``rtol`` of the largest finite magnitude in ``b`` (round-off of
    last-bit differences, far below any error of logic).  ``what`` names the case on failure."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, what
    if NUMPY_IS_LIBM:
        assert a.tobytes() == b.tobytes(), what
        return
    finite = np.isfinite(b)
    assert np.array_equal(np.isfinite(a), finite), what
    scale = max(float(np.max(np.abs(b[finite]), initial=0.0)), np.finfo(float).tiny)
    assert np.all(np.abs(a[finite] - b[finite]) <= rtol * scale), what
