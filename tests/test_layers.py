"""The package's layers (docs: compiled -> math -> systems -> builders -> experiments ->
figures/bench -> cli), read from the source by ``ast``: no module imports from a higher layer, none
imports or reads another module's private (``_``) names, the modules' imports (at module level or
inside functions) form no cycle, the compiled layer imports nothing of the package; and every
module imports on its own, first (no import cycle that only a lucky order hides)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import metampc_drake

ROOT = Path(metampc_drake.__file__).parent
#: layer of each subpackage or module (dotted below the package; the longest prefix applies); a
#: module may import its own layer and those below
LAYERS = {
    "data": 0, "files": 0, "config": 0, "compiled": 0, "bench.variants": 0,  # the standard library and numba only
    "models": 1, "learning": 1, "control": 1, "analysis": 1, "analysis.metrics": 1,  # numpy on logged runs
    "systems": 2, "builders": 3,
    "analysis.plotting": 4,  # drawing, used by experiments.evaluate
    "experiments": 5,
    "analysis.figures": 6, "analysis.diagram_pictures": 6, "bench": 6,
    "cli": 7, "__main__": 8,
}


def layer(parts) -> int:
    """The layer of a module or package given by its parts below the package (longest prefix of LAYERS)."""
    for n in range(len(parts), 0, -1):
        key = ".".join(parts[:n])
        if key in LAYERS:
            return LAYERS[key]
    raise KeyError(".".join(parts))


def _modules():
    for path in sorted(ROOT.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        yield parts, path


def _imports(parts, path):
    """(imported module parts, imported name) of every relative import of the package."""
    package = parts[:-1]  # an __init__'s package is its own folder, so its parts end with "__init__"
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[:len(package) - (node.level - 1)] if node.level > 1 else package
            target = base + (node.module.split(".") if node.module else [])
            for alias in node.names:
                yield target, alias.name, alias.asname or alias.name
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("metampc_drake"):
            for alias in node.names:
                yield node.module.split(".")[1:], alias.name, alias.asname or alias.name


def _is_module(parts):
    return (ROOT.joinpath(*parts).with_suffix(".py")).is_file() or ROOT.joinpath(*parts).is_dir()


def test_every_module_has_a_layer():
    for parts, _ in _modules():
        if parts[0] != "__init__":
            layer(parts)  # raises KeyError for a module without a layer


def test_no_upward_imports():
    upward = []
    for parts, path in _modules():
        if parts[0] == "__init__":
            continue
        for target, name, _ in _imports(parts, path):
            dest = target + [name] if _is_module(target + [name]) else target
            if dest and layer(dest) > layer(parts):
                upward.append(f"{'.'.join(parts)} imports {'.'.join(dest)}")
    assert upward == []


def test_no_private_names_across_modules():
    leaks = []
    for parts, path in _modules():
        modules = {}  # local name -> imported module of the package
        for target, name, local in _imports(parts, path):
            if name.startswith("_") and not name.startswith("__"):
                leaks.append(f"{'.'.join(parts)}: from {'.'.join(target)} import {name}")
            if _is_module(target + [name]):
                modules[local] = target + [name]
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                leaks.append(f"{'.'.join(parts)}: {node.value.id}.{node.attr}")
    assert leaks == []


#: run in a fresh interpreter: the third-party libraries imported once, then each of the package's
#: modules imported first in a forked child (the package itself never imported by the parent)
_FIRST_IMPORTS = r"""
import importlib, os, sys, traceback
import numpy, scipy, torch, pydrake.all  # noqa: F401  (shared by the children, not re-imported)
try:
    import numba  # noqa: F401
except ImportError:
    pass
failed = []
for name in sys.argv[1:]:
    pid = os.fork()
    if pid == 0:
        try:
            importlib.import_module(name)
        except BaseException:
            traceback.print_exc()
            os._exit(1)
        os._exit(0)
    if os.waitpid(pid, 0)[1] != 0:
        failed.append(name)
print("FAILED", failed)
sys.exit(1 if failed else 0)
"""


@pytest.mark.slow
def test_every_module_imports_first():
    """Each module of the package imported first, alone (as a notebook's first line would): none
    fails (``models.tires`` once did, by a cycle with ``models.race_car``)."""
    names = []
    for parts, _ in _modules():
        if parts[-1] == "__main__":
            continue
        names.append(".".join(["metampc_drake"] + (parts[:-1] if parts[-1] == "__init__" else parts)))
    out = subprocess.run([sys.executable, "-c", _FIRST_IMPORTS, *names], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    assert "FAILED []" in out.stdout and len(names) > 60


def _module_name(parts):
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph():
    """module -> the package modules it imports (anywhere in its source: lazy imports included)."""
    graph = {}
    for parts, path in _modules():
        src = _module_name(parts)
        deps = set()
        for target, name, _ in _imports(parts, path):
            dest = target + [name] if _is_module(target + [name]) else target
            if dest:
                deps.add(".".join(dest))
        graph[src] = deps - {src}
    return graph


def test_no_import_cycles():
    """Tarjan's strongly connected components of the import graph: every one is a single module."""
    graph = _import_graph()
    index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    import sys
    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert cycles == []


def test_the_compiled_layer_imports_nothing_of_the_package():
    graph = _import_graph()
    leaks = {m: sorted(d for d in deps if not d.startswith("compiled")) for m, deps in graph.items()
             if m.startswith("compiled")}
    assert all(not d for d in leaks.values()), leaks
