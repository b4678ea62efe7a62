"""Pictures of the package's Drake diagrams: Graphviz source from ``Diagram.GetGraphvizString``
rendered to SVG by Graphviz's ``dot`` (``metampc diagrams --out DIR``; committed under
``docs/diagrams/``).

The diagrams are built by the same builder functions as the experiments, on the shipped
checkpoints: the mountain-car MMPC (θ1 = 1.3), the race MPCC with perfect tire knowledge, and the
race MPCC whose tire weights come from the learned ``TireForceEstimator`` (MMPC features).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from ..builders import build_mountain_car_diagram, build_race_diagram
from ..data import SHIPPED, data_path
from ..files import write_text_atomic
from ..experiments.race import make_controller
from ..learning.checkpoint import feature_model_from_checkpoint, load_checkpoint
from ..models.tires import base_tire_pair
from ..models.track import Track

__all__ = ["DIAGRAMS", "DotNotFound", "build", "graphviz_string", "find_dot", "render_svg", "write_svgs"]

#: picture name -> what it shows
DIAGRAMS = {
    "mountain_car_mmpc": "mountain car: plant + BLR estimator + MPC (paper Algorithm 1, θ1 = 1.3)",
    "race_mpcc_ground_truth": "race car: plant (120 Hz) + MPCC (30 Hz) with the true tires",
    "race_mpcc_learned": "race car: plant + MPCC fed by the learned TireForceEstimator (MMPC, E = 14)",
}


class DotNotFound(RuntimeError):
    """Graphviz's ``dot`` is not on PATH."""


def build(name: str):
    """The Drake diagram of picture ``name`` (one of :data:`DIAGRAMS`)."""
    if name not in DIAGRAMS:
        raise ValueError(f"unknown diagram {name!r}; choose one of {', '.join(DIAGRAMS)}")
    if name == "mountain_car_mmpc":
        model = feature_model_from_checkpoint(load_checkpoint(data_path(SHIPPED["mountain-car"]["mmpc"])))
        return build_mountain_car_diagram(1.3, model, learn=True).diagram
    track, tires = Track.paper(), base_tire_pair()
    if name == "race_mpcc_ground_truth":
        mpcc, alpha = make_controller("ground-truth", track, tires, solver="rti")
        return build_race_diagram(track, tires, mpcc, alpha).diagram
    model = feature_model_from_checkpoint(load_checkpoint(data_path(SHIPPED["race-car"]["mmpc"])))
    mpcc, alpha = make_controller("mmpc", track, tires, solver="rti", model=model)
    return build_race_diagram(track, tires, mpcc, alpha, tire_model=model).diagram


def graphviz_string(name: str, max_depth: int = 1) -> str:
    """Graphviz source of picture ``name``."""
    return build(name).GetGraphvizString(max_depth=max_depth)


def find_dot() -> str:
    """Path of ``dot``, or :class:`DotNotFound` with how to install it."""
    dot = shutil.which("dot")
    if dot is None:
        raise DotNotFound("Graphviz's `dot` is not on PATH; install Graphviz "
                          "(Debian/Ubuntu: apt-get install -y graphviz)")
    return dot


def render_svg(source: str, path) -> Path:
    """Render Graphviz ``source`` to the SVG file ``path`` with ``dot``."""
    dot, path = find_dot(), Path(path)
    r = subprocess.run([dot, "-Tsvg"], input=source, capture_output=True, text=True)
    if r.returncode != 0 or "<svg" not in r.stdout:
        raise RuntimeError(f"dot failed (exit {r.returncode}): {r.stderr.strip()[:500]}")
    return write_text_atomic(path, r.stdout)


def write_svgs(out_dir, names=None, max_depth: int = 1) -> list[Path]:
    """Render each picture (default: all) to ``out_dir/NAME.svg``."""
    find_dot()  # fail before building anything
    return [render_svg(graphviz_string(name, max_depth), Path(out_dir) / f"{name}.svg")
            for name in (names or DIAGRAMS)]
