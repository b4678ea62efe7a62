"""The Meshcat race view (systems.race_visualizer, build_race_diagram(meshcat=...), metampc race
--meshcat-html): horizon geometry, ports and bad arguments, that visualizing leaves the race
unchanged, and that the saved HTML replay is self-contained and renders in headless Chromium
(skipped when Chromium is not installed; CI installs Debian's ``chromium``).

Races here are short ground-truth RTI runs (1–1.5 s simulated).
"""

import os
import re
import shutil
import signal
import subprocess

import numpy as np
import pytest
from pydrake.geometry import Meshcat

from metampc_drake.builders import build_race_diagram
from metampc_drake.cli import main
from metampc_drake.experiments import race as exp
from metampc_drake.models.race_car import PAPER_PARAMS
from metampc_drake.models.tires import base_tire_pair
from metampc_drake.models.track import Track
from metampc_drake.systems.race_visualizer import (RaceVisualizer, horizon_segments, save_html,
                                                   start_recording)

CHROMIUM = next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (apt-get install -y chromium)")


@pytest.fixture(scope="module")
def track():
    return Track.paper()


@pytest.fixture(scope="module")
def meshcat():
    return Meshcat()


def short_race(track, meshcat=None, seconds=1.0, horizon=None):
    tires = base_tire_pair(PAPER_PARAMS)
    mpcc, alpha = exp.make_controller("ground-truth", track, tires, solver="rti",
                                      **({} if horizon is None else {"horizon": horizon}))
    run = exp.simulate_race(track, tires, mpcc, alpha, laps=1, seed=3, time_limit=seconds, meshcat=meshcat)
    return mpcc, run


def test_horizon_segments_rebuild_the_polyline():
    rng = np.random.default_rng(0)
    points = np.cumsum(rng.normal(size=(26, 2)), axis=0)
    starts, yaws, lengths = horizon_segments(points)
    assert starts.shape == (25, 2) and yaws.shape == lengths.shape == (25,)
    ends = starts + lengths[:, None] * np.column_stack([np.cos(yaws), np.sin(yaws)])
    np.testing.assert_allclose(starts, points[:-1])
    np.testing.assert_allclose(ends, points[1:], atol=1e-12)
    assert np.all(lengths >= 0)


def test_visualizer_ports_and_bad_arguments(track, meshcat):
    vis = RaceVisualizer(meshcat, track, 12)
    assert vis.num_input_ports() == 2 and vis.num_output_ports() == 0
    assert vis.GetInputPort("state").size() == 6
    assert vis.GetInputPort("predicted_states").size() == 13 * 6
    for bad in (0, 2.5, "5", None):
        with pytest.raises(ValueError, match="horizon must be a positive integer"):
            RaceVisualizer(meshcat, track, bad)
    with pytest.raises(ValueError, match="period"):
        RaceVisualizer(meshcat, track, 5, period=0.0)
    with pytest.raises(TypeError, match="Meshcat"):
        RaceVisualizer("http://localhost:7000", track, 5)


def test_builder_wires_the_visualizer(track, meshcat):
    tires = base_tire_pair(PAPER_PARAMS)
    mpcc, alpha = exp.make_controller("ground-truth", track, tires, solver="rti", horizon=10)
    d = build_race_diagram(track, tires, mpcc, alpha, meshcat=meshcat).diagram
    assert not build_race_diagram(track, tires, mpcc, alpha).diagram.HasSubsystemNamed("visualizer")
    vis = d.GetSubsystemByName("visualizer")
    assert isinstance(vis, RaceVisualizer) and vis.N == 10
    conns = {(dst.get_name(), dst.get_input_port(i).get_name()):
             (src.get_name(), src.get_output_port(o).get_name())
             for (dst, i), (src, o) in d.connection_map().items()}
    assert conns[("visualizer", "state")] == ("plant", "state")
    assert conns[("visualizer", "predicted_states")] == ("mpcc", "predicted_states")


