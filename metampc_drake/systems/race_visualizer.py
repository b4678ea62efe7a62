"""Meshcat view of the race: track, car and the MPCC's predicted horizon (a Drake LeafSystem).

Scene (paths under ``/<prefix>``, drawn at initialization):

* ``track/surface``: the track surface (triangles between the inner and outer boundary);
* ``track/inner``, ``track/outer``, ``track/centre``: boundary and centre lines;
* ``car``: a box oriented by the yaw ψ of the plant state, moved at every publish;
* ``horizon/<k>``: the predicted horizon as a line strip of N segments.  Each segment is a unit
  line along x placed by a rigid transform and stretched by the ``scale`` property, because a
  Meshcat recording animates transforms and properties only (not geometry), so this way the
  horizon is animated in a recorded replay too.

Publishing is periodic (default 30 Hz, the controller's rate) and forwards ``time_in_recording``,
so a recording started by the caller (:func:`start_recording`) captures the race, and
:func:`save_html` writes it as a self-contained HTML replay.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pydrake.geometry import Box, Meshcat, Rgba
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from ..files import write_text_atomic

__all__ = ["RaceVisualizer", "horizon_segments", "start_recording", "publish_recording", "save_html", "COLORS", "CAR_SIZE"]

#: colours of the scene (the HTML test looks for them)
COLORS = {
    "surface": Rgba(0.30, 0.30, 0.32, 1.0),
    "boundary": Rgba(0.95, 0.95, 0.95, 1.0),
    "centre": Rgba(0.95, 0.80, 0.10, 1.0),
    "car": Rgba(0.90, 0.10, 0.10, 1.0),
    "horizon": Rgba(0.10, 0.85, 0.20, 1.0),
}
#: box of the 1:43 car (m): length, width, height
CAR_SIZE = (0.10, 0.05, 0.025)
NX = 6  #: plant state [X, Y, psi, v_x, v_y, omega]
_MIN_SCALE = 1e-6  # a zero scale would make the segment's transform singular


def _xyz(points2d, z):
    p = np.asarray(points2d, dtype=float)
    return np.vstack([p[:, 0], p[:, 1], np.full(len(p), z)])


def _closed(points2d):
    return np.vstack([points2d, points2d[:1]])


def horizon_segments(points2d):
    """Start points (N, 2), headings (N,) and lengths (N,) of the polyline through ``points2d``
    (N+1, 2): segment k is the unit x-line turned by heading k, scaled by length k, moved to start k."""
    p = np.asarray(points2d, dtype=float)
    d = np.diff(p, axis=0)
    return p[:-1], np.arctan2(d[:, 1], d[:, 0]), np.hypot(d[:, 0], d[:, 1])


class RaceVisualizer(LeafSystem):
    """Input ports ``state`` (6) and ``predicted_states`` ((N+1)·6, row-major as
    ``MpcController`` outputs it); publishes the scene to ``meshcat`` every ``period`` s."""

    def __init__(self, meshcat: Meshcat, track, horizon: int, *, period: float = 1.0 / 30.0,
                 prefix: str = "race", car_size=CAR_SIZE):
        super().__init__()
        if not isinstance(meshcat, Meshcat):
            raise TypeError(f"meshcat must be a pydrake.geometry.Meshcat, got {type(meshcat).__name__}")
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
        if not (period > 0 and math.isfinite(period)):
            raise ValueError(f"period must be positive, got {period!r}")
        self.meshcat = meshcat
        self.track = track
        self.N = int(horizon)
        self.prefix = "/" + prefix.strip("/")
        self.car_size = tuple(float(v) for v in car_size)
        self.DeclareVectorInputPort("state", NX)
        self.DeclareVectorInputPort("predicted_states", (self.N + 1) * NX)
        self.DeclareInitializationPublishEvent(self._draw_scene)
        self.DeclarePeriodicPublishEvent(period, 0.0, self._publish)

    def _path(self, *parts):
        return "/".join((self.prefix,) + parts)

    def _draw_scene(self, context):
        m, track = self.meshcat, self.track
        m.Delete(self.prefix)
        inner, outer = track.inner, track.outer
        n = len(inner)
        vertices = np.hstack([_xyz(inner, 0.0), _xyz(outer, 0.0)])
        i, j = np.arange(n), (np.arange(n) + 1) % n
        faces = np.hstack([np.vstack([i, n + i, j]), np.vstack([n + i, n + j, j])]).astype(np.int32)
        m.SetTriangleMesh(self._path("track", "surface"), vertices, faces, COLORS["surface"])
        for name, points, color in (("inner", inner, "boundary"), ("outer", outer, "boundary"),
                                    ("centre", track.centre, "centre")):
            m.SetLine(self._path("track", name), _xyz(_closed(points), 0.002), 2.0, COLORS[color])
        length, width, height = self.car_size
        m.SetObject(self._path("car"), Box(length, width, height), COLORS["car"])
        unit = np.array([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])
        for k in range(self.N):
            m.SetLine(self._path("horizon", str(k)), unit, 3.0, COLORS["horizon"])
        lo = np.minimum(inner.min(axis=0), outer.min(axis=0))
        hi = np.maximum(inner.max(axis=0), outer.max(axis=0))
        centre, extent = (lo + hi) / 2, float(np.max(hi - lo))
        m.SetProperty("/Grid", "visible", False)
        m.SetProperty("/Axes", "visible", False)
        m.SetCameraPose([centre[0], centre[1] - 0.35 * extent, 1.1 * extent], [centre[0], centre[1], 0.0])
        self._publish(context)

    def _publish(self, context):
        m, t = self.meshcat, context.get_time()
        x = self.get_input_port(0).Eval(context)
        m.SetSimulationTime(t)
        if np.isfinite(x[:3]).all():
            m.SetTransform(self._path("car"), RigidTransform(RotationMatrix.MakeZRotation(x[2]),
                                                             [x[0], x[1], self.car_size[2] / 2]), t)
        plan = self.get_input_port(1).Eval(context).reshape(self.N + 1, NX)
        starts, yaws, lengths = horizon_segments(plan[:, :2])
        for k in np.flatnonzero(np.isfinite(yaws) & np.isfinite(lengths)):
            path = self._path("horizon", str(k))
            m.SetTransform(path, RigidTransform(RotationMatrix.MakeZRotation(yaws[k]),
                                                [starts[k, 0], starts[k, 1], 0.004]), t)
            m.SetProperty(path, "scale", [max(float(lengths[k]), _MIN_SCALE), 1.0, 1.0], t)


def start_recording(meshcat: Meshcat, frames_per_second: float = 64.0) -> None:
    """Start recording ``meshcat`` (call before the simulation; published live as well)."""
    meshcat.StartRecording(frames_per_second, True)


def publish_recording(meshcat: Meshcat) -> None:
    """Stop the recording and send it to the viewer as an animation (the replay)."""
    meshcat.StopRecording()
    meshcat.PublishRecording()


def save_html(meshcat: Meshcat, path) -> Path:
    """Publish the recording and write the scene with its replay as a self-contained HTML file."""
    path = Path(path)
    publish_recording(meshcat)
    return write_text_atomic(path, meshcat.StaticHtml())
