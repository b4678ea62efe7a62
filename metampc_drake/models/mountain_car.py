"""Mountain-car dynamics (paper §4.1), plain numpy; evaluates on float, AutoDiffXd or Expression::

    p⁺ = p + Ts·v
    v⁺ = v − Ts·cos(3p)·θ1 + Ts·u·θ2 + w,      w ~ N(0, σ_w²)

θ1 is the slope (the task), θ2 the actuator gain.  The residual the method learns is ::

    y = v⁺ − v − Ts·u·θ2 = −Ts·cos(3p)·θ1 + w,

linear in θ1 with the known basis φ(p) = −Ts·cos(3p).
"""

from __future__ import annotations

import numpy as np

TS = 0.2  #: sampling time [s]
THETA2 = 0.3  #: actuator gain θ2
NOISE_STD = 0.001  #: process-noise standard deviation σ_w on v
P0, V0 = -0.5, 0.0  #: start state
P_GOAL = np.pi / 6  #: the hill's crest (height ∝ sin(3p)); "past the top" means p ≥ P_GOAL
P_MIN = -1.2  #: left wall of the classic mountain car, a state bound of the MPC
U_MAX = 1.0  #: ``|u| ≤ U_MAX``
TRAIN_THETA1 = (0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6)
TEST_THETA1 = (0.65, 0.9, 1.3)


def true_residual(p, theta1, Ts=TS):
    """Noise-free residual f(p) = −Ts·cos(3p)·θ1 (paper §4.1)."""
    return -Ts * np.cos(3.0 * p) * theta1


def step(x, u, residual, w=0.0, Ts=TS, theta2=THETA2):
    """One step x⁺ = g(x, u) with the velocity residual given as a number (or expression)."""
    p, v = x[0], x[1]
    return np.array([p + Ts * v, v + Ts * u * theta2 + residual + w])


def residual_from_transition(x, u, x_next, Ts=TS, theta2=THETA2):
    """Measured residual y = v⁺ − v − Ts·u·θ2 from two consecutive states (paper §4.1)."""
    return x_next[1] - x[1] - Ts * u * theta2
