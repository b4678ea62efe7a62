"""Sphinx configuration of the documentation site.

Pages: ``docs/*.md`` as they are (MyST Markdown), the notebooks of ``notebooks/`` executed at build
time on a short configuration (myst-nb), and an API reference generated from the docstrings of every
module (autosummary, recursive from the package: no module is listed by hand). Build, warnings as
errors (the command of the README and ``.ci/run``):

    python -m sphinx -E -W --keep-going -b html docs docs/_build/html
"""

from __future__ import annotations

import json
import os
import pkgutil
import re
import shutil
from pathlib import Path

from docutils import nodes
from sphinx import addnodes
from sphinx.ext import autosummary
from sphinx.util import logging

LOGGER = logging.getLogger(__name__)

import metampc_drake

DOCS = Path(__file__).resolve().parent
NOTEBOOKS = DOCS.parent / "notebooks"
#: the notebooks as the site runs them, written by this file at every build (git-ignored)
BUILT_NOTEBOOKS = DOCS / "notebooks"
#: the API reference's list of subpackages, written by this file at every build (git-ignored); the
#: pages of the modules are generated into docs/api/generated (git-ignored)
API_LIST = DOCS / "api" / "_modules.md"
#: files outside docs/ that a page of the site includes: the docs' links to them go to that page
OUTSIDE = {str(DOCS.parent / "benchmarks" / "README"): "benchmarks"}

#: the parameters the site runs each notebook with (overriding its cell tagged ``parameters``), so
#: that the build stays quick: about a minute for the three on a 2-core machine
NOTEBOOK_PARAMETERS = {
    "mountain_car.ipynb": {},
    "race_car.ipynb": {"LAPS": 1, "SOLVER": "rti"},
    "monte_carlo.ipynb": {"REALIZATIONS": 2, "METHODS": ["ground-truth", "nominal", "mmpc"]},
    "cart_pole.ipynb": {"DURATION": 3.0},
}

# the notebooks' kernels run MPC: one BLAS/OpenMP thread, as every MPC process of the package
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

project = "metampc_drake"
author = "the metampc_drake authors"
release = version = metampc_drake.__version__
copyright = "Apache-2.0"

extensions = [
    "myst_nb",  # MyST Markdown pages and notebooks (includes myst_parser)
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.mathjax",
    "sphinx.ext.napoleon",  # the one Google-style docstring (systems.race_car.RaceCarPlant)
    "sphinx.ext.viewcode",
]
source_suffix = {".rst": "restructuredtext", ".md": "myst-nb", ".ipynb": "myst-nb"}  # autosummary writes .rst
root_doc = "index"
exclude_patterns = ["_build", "**/.ipynb_checkpoints", "api/_modules.md"]
html_theme = "furo"
html_title = f"metampc_drake {release}"
html_static_path: list[str] = []

# MyST: the notebooks' $…$ math; heading anchors so that links like results.md#a-heading resolve
myst_enable_extensions = ["dollarmath", "amsmath"]
myst_heading_anchors = 4

# myst-nb: every notebook executed at each build; a cell error fails the build
nb_execution_mode = "force"
nb_execution_timeout = 900
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_execution_in_temp = True  # the notebooks' output folders land in a temporary directory
nb_merge_streams = True

