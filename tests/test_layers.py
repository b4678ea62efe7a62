"""The package's layers (docs: math -> systems -> builders -> experiments -> figures/bench -> cli),
read from the source by ``ast``: no module imports from a higher layer, none imports or reads
another module's private (``_``) names."""

import ast
from pathlib import Path

import metampc_drake

ROOT = Path(metampc_drake.__file__).parent
#: layer of each top-level module or subpackage; a module may import its own layer and those below
LAYERS = {
    "defaults": 0, "bench_variants": 0, "blr": 0, "change_test": 0, "models": 0, "features": 0, "control": 0,
    "race_metrics": 0,  # numpy on logged runs
    "systems": 1, "builders": 2,
    "plotting": 3,  # drawing, used by experiments.evaluate
    "experiments": 4,
    "figures": 5, "bench": 5, "diagram_pictures": 5,
    "cli": 6, "__main__": 7,
}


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
    assert {parts[0] for parts, _ in _modules() if parts[0] != "__init__"} <= set(LAYERS)


def test_no_upward_imports():
    upward = []
    for parts, path in _modules():
        if parts[0] == "__init__":
            continue
        for target, name, _ in _imports(parts, path):
            dest = target + [name] if _is_module(target + [name]) else target
            if dest and LAYERS[dest[0]] > LAYERS[parts[0]]:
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
