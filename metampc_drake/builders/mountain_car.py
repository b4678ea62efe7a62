"""The mountain-car diagram (paper §4.1): plant, BLR estimator, MPC, loggers.

Timeline of the mountain-car diagram within each period Ts (all systems discrete, period Ts):

    t = k·Ts          plant       x_k → x_{k+1} with the held input u_k
    t = k·Ts + Ts/3   estimator   y_k = v_{k+1} − v_k − Ts·θ2·u_k at p_k → BLR update
    t = k·Ts + 2Ts/3  controller  MPC from x_{k+1} with the updated α → u_{k+1}

plus initialization events (controller: u_0 from x_0; estimator: remember x_0).  This is Algorithm
1 of the paper without a one-step delay, and the loggers (which sample just before the updates at
t = k·Ts) record aligned triples (x_k, u_k, α_k), α_k being the estimate u_k was computed with.
"""

from __future__ import annotations

from dataclasses import dataclass

from pydrake.common import RandomDistribution
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput, RandomSource

from ..control.mountain_car_mpc import MountainCarMpc
from ..learning.featuremap import CosineFeatures, FeatureModel
from ..models import mountain_car as mc
from ..systems.blr_estimator import BlrEstimator
from ..systems.mountain_car import MountainCarPlant
from ..systems.mpc_controller import MpcController


def mountain_car_observation(x_prev, u_prev, x):
    """Estimator measurement for the mountain car: feature input p_k, residual y_k (§4.1)."""
    return x_prev[:1], [mc.residual_from_transition(x_prev, u_prev[0], x)]


def perfect_model(theta1: float) -> FeatureModel:
    """The true residual as a feature model: cosine basis ω = 3 with α = θ1 known exactly."""
    return FeatureModel(CosineFeatures(3.0, mc.TS), [[theta1]], [[[1e-12]]], [mc.NOISE_STD**2],
                        meta={"method": "perfect-model"})


@dataclass
class MountainCarDiagram:
    diagram: object
    plant: MountainCarPlant
    controller: MpcController
    estimator: BlrEstimator | None
    loggers: dict  #: name -> VectorLogSink, each sampled every Ts


def build_mountain_car_diagram(theta1: float, model: FeatureModel, *, learn: bool = True,
                               horizon: int = 40, solver: str = "snopt", noise: bool = True,
                               forgetting: float = 1.0, change_test=None) -> MountainCarDiagram:
    """Plant + MPC (+ BLR estimator when ``learn``, with ``forgetting`` and ``change_test`` as
    :class:`BlrEstimator` takes them) + process noise + loggers.

    ``learn=False`` runs the MPC with α fixed at the model's prior mean (with ``perfect_model``
    this is the nominal perfect-knowledge MPC that collects the meta-training data).
    """
    Ts = mc.TS
    builder = DiagramBuilder()
    plant = builder.AddNamedSystem("plant", MountainCarPlant(theta1, Ts, offset=0.0))
    problem = MountainCarMpc(model.features, horizon=horizon, solver=solver)
    controller = builder.AddNamedSystem("mpc", MpcController(problem, Ts, offset=2 * Ts / 3))
    builder.Connect(plant.GetOutputPort("state"), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("control"), plant.GetInputPort("u"))
    loggers = {}
    estimator = None
    if learn:
        estimator = builder.AddNamedSystem(
            "estimator", BlrEstimator(model, mountain_car_observation, 2, 1, Ts, offset=Ts / 3,
                                      forgetting=forgetting, change_test=change_test))
        builder.Connect(plant.GetOutputPort("state"), estimator.GetInputPort("state"))
        builder.Connect(controller.GetOutputPort("control"), estimator.GetInputPort("control"))
        builder.Connect(estimator.GetOutputPort("alpha_mean"), controller.GetInputPort("alpha"))
        loggers["alpha_mean"] = LogVectorOutput(estimator.GetOutputPort("alpha_mean"), builder, Ts)
        loggers["alpha_cov"] = LogVectorOutput(estimator.GetOutputPort("alpha_cov"), builder, Ts)
        loggers["estimator_stats"] = LogVectorOutput(estimator.GetOutputPort("estimator_stats"), builder, Ts)
    else:
        alpha = builder.AddNamedSystem("alpha", ConstantVectorSource(model.prior_mean[0]))
        builder.Connect(alpha.get_output_port(), controller.GetInputPort("alpha"))
    if noise:
        source = builder.AddNamedSystem("process_noise", RandomSource(RandomDistribution.kGaussian, 1, Ts))
        builder.Connect(source.get_output_port(), plant.GetInputPort("process_noise"))
    loggers["state"] = LogVectorOutput(plant.GetOutputPort("state"), builder, Ts)
    loggers["u"] = LogVectorOutput(controller.GetOutputPort("control"), builder, Ts)
    loggers["solve_stats"] = LogVectorOutput(controller.GetOutputPort("solve_stats"), builder, Ts)
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name("mountain_car_mmpc" if learn else "mountain_car_mpc")
    return MountainCarDiagram(diagram, plant, controller, estimator, loggers)


# ----------------------------------------------------------------------------- race car

#: rates of the paper's ROS set-up: car model 120 Hz, controller 30 Hz
