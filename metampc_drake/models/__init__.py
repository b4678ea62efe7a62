"""Plain numpy/scipy models: the two systems, their tires, tracks and polylines (their compiled
twins: :mod:`metampc_drake.compiled`)."""
