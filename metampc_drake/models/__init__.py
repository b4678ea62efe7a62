"""Plain numpy/scipy models: the two systems, their tires, tracks and polylines."""

from __future__ import annotations

import functools


@functools.cache
def compiled_kernels():
    """The module :mod:`.compiled_plant` (the plant's float paths compiled with numba, the same
    floats as the Python paths), or None where numba is not installed."""
    try:
        from ..compiled import plant as module
    except ImportError:
        return None
    return module
