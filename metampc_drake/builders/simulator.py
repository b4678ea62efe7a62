"""A seeded, initialized Simulator of a diagram."""

from __future__ import annotations

from pydrake.common import RandomGenerator
from pydrake.systems.analysis import Simulator


def make_simulator(diagram, seed: int):
    """A Simulator of ``diagram`` whose random sources are seeded by ``seed``, initialized.

    Returns ``(simulator, context)``; the same seed gives bit-identical runs.
    """
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.SetRandomContext(context, RandomGenerator(seed))
    simulator.Initialize()
    return simulator, context
