"""Whether numba's on-disk cache already holds the compiled twins' kernels, asked before any is
called: a command announces the first compilation (tens of seconds) before it happens.

A kernel (an ``@njit(cache=True)`` function of a twin module) is *cached* when its cache index
(``<module>.<function>-<line>.py<ver>.nbi`` in numba's cache directory: ``NUMBA_CACHE_DIR``, else
the package's ``__pycache__`` or numba's user-wide directory) was written by this numba version
for this source file and holds an entry for this machine's code generator and the function's
current bytecode: then numba loads the kernel instead of compiling it.  Kernels inlined into their
callers (``inline="always"``) have no cache entry of their own and are left out.  Imports the
twin modules (numba, not compiling anything) and nothing else of the package.
"""

from __future__ import annotations

import importlib

__all__ = ["kernels", "cold_kernels", "cache_directory"]


def kernels(modules) -> dict:
    """The cached kernels of the twin ``modules`` (names of :data:`metampc_drake.compiled.TWINS`):
    ``{"module.function": dispatcher}``, in source order."""
    out = {}
    for name in modules:
        module = importlib.import_module(f"{__package__}.{name}")
        for attr, value in vars(module).items():
            options = getattr(value, "targetoptions", None)
            if (options is None or getattr(getattr(value, "py_func", None), "__module__", None) != module.__name__
                    or type(getattr(value, "_cache", None)).__name__ != "FunctionCache"  # cache=True
                    or options.get("inline", "never") == "always"):
                continue
            out[f"{name}.{attr}"] = value
    return out


def _is_cached(dispatcher) -> bool:
    cache = dispatcher._cache  # numba's FunctionCache of the dispatcher (numba 0.5x-0.6x)
    codegen = dispatcher.targetctx.codegen()
    wanted = cache._index_key(None, codegen)[1:]  # (this machine's magic tuple, the bytecode's hashes)
    index = cache._cache_file._load_index()  # {} when missing, of another numba or a stale source
    return any(tuple(key[1:]) == wanted for key in index)


def cold_kernels(modules) -> list | None:
    """The kernels of ``modules`` that numba would compile on their first call (not in its cache,
    see the module docstring), or None when that cannot be told (numba's cache internals not as
    expected): never an error."""
    try:
        return [name for name, dispatcher in kernels(modules).items() if not _is_cached(dispatcher)]
    except Exception:  # noqa: BLE001  (private numba API: a changed layout must not stop a race)
        return None


def cache_directory(modules) -> str | None:
    """The directory numba caches the first kernel of ``modules`` in (None: cannot tell)."""
    try:
        for dispatcher in kernels(modules).values():
            return str(dispatcher._cache._cache_path)
    except Exception:  # noqa: BLE001
        return None
    return None
