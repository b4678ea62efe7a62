"""The known Pacejka tire basis as a feature map (paper §4.2): ``φ(s) = sin(C atan(B s))`` with
α = D is the true tire, which makes the MPCC of these features the ground-truth controller.
"""

from __future__ import annotations

import numpy as np

from ..models.tires import PacejkaTire, TirePair
from .featuremap import FeatureMap

__all__ = ["PacejkaFeatures", "pacejka_alpha", "feature_tire"]


class PacejkaFeatures(FeatureMap):
    """Known Pacejka basis ``φ(s) = [sin(C atan(B s))]`` (E = 1): ``φ(s)·D`` is
    :class:`~metampc_drake.models.tires.PacejkaTire` ``(B, C, D)``.

    Works on float, AutoDiffXd and Expression inputs like the other feature maps, and has the
    vectorized slip derivative :meth:`batch_derivative` that the MPCC's model uses.
    """

    kind = "pacejka"

    def __init__(self, B: float, C: float):
        self.B = float(B)
        self.C = float(C)
        self.input_dim = 1
        self.num_features = 1
        self._unit = PacejkaTire(self.B, self.C, 1.0)  # the curve itself lives in models.tires

    def _eval(self, x):
        return np.array([self._unit(x[0])])

    def _batch(self, X):
        return self._unit(X)

    def batch_derivative(self, X) -> np.ndarray:
        """``dφ/ds`` at the slips ``X`` (N,) or (N, 1) -> (N, 1)."""
        return self._unit.derivative(np.asarray(X, dtype=float).reshape(-1, 1))

    @classmethod
    def of(cls, tire: PacejkaTire) -> "PacejkaFeatures":
        return cls(tire.B, tire.C)


def pacejka_alpha(tires: TirePair) -> np.ndarray:
    """α = [D_f, D_r] of the ground-truth MPCC for ``tires``."""
    return np.array([tires.front.D, tires.rear.D], dtype=float)


def feature_tire(features: FeatureMap, alpha_part):
    """The callable ``s ↦ Φ(s)ᵀα`` (float arrays), e.g. to feed ``race_car.rk4_step``."""
    a = np.asarray(alpha_part, dtype=float)

    def tire(s):
        s = np.asarray(s, dtype=float)
        return (features.batch(s.reshape(-1)) @ a).reshape(s.shape)

    return tire
