"""The compiled layer: numba twins of numpy paths (the plant, the MPCC's model and track, the tire
BLR, the QP's assembly and the Riccati interior point).  Importing a module of this package imports
numba."""