def test_visualizing_leaves_the_race_unchanged_and_draws_the_scene(track, meshcat):
    mpcc, with_view = short_race(track, meshcat, seconds=1.0, horizon=10)
    _, without = short_race(track, None, seconds=1.0, horizon=10)
    for key in ("state", "u", "progress", "t"):
        np.testing.assert_array_equal(with_view[key], without[key])
    for path in ("track/surface", "track/inner", "track/outer", "track/centre", "car",
                 *(f"horizon/{k}" for k in range(mpcc.N))):
        assert meshcat.HasPath(f"/race/{path}"), path
    assert not meshcat.HasPath(f"/race/horizon/{mpcc.N}")


# ----------------------------------------------------------------------------- HTML replay

def screenshot(html_path, png_path, profile, attempts=2):
    """Render ``html_path`` in headless Chromium, network blocked; returns the RGB image (H, W, 3).

    ``--timeout`` caps the page load (15 s: a loaded 2-core machine needs more than 5) before the screenshot; ``--virtual-time-budget``
    hung about one run in six here (the viewer draws on every animation frame).  A run that
    hangs anyway is killed and retried once.
    """
    import matplotlib.image
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", "--disable-quic", "--no-first-run", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--host-resolver-rules=MAP * ~NOTFOUND",
           "--window-size=1024,768", "--timeout=15000", f"--screenshot={png_path}"]
    stderr = ""
    for _ in range(attempts):
        shutil.rmtree(profile, ignore_errors=True)
        proc = subprocess.Popen(cmd + [f"--user-data-dir={profile}", html_path.resolve().as_uri()],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True, start_new_session=True)
        try:
            _, stderr = proc.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # chromium and its helpers: the group we started
            _, stderr = proc.communicate()
        if png_path.exists():
            return matplotlib.image.imread(png_path)[..., :3]
    pytest.fail(f"chromium wrote no screenshot in {attempts} attempts: {stderr[-2000:]}")


def colour_counts(image):
    """Pixels of the scene's car (red), horizon (green) and centre line (yellow)."""
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return {"car": int(np.sum((r > 0.6) & (g < 0.4) & (b < 0.4))),
            "horizon": int(np.sum((g > 0.55) & (g - r > 0.2) & (g - b > 0.2))),
            "centre": int(np.sum((r > 0.6) & (g > 0.5) & (b < 0.35)))}


def assert_self_contained(html):
    assert "<html" in html and "MeshCat.Viewer" in html
    assert not re.search(r"<script[^>]*\ssrc=", html), "external script"
    assert not re.search(r"<link[^>]*\shref=", html), "external stylesheet"


@pytest.mark.slow
@needs_chromium
def test_html_replay_renders_in_headless_chromium(track, tmp_path):
    meshcat = Meshcat()
    start_recording(meshcat)
    short_race(track, meshcat, seconds=1.5)
    html = save_html(meshcat, tmp_path / "replay" / "race.html")
    assert_self_contained(html.read_text())
    image = screenshot(html, tmp_path / "race.png", tmp_path / "profile")
    counts = colour_counts(image)
    assert counts["car"] >= 10 and counts["horizon"] >= 50 and counts["centre"] >= 300, counts
    quantized = np.unique((image * 15).round().reshape(-1, 3), axis=0)
    assert len(quantized) >= 20, len(quantized)

    # control: the same detectors find nothing in an empty scene (background only)
    empty = Meshcat()
    for path in ("/Grid", "/Axes"):
        empty.SetProperty(path, "visible", False)
    blank = tmp_path / "empty.html"
    blank.write_text(empty.StaticHtml())
    assert colour_counts(screenshot(blank, tmp_path / "empty.png", tmp_path / "profile2")) == \
        {"car": 0, "horizon": 0, "centre": 0}


@pytest.mark.slow
def test_cli_meshcat_html(tmp_path, capsys):
    out = tmp_path / "race.html"
    code = main(["race", "--controller", "ground-truth", "--solver", "rti", "--laps", "1", "--set", "mpcc.horizon=12",
                 "--meshcat-html", str(out), "--json", str(tmp_path / "race.json"),
                 "--plot", str(tmp_path / "race.png")])
    assert code == 0
    assert f"wrote {out}" in capsys.readouterr().out
    assert_self_contained(out.read_text())


def test_cli_meshcat_html_to_a_directory_exits_2(tmp_path, capsys):
    assert main(["race", "--controller", "ground-truth", "--meshcat-html", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--meshcat-html" in err and "is a directory" in err
