"""metampc_drake: meta-learning MPC with finite-dimensional GP approximations, as Drake systems."""

__version__ = "0.1.0"
