"""Diagram pictures (metampc_drake.analysis.diagram_pictures, ``metampc diagrams``): the Graphviz source of
each diagram names every leaf system and port connection we expect (no ``dot`` needed), an SVG
renders when ``dot`` is installed, the committed pictures are there and linked, and a missing
``dot`` is a one-line error.
"""

import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from metampc_drake.analysis import diagram_pictures as pics
from metampc_drake.cli import main

# numpy flags "invalid value" when the mountain-car MPC multiplies pydrake symbolic Variables
pytestmark = pytest.mark.filterwarnings(
    "ignore:invalid value encountered:RuntimeWarning:metampc_drake.control.mountain_car_mpc")

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
needs_dot = pytest.mark.skipif(shutil.which("dot") is None, reason="Graphviz dot not installed "
                                                                  "(apt-get install -y graphviz)")


def loggers(**signals):
    return {(f"log_{name}", "data"): src for name, src in signals.items()}


#: per picture: leaf system name -> class (last dotted part), and (dst, input) -> (src, output)
EXPECTED = {
    "mountain_car_mmpc": (
        {"plant": "MountainCarPlant", "mpc": "MpcController", "estimator": "BlrEstimator",
         "process_noise": "RandomSource", **{f"log_{n}": "VectorLogSink" for n in (
             "alpha_mean", "alpha_cov", "estimator_stats", "state", "u", "solve_stats")}},
        {("mpc", "state"): ("plant", "state"), ("plant", "u"): ("mpc", "control"),
         ("estimator", "state"): ("plant", "state"), ("estimator", "control"): ("mpc", "control"),
         ("mpc", "alpha"): ("estimator", "alpha_mean"), ("plant", "process_noise"): ("process_noise", "output"),
         **loggers(alpha_mean=("estimator", "alpha_mean"), alpha_cov=("estimator", "alpha_cov"),
                   estimator_stats=("estimator", "estimator_stats"), state=("plant", "state"),
                   u=("mpc", "control"), solve_stats=("mpc", "solve_stats"))}),
    "race_mpcc_ground_truth": (
        {"plant": "RaceCarPlant", "mpcc": "MpcController", "alpha": "ConstantVectorSource",
         "process_noise": "RandomSource",
         **{f"log_{n}": "VectorLogSink" for n in ("state", "progress", "tire", "u", "solve_stats")}},
        {("mpcc", "state"): ("plant", "state"), ("mpcc", "alpha"): ("alpha", "y0"),
         ("plant", "u"): ("mpcc", "control"), ("plant", "process_noise"): ("process_noise", "output"),
         **loggers(state=("plant", "state"), progress=("plant", "progress"), tire=("plant", "tire"),
                   u=("mpcc", "control"), solve_stats=("mpcc", "solve_stats"))}),
    "race_mpcc_learned": (
        {"plant": "RaceCarPlant", "mpcc": "MpcController", "estimator": "TireForceEstimator",
         "process_noise": "RandomSource", **{f"log_{n}": "VectorLogSink" for n in (
             "state", "progress", "tire", "u", "solve_stats", "alpha_mean", "estimator_stats", "plan")}},
        {("mpcc", "state"): ("plant", "state"), ("plant", "u"): ("mpcc", "control"),
         ("estimator", "state"): ("plant", "state"), ("estimator", "control"): ("mpcc", "control"),
         ("mpcc", "alpha"): ("estimator", "alpha_mean"), ("plant", "process_noise"): ("process_noise", "output"),
         **loggers(state=("plant", "state"), progress=("plant", "progress"), tire=("plant", "tire"),
                   u=("mpcc", "control"), solve_stats=("mpcc", "solve_stats"),
                   alpha_mean=("estimator", "alpha_mean"), estimator_stats=("estimator", "estimator_stats"),
                   plan=("mpcc", "plan"))}),
}


def parse_graphviz(source):
    """Leaf systems {name: class} and connections {(dst, input): (src, output)} of Drake's dot."""
    nodes, ports = {}, {}
    for node, label in re.findall(r"(s\d+) \[shape=none, border=0, label=<(.*?)>\];", source, re.S):
        cls = re.search(r"<B>(.*?)</B>", label).group(1)
        name = re.search(r"name=(.*?)\s*</TD>", label, re.S).group(1)
        nodes[node] = (name, cls.rsplit(".", 1)[-1])
        for port, text in re.findall(r'<TD PORT="([uy]\d+)"[^>]*>([^<]+)</TD>', label):
            ports[node, port] = text
    edges = {}
    for src, out, dst, inp in re.findall(r"(s\d+):(y\d+):e -> (s\d+):(u\d+):w", source):
        edges[nodes[dst][0], ports[dst, inp]] = (nodes[src][0], ports[src, out])
    return dict(nodes.values()), edges


@pytest.fixture(scope="module")
def built():
    return {name: pics.build(name) for name in pics.DIAGRAMS}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_graphviz_names_every_system_and_connection(name, built):
    assert set(pics.DIAGRAMS) == set(EXPECTED)
    diagram = built[name]
    systems, connections = parse_graphviz(diagram.GetGraphvizString(max_depth=1))
    want_systems, want_connections = EXPECTED[name]
    assert systems == want_systems
    assert connections == want_connections
    # and the string shows all of the diagram's wiring, nothing more
    wired = {(dst.get_name(), dst.get_input_port(i).get_name()): (src.get_name(), src.get_output_port(o).get_name())
             for (dst, i), (src, o) in diagram.connection_map().items()}
    assert connections == wired


def test_unknown_diagram_is_refused():
    with pytest.raises(ValueError, match="unknown diagram 'race'; choose one of mountain_car_mmpc"):
        pics.build("race")


@pytest.mark.slow
@needs_dot
def test_render_svg(tmp_path, built):
    path = pics.render_svg(built["race_mpcc_learned"].GetGraphvizString(max_depth=1), tmp_path / "d" / "x.svg")
    root = ET.parse(path).getroot()
    assert root.tag.endswith("svg")
    texts = {t.text for t in root.iter() if t.tag.endswith("text") and t.text}
    for system in EXPECTED["race_mpcc_learned"][0]:
        assert f"name={system}" in texts, system
    with pytest.raises(RuntimeError, match="dot failed"):
        pics.render_svg("digraph { this is not dot", tmp_path / "bad.svg")
    assert not (tmp_path / "bad.svg").exists()


def test_committed_pictures_are_current_and_linked():
    page = (DOCS / "diagrams.md").read_text()
    for name, (systems, _) in EXPECTED.items():
        svg = DOCS / "diagrams" / f"{name}.svg"
        assert f"diagrams/{name}.svg" in page, name
        texts = {t.text for t in ET.parse(svg).getroot().iter() if t.tag.endswith("text") and t.text}
        assert {t[len("name="):] for t in texts if t.startswith("name=")} >= set(systems), name


def test_cli_without_dot_exits_5(tmp_path, monkeypatch, capsys):
    """Graphviz missing is the environment's failure (exit 5), one line."""
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    assert main(["diagrams", "--out", str(tmp_path / "out")]) == 5
    err = capsys.readouterr().err
    assert err.startswith("metampc diagrams: error: Graphviz's `dot` is not on PATH") and "apt-get install -y graphviz" in err
    assert err.count("\n") == 1
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_cli_help():
    r = subprocess.run([sys.executable, "-m", "metampc_drake", "diagrams", "--help"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("usage: metampc diagrams") and "--out" in r.stdout
