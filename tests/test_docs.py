"""The documentation site's configuration (docs/conf.py): the notebooks it executes get exactly its
short configuration and nothing else changed, and the API reference lists every subpackage. The
build itself, warnings as errors, is a step of ``.ci/run`` (about 4 minutes)."""

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("sphinx")
import metampc_drake

ROOT = Path(__file__).resolve().parents[1]
if not (ROOT / "docs" / "conf.py").is_file():
    pytest.skip(f"no docs/ beside the tests ({ROOT})", allow_module_level=True)


@pytest.fixture(scope="module")
def conf():
    spec = importlib.util.spec_from_file_location("docs_conf", ROOT / "docs" / "conf.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # defines the configuration; writes nothing until a build starts
    return module


def _parameters_index(cells):
    return next(i for i, c in enumerate(cells)
                if c["cell_type"] == "code" and "parameters" in c.get("metadata", {}).get("tags", []))


def test_every_notebook_has_a_site_configuration(conf):
    assert sorted(conf.NOTEBOOK_PARAMETERS) == sorted(p.name for p in (ROOT / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("name", ["mountain_car.ipynb", "race_car.ipynb", "monte_carlo.ipynb", "cart_pole.ipynb"])
def test_the_site_notebook_is_the_notebook_with_its_overrides(conf, name):
    overrides = conf.NOTEBOOK_PARAMETERS[name]
    original = json.loads((ROOT / "notebooks" / name).read_text(encoding="utf-8"))
    built = conf._built_notebook(name, overrides)
    i = _parameters_index(original["cells"])
    added = 2 if overrides else 0
    assert len(built["cells"]) == len(original["cells"]) + added
    # every cell of the notebook is there unchanged, in order
    assert built["cells"][:i + 1] == original["cells"][:i + 1]
    assert built["cells"][i + 1 + added:] == original["cells"][i + 1:]
    # the parameters cell, then the injected one: the overrides win, the other defaults stay
    defaults, site = {}, {}
    exec("".join(original["cells"][i]["source"]), {}, defaults)
    exec("".join(original["cells"][i]["source"]), {}, site)
    if overrides:
        note, cell = built["cells"][i + 1:i + 3]
        assert note["cell_type"] == "markdown" and all(k in "".join(note["source"]) for k in overrides)
        exec("".join(cell["source"]), {}, site)
    assert site == {**defaults, **overrides}


def test_an_override_the_notebook_does_not_have_is_refused(conf):
    with pytest.raises(ValueError, match=r"\['LAPZ'\].*notebooks/race_car.ipynb"):
        conf._built_notebook("race_car.ipynb", {"LAPZ": 1})


def test_the_api_reference_lists_every_subpackage(conf):
    package = Path(metampc_drake.__file__).parent
    expected = sorted(
        [f"metampc_drake.{d.name}" for d in package.iterdir() if (d / "__init__.py").is_file()]
        + [f"metampc_drake.{f.stem}" for f in package.glob("*.py") if not f.name.startswith("_")])
    assert sorted(conf._subpackages()) == expected
    assert len(expected) >= 12


def test_links_to_files_outside_docs_go_to_pages_that_include_them(conf):
    for target, page in conf.OUTSIDE.items():
        assert Path(target + ".md").is_file(), target
        relative = Path(target + ".md").relative_to(ROOT)
        assert f"{{include}} ../{relative.as_posix()}" in (ROOT / "docs" / f"{page}.md").read_text()