# the API reference: one page per module, generated from the package (docs/api/index.md)
autosummary_generate = ["api/_modules.md"]
autosummary_imported_members = False
# a package documents what it defines, not what it re-exports (documented in its module)
autodoc_default_options = {"members": True, "ignore-module-all": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_preserve_defaults = True
# a summary line's first sentence does not end at the docstrings' "paper eq. model_qm", "Fig. 1c"
autosummary.WELL_KNOWN_ABBREVIATIONS = (*autosummary.WELL_KNOWN_ABBREVIATIONS, " eq.", " eqs.", "Fig.")
napoleon_numpy_docstring = False


def _built_notebook(name: str, overrides: dict) -> dict:
    """notebooks/NAME with a cell after its ``parameters`` cell that sets ``overrides``, and a note
    saying so."""
    nb = json.loads((NOTEBOOKS / name).read_text(encoding="utf-8"))
    cells = nb["cells"]
    index = next((i for i, c in enumerate(cells)
                  if c["cell_type"] == "code" and "parameters" in c.get("metadata", {}).get("tags", [])), None)
    if index is None:
        raise ValueError(f"notebooks/{name} has no code cell tagged 'parameters'")
    assigned = set(re.findall(r"^([A-Za-z_]\w*)\s*=", "".join(cells[index]["source"]), re.MULTILINE))
    unknown = sorted(set(overrides) - assigned)
    if unknown:
        raise ValueError(f"docs/conf.py sets {unknown} for notebooks/{name}, whose parameters cell "
                         f"assigns only {sorted(assigned)}")
    if overrides:
        setting = ", ".join(f"`{k} = {v!r}`" for k, v in overrides.items())
        note = {"cell_type": "markdown", "id": "docs-site-note", "metadata": {},
                "source": [f"*On this site the notebook runs a short configuration ({setting}), "
                           "set by the cell below; run it with its own parameters for the full one.*"]}
        cell = {"cell_type": "code", "id": "docs-site-parameters", "metadata": {"tags": ["injected-parameters"]},
                "execution_count": None,
                "outputs": [], "source": ["# set by docs/conf.py for the documentation site\n",
                                          *(f"{k} = {v!r}\n" for k, v in overrides.items())]}
        cells[index + 1:index + 1] = [note, cell]
    return nb


def _write_notebooks() -> None:
    """Write the site's copy of every notebook (atomically, only when it changed)."""
    BUILT_NOTEBOOKS.mkdir(exist_ok=True)
    shipped = sorted(p.name for p in NOTEBOOKS.glob("*.ipynb"))
    if sorted(NOTEBOOK_PARAMETERS) != shipped:
        raise ValueError(f"docs/conf.py's NOTEBOOK_PARAMETERS names {sorted(NOTEBOOK_PARAMETERS)}, "
                         f"notebooks/ holds {shipped}")
    for stale in BUILT_NOTEBOOKS.glob("*.ipynb"):
        if stale.name not in NOTEBOOK_PARAMETERS:
            stale.unlink()
    for name, overrides in NOTEBOOK_PARAMETERS.items():
        text = json.dumps(_built_notebook(name, overrides), indent=1, ensure_ascii=False) + "\n"
        _write_if_changed(BUILT_NOTEBOOKS / name, text)


def _subpackages() -> list[str]:
    """The package's public subpackages and top-level modules, as the API reference lists them."""
    return [f"metampc_drake.{m.name}" for m in pkgutil.iter_modules(metampc_drake.__path__)
            if not m.name.startswith("_")]


def _write_api_list() -> None:
    """docs/api/_modules.md: the API reference's autosummary of every subpackage (included by
    docs/api/index.md)."""
    text = ("```{eval-rst}\n.. autosummary::\n   :toctree: generated\n   :recursive:\n\n"
            + "".join(f"   {name}\n" for name in _subpackages()) + "```\n")
    _write_if_changed(API_LIST, text)


def _write_if_changed(target: Path, text: str) -> None:
    """Write ``text`` to ``target`` atomically, unless it already holds it (no rebuild then)."""
    if not target.is_file() or target.read_text(encoding="utf-8") != text:
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(target)



def _links_to_included_pages(app, doctree):
    """A Markdown link to a file outside docs/ that the site includes as a page (``OUTSIDE``) goes to
    that page: the same link works on the repository's files and on the site."""
    for node in doctree.findall(addnodes.pending_xref):
        if node.get("refdomain") == "doc" and node.get("reftarget") in OUTSIDE:
            node["reftarget"] = OUTSIDE[node["reftarget"]]


def _notebook_figures_shown(app, doctree):
    """A warning (an error with ``-W``) when an executed notebook's page has fewer figures than cells
    that call ``plt.show()``: a kernel drawing on a non-inline backend shows nothing."""
    docname = app.env.docname
    if app.config.nb_execution_mode == "off" or not docname.startswith("notebooks/"):
        return
    cells = json.loads((DOCS / f"{docname}.ipynb").read_text(encoding="utf-8"))["cells"]
    shows = sum("plt.show()" in "".join(c["source"]) for c in cells if c["cell_type"] == "code")
    figures = sum(1 for _ in doctree.findall(nodes.image))
    if figures < shows:
        LOGGER.warning(f"{shows} cells of {docname} call plt.show(), its page has {figures} figures "
                       "(matplotlib's backend is not inline?)", location=docname)


def _write_generated_sources(app, config):
    """Before the sources are found: the site's notebooks and the API reference's module list; the
    module pages of an earlier build removed (autosummary keeps a page whose module is gone)."""
    shutil.rmtree(DOCS / "api" / "generated", ignore_errors=True)
    _write_notebooks()
    _write_api_list()


def setup(app):
    app.connect("config-inited", _write_generated_sources)
    app.connect("doctree-read", _links_to_included_pages)
    app.connect("doctree-read", _notebook_figures_shown)
