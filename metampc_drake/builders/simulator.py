"""A seeded, initialized Simulator of a diagram."""

from __future__ import annotations

import numbers

from pydrake.common import RandomGenerator
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import Diagram

#: Drake's RandomGenerator is a 32-bit Mersenne twister: seeds are in [0, 2**32) (a larger one
#: would wrap round to a smaller one and repeat its noise)
SEED_LIMIT = 2 ** 32


def make_simulator(diagram, seed: int):
    """A Simulator of ``diagram`` whose random sources are seeded by ``seed`` (an integer in
    [0, 2**32)), initialized.

    Returns ``(simulator, context)``; the same seed gives bit-identical runs.
    """
    if not isinstance(diagram, Diagram):
        raise TypeError(f"make_simulator: diagram must be a pydrake Diagram, got {type(diagram).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"make_simulator: seed must be an integer, got {type(seed).__name__}")
    if not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"make_simulator: seed must be in [0, 2**32) (Drake's 32-bit random generator), got {seed}")
    seed = int(seed)
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    diagram.SetRandomContext(context, RandomGenerator(seed))
    simulator.Initialize()
    return simulator, context
