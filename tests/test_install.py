"""The install: shipped data found through ``importlib.resources`` wherever Python starts, and a wheel
that carries every shipped file.

A clone's parent directory holds a folder named ``metampc_drake`` without ``__init__.py`` (the clone
itself); Python started there sees it as a namespace package, which shadows setuptools' default
editable import hook (a meta-path finder consulted after the path entries). pyproject.toml's
``package-dir`` makes the editable install a regular path entry instead, and a wheel installs a
regular package: both take precedence over a namespace folder.
"""

import hashlib
import json
import os
import subprocess
import sys
import zipfile
from importlib import resources
from pathlib import Path

import pytest

import metampc_drake
from metampc_drake.data import SHIPPED, SHIPPED_DATASET, data_path

PACKAGE = Path(metampc_drake.__file__).resolve().parent
SOURCE = Path(__file__).resolve().parents[1]  # the checkout these tests belong to


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _shipped_names():
    return [name for names in SHIPPED.values() for name in names.values()] + [SHIPPED_DATASET]


def test_every_shipped_name_is_a_file_of_the_imported_package():
    for name in _shipped_names():
        path = data_path(name)
        assert path.is_file(), f"{name}: {path} is not a file"
        assert path.resolve().parent == PACKAGE / "data", f"{name} resolves outside the imported package: {path}"


def test_package_data_globs_cover_every_file_of_the_data_folder():
    """Every file beside ``metampc_drake/data/__init__.py`` matches a package-data pattern of
    pyproject.toml, so that a wheel carries it."""
    tomllib = pytest.importorskip("tomllib")
    pyproject = SOURCE / "pyproject.toml"
    if not pyproject.is_file():
        pytest.skip(f"no pyproject.toml beside the tests ({SOURCE})")
    patterns = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]["package-data"]["metampc_drake.data"]
    files = [p for p in resources.files("metampc_drake.data").iterdir()
             if p.is_file() and not p.name.endswith((".py", ".pyc"))]
    assert files, "the data folder holds no files"
    missing = [p.name for p in files if not any(Path(p.name).match(pattern) for pattern in patterns)]
    assert not missing, f"not in the wheel (no package-data pattern): {missing}"


def _python_env():
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # Python as a user starts it
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1", MPLBACKEND="Agg")
    return env


@pytest.mark.slow
def test_a_folder_named_like_the_package_in_the_current_directory_shadows_nothing(tmp_path):
    """Python started in a directory holding ``metampc_drake/`` (no ``__init__.py``, a ``data/``
    folder inside, as a clone's parent has) imports the installed package: ``data_path`` names the
    shipped files, and the CLI reads the shipped checkpoint and gives this process's figures."""
    shadow = tmp_path / "metampc_drake"
    (shadow / "data").mkdir(parents=True)
    (shadow / "README.md").write_text("a clone's top level\n")
    names = _shipped_names()
    probe = ("import json, metampc_drake\nfrom metampc_drake.data import data_path\n"
             f"print(json.dumps([metampc_drake.__file__, [str(data_path(n)) for n in {names!r}]]))")
    r = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=_python_env(), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    package_file, paths = json.loads(r.stdout)
    assert Path(package_file).resolve() == PACKAGE / "__init__.py"
    for name, path in zip(names, paths):
        assert Path(path).resolve() == data_path(name).resolve(), name
        assert _sha256(Path(path)) == _sha256(data_path(name))

    # the CLI from there: the shipped checkpoint found, the same figures as in this process
    r = subprocess.run([sys.executable, "-m", "metampc_drake", "mountain-car", "--realizations", "1",
                        "--json", "there.json"], cwd=tmp_path, env=_python_env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "reached the goal every time" in r.stdout
    from metampc_drake.cli import main
    assert main(["mountain-car", "--realizations", "1", "--json", str(tmp_path / "here.json")]) == 0
    there, here = (json.loads((tmp_path / f).read_text()) for f in ("there.json", "here.json"))
    for d in (there, here):
        d["closed_loop"].pop("solve_ms_median")  # wall clock
    assert there == here


@pytest.mark.slow
def test_the_wheel_carries_the_shipped_data_and_checkpoints(tmp_path):
    """``python -m build --wheel`` makes a wheel with every file of the data folder, byte for byte, and
    the package's modules, and nothing of the checkout beyond the package."""
    pytest.importorskip("build")
    if not (SOURCE / "pyproject.toml").is_file():
        pytest.skip(f"no checkout beside the tests ({SOURCE})")
    r = subprocess.run([sys.executable, "-m", "build", "--wheel", "--outdir", str(tmp_path), str(SOURCE)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    (wheel,) = tmp_path.glob("metampc_drake-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        source_data = [p for p in (SOURCE / "metampc_drake" / "data").iterdir()
                       if p.is_file() and p.suffix != ".pyc"]
        for p in source_data:
            entry = f"metampc_drake/data/{p.name}"
            assert entry in names, f"{entry} is not in the wheel"
            assert hashlib.sha256(z.read(entry)).hexdigest() == _sha256(p), entry
        modules = {str(p.relative_to(SOURCE)) for p in (SOURCE / "metampc_drake").rglob("*.py")}
        assert modules <= names, sorted(modules - names)[:5]
        tops = {n.split("/")[0] for n in names}
        assert tops == {"metampc_drake", wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info"}, tops
        entry_points = z.read(next(n for n in names if n.endswith(".dist-info/entry_points.txt"))).decode()
        assert "metampc = metampc_drake.cli:main" in entry_points
