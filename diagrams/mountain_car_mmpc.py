"""Simulate the mountain-car MMPC diagram (plant + BLR estimator + MPC) on one slope.

    python diagrams/mountain_car_mmpc.py --theta1 1.3 [--checkpoint CKPT] [--seed 0] [--graphviz out.dot]

Builds the diagram with ``builders.build_mountain_car_diagram``, simulates it with Drake's
Simulator and prints the logged trajectory summary.
"""

import argparse

import numpy as np
from metampc_drake.builders import build_mountain_car_diagram, make_simulator
from metampc_drake.data import SHIPPED, data_path
from metampc_drake.learning.checkpoint import feature_model_from_checkpoint, load_checkpoint
from metampc_drake.models import mountain_car as mc


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--theta1", type=float, default=1.3)
    parser.add_argument("--checkpoint", default=str(data_path(SHIPPED["mountain-car"]["mmpc"])))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=10.0, help="simulated seconds")
    parser.add_argument("--graphviz", help="write the diagram's Graphviz source here")
    args = parser.parse_args()

    model = feature_model_from_checkpoint(load_checkpoint(args.checkpoint))
    bundle = build_mountain_car_diagram(args.theta1, model, learn=True)
    if args.graphviz:
        with open(args.graphviz, "w") as f:
            f.write(bundle.diagram.GetGraphvizString())
    simulator, context = make_simulator(bundle.diagram, args.seed)
    simulator.AdvanceTo(args.duration)
    x = bundle.loggers["state"].FindLog(context).data()
    reached = np.flatnonzero(x[0] >= mc.P_GOAL)
    print(f"theta1 = {args.theta1}: max p = {x[0].max():.3f}; goal p >= {mc.P_GOAL:.4f} "
          + (f"reached after {reached[0]} steps" if reached.size else "not reached"))
    print("final alpha mean:", bundle.loggers["alpha_mean"].FindLog(context).data()[:, -1])


if __name__ == "__main__":
    main()
