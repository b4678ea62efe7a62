"""The compiled layer: numba twins of the package's numpy float paths, one module per numpy module
it mirrors (:mod:`.race_car`, :mod:`.track`, :mod:`.model`, :mod:`.contouring`, :mod:`.guesses`,
:mod:`.blr`) with the same function names, and the Riccati interior point of the RTI's QP
(:mod:`.riccati_ip`, which has no numpy twin: Clarabel and PIQP are its references).  Twin
modules import numba and nothing of the package.

One probe, :func:`available`, says whether numba is installed (without importing it); one switch,
:func:`backend` (set by :func:`set_backend`, or for a block by :func:`using`), says which paths
run: every numpy function with a twin asks :func:`twin` for it, which gives the compiled module
on the ``numba`` backend and None on ``numpy`` (then no numba code runs anywhere).  A race and an
MPCC solve run under their settings' ``model_backend``.  The twins' floats are the numpy paths'
(bit for bit where numpy's float64 functions are the C library's, else to round-off: tested).
"""

from __future__ import annotations

import contextlib
import importlib
from importlib.util import find_spec

__all__ = ["available", "BACKENDS", "default_backend", "backend", "set_backend", "using", "twin", "TWINS"]

#: the backends of the numeric paths: numpy everywhere, or the compiled twins of this package
BACKENDS = ("numpy", "numba")
#: the compiled twin modules (by the name :func:`twin` takes)
TWINS = ("race_car", "track", "model", "contouring", "guesses", "blr", "riccati_ip")

_backend = None  #: the backend set (None: :func:`default_backend`)


def available() -> bool:
    """Whether numba is installed (the one probe of the package; numba is not imported)."""
    try:
        return find_spec("numba") is not None
    except (ImportError, ValueError):  # numba blocked (sys.modules["numba"] = None) or broken
        return False


def default_backend() -> str:
    """``numba`` where it is installed, else ``numpy``."""
    return "numba" if available() else "numpy"


def backend() -> str:
    """The backend every twin-dispatching path follows now."""
    return _backend if _backend is not None else default_backend()


def set_backend(name: str | None) -> None:
    """Switch every twin-dispatching path to ``name`` (``numpy`` or ``numba``; None: the default)."""
    global _backend
    if name is not None and name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")
    if name == "numba" and not available():
        raise RuntimeError("the numba backend needs the numba package: pip install numba")
    _backend = name


@contextlib.contextmanager
def using(name: str | None):
    """The backend ``name`` for the block (then the one before)."""
    before = _backend
    set_backend(name)
    try:
        yield
    finally:
        globals()["_backend"] = before


def twin(name: str):
    """The compiled twin module ``name`` (one of :data:`TWINS`) on the numba backend, else None."""
    if backend() != "numba":
        return None
    return importlib.import_module(f"{__name__}.{name}")
