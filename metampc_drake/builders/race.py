"""The race diagram (paper §4.2): plant at 120 Hz, MPCC at 30 Hz, process noise, the tire
estimator of a learning controller, loggers, an optional Meshcat visualizer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput, RandomSource

from ..models.race_car import PAPER_PARAMS, CarParams
from ..models.tires import GripSchedule, TirePair
from ..models.track import Track
from ..systems.mpc_controller import MpcController
from ..systems.race_car import GripScaledWeights, RaceCarPlant
from ..systems.race_visualizer import RaceVisualizer
from ..systems.tire_estimator import TireForceEstimator


RACE_PLANT_DT = 1.0 / 120.0
RACE_CONTROL_DT = 1.0 / 30.0


@dataclass
class RaceDiagram:
    diagram: object
    plant: object
    controller: MpcController
    loggers: dict  #: name -> VectorLogSink; plant signals at 120 Hz, controller signals at 30 Hz
    estimator: object = None  #: TireForceEstimator of a learning controller, else None


def _check_race_arguments(track, tires, mpcc, alpha, grip, params, forgetting):
    """TypeError/ValueError naming the argument of :func:`build_race_diagram` that cannot be used."""
    for name, value, kind in (("track", track, Track), ("tires", tires, TirePair)):
        if not isinstance(value, kind):
            raise TypeError(f"build_race_diagram: {name} must be a {kind.__name__}, got {type(value).__name__}")
    for name, value, kind in (("grip", grip, GripSchedule), ("params", params, CarParams)):
        if value is not None and not isinstance(value, kind):
            raise TypeError(f"build_race_diagram: {name} must be a {kind.__name__} or None, got {type(value).__name__}")
    missing = [a for a in ("num_vars", "nx", "nu", "num_features", "N", "solve", "shift") if not hasattr(mpcc, a)]
    if missing:
        raise TypeError(f"build_race_diagram: mpcc must be an MPCC problem (control.mpcc.Mpcc), got "
                        f"{type(mpcc).__name__} without {', '.join(missing)}")
    a = np.asarray(alpha)
    if a.dtype.kind not in "iuf" or a.size != mpcc.num_features or not np.isfinite(a).all():
        raise ValueError(f"build_race_diagram: alpha must hold the MPCC's {mpcc.num_features} finite tire weights, "
                         f"got {a.size} of dtype {a.dtype}")
    if not (isinstance(forgetting, (int, float)) and 0.0 < forgetting <= 1.0):
        raise ValueError(f"build_race_diagram: forgetting must be in (0, 1], got {forgetting!r}")


def build_race_diagram(track, tires, mpcc, alpha, *, grip=None, params=None, noise: bool = True,
                       noise_std=None, tire_model=None, forgetting: float = 1.0, change_test=None,
                       grip_aware: bool = False, meshcat=None, full_logs: bool = True) -> RaceDiagram:
    """Race-car plant (120 Hz) + MPCC controller (30 Hz) + process noise + loggers.

    ``mpcc`` is a problem object of the controller protocol (``control.mpcc.Mpcc``) whose tire
    features are fed the fixed weights ``alpha`` (ground truth: the true Pacejka pair; nominal:
    the base tire).  Timeline: the plant steps at k/120 s; the controller solves at
    j/30 + 1/180 s from the state the plant has just produced, and its input is applied from the
    plant's next step on (no extra delay), so the loggers (sampling just before the updates at
    their period) see aligned pairs (x_k, u_k).  ``grip_aware`` (fixed weights only): the
    weights are scaled by the grip factor at the plant's progress (:class:`GripScaledWeights`),
    the ground truth that knows the changing grip.  With a ``pydrake.geometry.Meshcat``, a
    ``RaceVisualizer`` named "visualizer" shows the plant state and the MPCC's predicted horizon.
    ``full_logs=False`` leaves out the loggers of the true tire signals, the tire estimate and the
    plans, which only plots and the grip and planned-force figures read (Monte Carlo scores do not).
    """
    _check_race_arguments(track, tires, mpcc, alpha, grip, params, forgetting)
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", RaceCarPlant(
        track, params or PAPER_PARAMS, tires=tires, grip=grip, time_step=RACE_PLANT_DT, offset=0.0,
        noise_std=noise_std))
    controller = builder.AddNamedSystem("mpcc", MpcController(mpcc, RACE_CONTROL_DT,
                                                              offset=RACE_PLANT_DT * 2 / 3))
    builder.Connect(plant.GetOutputPort("state"), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("control"), plant.GetInputPort("u"))
    estimator = None
    if tire_model is None and grip_aware and grip is not None:
        weights = builder.AddNamedSystem("alpha", GripScaledWeights(alpha, grip, track.length))
        builder.Connect(plant.GetOutputPort("progress"), weights.get_input_port())
        builder.Connect(weights.get_output_port(), controller.GetInputPort("alpha"))
    elif tire_model is None:
        weights = builder.AddNamedSystem("alpha", ConstantVectorSource(np.asarray(alpha, dtype=float)))
        builder.Connect(weights.get_output_port(), controller.GetInputPort("alpha"))
    else:  # Algorithm 1: the tire weights come from the online BLR, updated at 120 Hz
        estimator = builder.AddNamedSystem("estimator", TireForceEstimator(
            tire_model, params or PAPER_PARAMS, period=RACE_PLANT_DT, offset=RACE_PLANT_DT / 3,
            forgetting=forgetting, change_test=change_test))
        builder.Connect(plant.GetOutputPort("state"), estimator.GetInputPort("state"))
        builder.Connect(controller.GetOutputPort("control"), estimator.GetInputPort("control"))
        builder.Connect(estimator.GetOutputPort("alpha_mean"), controller.GetInputPort("alpha"))
        if controller.HasInputPort("alpha_cov"):  # a cautious MPCC: the posterior covariance too
            builder.Connect(estimator.GetOutputPort("alpha_cov"), controller.GetInputPort("alpha_cov"))
    if noise:
        source = builder.AddNamedSystem(
            "process_noise", RandomSource(RandomDistribution.kGaussian, 3, RACE_PLANT_DT))
        builder.Connect(source.get_output_port(), plant.GetInputPort("process_noise"))
    if meshcat is not None:
        visualizer = builder.AddNamedSystem("visualizer", RaceVisualizer(
            meshcat, track, mpcc.N, period=RACE_CONTROL_DT))
        builder.Connect(plant.GetOutputPort("state"), visualizer.GetInputPort("state"))
        builder.Connect(controller.GetOutputPort("predicted_states"), visualizer.GetInputPort("predicted_states"))
    loggers = {
        "state": LogVectorOutput(plant.GetOutputPort("state"), builder, RACE_PLANT_DT),
        "progress": LogVectorOutput(plant.GetOutputPort("progress"), builder, RACE_PLANT_DT),
        "u": LogVectorOutput(controller.GetOutputPort("control"), builder, RACE_PLANT_DT),
        "solve_stats": LogVectorOutput(controller.GetOutputPort("solve_stats"), builder, RACE_CONTROL_DT),
    }
    if full_logs:
        loggers["tire"] = LogVectorOutput(plant.GetOutputPort("tire"), builder, RACE_PLANT_DT)
    if estimator is not None:
        loggers["estimator_stats"] = LogVectorOutput(estimator.GetOutputPort("estimator_stats"), builder,
                                                     RACE_CONTROL_DT)
    if estimator is not None and full_logs:
        loggers["alpha_mean"] = LogVectorOutput(estimator.GetOutputPort("alpha_mean"), builder, RACE_CONTROL_DT)
        # the plans of a learning controller: where its model is asked for forces
        loggers["plan"] = LogVectorOutput(controller.GetOutputPort("plan"), builder, RACE_CONTROL_DT)
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name("race_mpcc")
    return RaceDiagram(diagram, plant, controller, loggers, estimator)
