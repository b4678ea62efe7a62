"""Diagram builders, one module per diagram: :mod:`~metampc_drake.builders.mountain_car` (paper §4.1) and :mod:`~metampc_drake.builders.race`
(§4.2); :func:`.simulator.make_simulator` seeds and initializes a Simulator of either."""

from .mountain_car import MountainCarDiagram, build_mountain_car_diagram, mountain_car_observation, perfect_model
from .race import RACE_CONTROL_DT, RACE_PLANT_DT, RaceDiagram, build_race_diagram
from .simulator import make_simulator

__all__ = ["make_simulator", "MountainCarDiagram", "build_mountain_car_diagram", "mountain_car_observation",
           "perfect_model", "RaceDiagram", "build_race_diagram", "RACE_PLANT_DT", "RACE_CONTROL_DT"]
