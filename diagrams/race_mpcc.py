"""Simulate the race diagram (RaceCarPlant at 120 Hz + MPCC at 30 Hz) with perfect tire knowledge.

    python diagrams/race_mpcc.py [--track orca_track.json] [--solver rti] [--seconds 8] [--graphviz out.dot]

Builds the diagram with ``builders.build_race_diagram``, simulates it with Drake's Simulator and
prints the laps driven and the controller's solve statistics.
"""

import argparse

import numpy as np
from metampc_drake.builders import build_race_diagram, make_simulator
from metampc_drake.control.mpcc import ground_truth_mpcc
from metampc_drake.models.tires import base_tire_pair
from metampc_drake.models.track import Track


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--track", help="ORCA-format track JSON (default: the paper's track)")
    parser.add_argument("--solver", choices=("snopt", "ipopt", "rti"), default="rti")
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--graphviz", help="write the diagram's Graphviz source here")
    args = parser.parse_args()

    track = Track.from_orca_json(args.track) if args.track else Track.paper()
    tires = base_tire_pair()
    mpcc, alpha = ground_truth_mpcc(track, tires, solver=args.solver)
    bundle = build_race_diagram(track, tires, mpcc, alpha)
    if args.graphviz:
        with open(args.graphviz, "w") as f:
            f.write(bundle.diagram.GetGraphvizString())
    simulator, context = make_simulator(bundle.diagram, args.seed)
    simulator.AdvanceTo(args.seconds)
    progress = bundle.loggers["progress"].FindLog(context).data()
    stats = bundle.loggers["solve_stats"].FindLog(context).data()
    print(f"{track.name}: {progress[1, -1] / track.length:.2f} laps in {args.seconds:g} s; "
          f"solve ms median {np.median(stats[0, 1:]):.1f}, failures {int(stats[2, -1])}")


if __name__ == "__main__":
    main()
