"""The diagram of a learned-residual MPC on a user's plant: plant, BLR estimator, MPC, loggers.

Timeline within each control period T (all systems discrete, the mountain car's; paper
Algorithm 1 without a one-step delay):

    t = k·T          plant       x_k → x_{k+1} with the held input u_k (+ process noise)
    t = k·T + T/3    estimator   (z_k, y_k) = observe(x_k, u_k, x_{k+1}) → BLR update of α
    t = k·T + 2T/3   controller  MPC from x_{k+1} with the updated α → u_{k+1}

The loggers sample at t = k·T, before that instant's updates, so they record aligned triples
(x_k, u_k, α_k), α_k being the estimate u_k was computed with.  Process noise comes from Drake's
``RandomSource``, seeded through ``make_simulator(diagram, seed)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common import RandomDistribution
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput, RandomSource

from ..learning.featuremap import FeatureModel
from ..systems.blr_estimator import BlrEstimator
from ..systems.mpc_controller import MpcController
from ..systems.sampled_plant import SampledPlant

__all__ = ["LearnedMpcDiagram", "build_learned_mpc_diagram"]


@dataclass
class LearnedMpcDiagram:
    diagram: object
    plant: SampledPlant
    controller: MpcController
    estimator: BlrEstimator | None
    loggers: dict  #: name -> VectorLogSink, each sampled every control period


def build_learned_mpc_diagram(plant, problem, feature_model: FeatureModel | None = None, observe=None, *,
                              plant_context=None, input_port=None, x0=None, noise_std=None, learn: bool = True,
                              alpha=None, forgetting: float = 1.0, change_test=None,
                              log_plans: bool = False) -> LearnedMpcDiagram:
    """Plant + MPC ``problem`` (+ BLR estimator over ``feature_model`` when ``learn``) + loggers.

    ``plant``: the user's Drake system, sampled every ``problem.dt`` by a :class:`SampledPlant`
    (``plant_context``: its task parameters; ``input_port``; ``x0``; ``noise_std``: process noise
    per state) or a :class:`SampledPlant` itself.  ``observe(x_prev, u_prev, x) -> (z, y)``: the
    estimator's measurement (default: the problem's residual model's).  Without learning the MPC
    gets a constant ``alpha`` (default: the feature model's prior mean, else zeros).
    ``log_plans`` also logs every plan's predicted states.
    """
    period = float(problem.dt)
    builder = DiagramBuilder()
    if not isinstance(plant, SampledPlant):
        substeps = getattr(getattr(problem, "dynamics", None), "substeps", 1)
        plant = SampledPlant(plant, period, context=plant_context, input_port=input_port, substeps=substeps,
                             noise_std=noise_std, x0=x0)
    elif plant_context is not None or input_port is not None or x0 is not None or noise_std is not None:
        raise ValueError("plant_context, input_port, x0 and noise_std are for a plant the builder samples")
    if (plant.nx, plant.nu) != (problem.nx, problem.nu):
        raise ValueError(f"the plant has {plant.nx} states and {plant.nu} inputs, the MPC {problem.nx} and {problem.nu}")
    if not np.isclose(plant.period, period, rtol=1e-12, atol=0.0):
        raise ValueError(f"the plant steps every {plant.period:g} s, the MPC every {period:g} s")
    plant = builder.AddNamedSystem("plant", plant)
    controller = builder.AddNamedSystem("mpc", MpcController(problem, period, offset=2 * period / 3))
    builder.Connect(plant.GetOutputPort("state"), controller.GetInputPort("state"))
    builder.Connect(controller.GetOutputPort("control"), plant.GetInputPort("u"))
    loggers, estimator = {}, None
    if feature_model is not None and feature_model.output_dim * feature_model.num_features != problem.num_features:
        raise ValueError(f"the feature model has {feature_model.output_dim} x {feature_model.num_features} weights, "
                         f"the MPC takes {problem.num_features}")
    if learn and feature_model is not None:
        if observe is None:
            observe = problem.residual_model.observe
        estimator = builder.AddNamedSystem(
            "estimator", BlrEstimator(feature_model, observe, problem.nx, problem.nu, period, offset=period / 3,
                                      forgetting=forgetting, change_test=change_test))
        builder.Connect(plant.GetOutputPort("state"), estimator.GetInputPort("state"))
        builder.Connect(controller.GetOutputPort("control"), estimator.GetInputPort("control"))
        builder.Connect(estimator.GetOutputPort("alpha_mean"), controller.GetInputPort("alpha"))
        for name in ("alpha_mean", "alpha_cov", "estimator_stats"):
            loggers[name] = LogVectorOutput(estimator.GetOutputPort(name), builder, period)
    else:
        if alpha is None:
            alpha = (np.zeros(problem.num_features) if feature_model is None
                     else np.asarray(feature_model.prior_mean, dtype=float).reshape(-1))
        alpha = np.asarray(alpha, dtype=float).reshape(-1)
        if alpha.size != problem.num_features:
            raise ValueError(f"alpha has {alpha.size} entries, the MPC takes {problem.num_features}")
        source = builder.AddNamedSystem("alpha", ConstantVectorSource(alpha))
        builder.Connect(source.get_output_port(), controller.GetInputPort("alpha"))
    if plant.noise_std.any():
        noise = builder.AddNamedSystem("process_noise", RandomSource(RandomDistribution.kGaussian, plant.nx, period))
        builder.Connect(noise.get_output_port(), plant.GetInputPort("process_noise"))
    loggers["state"] = LogVectorOutput(plant.GetOutputPort("state"), builder, period)
    loggers["u"] = LogVectorOutput(controller.GetOutputPort("control"), builder, period)
    loggers["solve_stats"] = LogVectorOutput(controller.GetOutputPort("solve_stats"), builder, period)
    if log_plans:
        loggers["predicted_states"] = LogVectorOutput(controller.GetOutputPort("predicted_states"), builder, period)
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name("learned_mpc" if estimator is not None else "mpc")
    return LearnedMpcDiagram(diagram, plant, controller, estimator, loggers)
