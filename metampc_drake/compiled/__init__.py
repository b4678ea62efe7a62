"""The compiled layer: numba twins of numpy paths (the plant, the MPCC's model and track, the tire
BLR, the QP's assembly and the Riccati interior point).  Importing a module of this package imports
numba; :func:`available` asks whether that is possible without importing it."""

from __future__ import annotations

from importlib.util import find_spec

__all__ = ["available", "BACKENDS", "default_backend"]

#: the backends of the numeric paths: numpy everywhere, or the compiled twins of this package
BACKENDS = ("numpy", "numba")


def available() -> bool:
    """Whether numba is installed (the one probe of the package; numba is not imported)."""
    return find_spec("numba") is not None


def default_backend() -> str:
    """``numba`` where it is installed, else ``numpy``."""
    return "numba" if available() else "numpy"
