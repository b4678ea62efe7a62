"""A windowed χ² test on the BLR's innovations: has the task changed? (docs/method.md, "Changing
tasks").

Before each sample is assimilated its normalized innovation ``ν_k² = (y_k − φ_kᵀμ)² / (σ² +
φ_kᵀΣφ_k)`` (:func:`metampc_drake.learning.blr.normalized_innovation`) is χ²₁ under the BLR's own model
and independent of the earlier ones, so the sum over the last W samples is χ²_W. A sum above its
(1 − p) quantile says the recent samples are not the task the data so far describe: the estimator
then drops its data (back to the meta-learned prior) and learns the new task from the next
samples, while between changes it keeps all its data (no forgetting, no jitter of the estimate).
``p`` is the false-alarm probability of one test under the model.

The window state is a flat vector ``[ν²_1, …, ν²_W, count]`` (``count``: samples since the last
reset, at most W), so a Drake LeafSystem can hold it as discrete state.  No Drake, no torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.stats import chi2

__all__ = ["ChangeTest"]


@dataclass(frozen=True)
class ChangeTest:
    """The test over ``window`` samples at false-alarm probability ``false_alarm`` per test."""

    window: int = 6
    false_alarm: float = 1e-3

    def __post_init__(self):
        if not (isinstance(self.window, (int, np.integer)) and not isinstance(self.window, bool)
                and 1 <= self.window <= 1000):
            raise ValueError(f"change test window must be an integer in 1..1000, got {self.window!r}")
        if not (isinstance(self.false_alarm, (int, float)) and 0.0 < self.false_alarm < 1.0):
            raise ValueError(f"change test false-alarm probability must be in (0, 1), got {self.false_alarm!r}")

    @cached_property
    def threshold(self) -> float:
        """The (1 − p) quantile of χ²_W."""
        return float(chi2.isf(self.false_alarm, self.window))

    @property
    def state_size(self) -> int:
        return self.window + 1

    def initial_state(self) -> np.ndarray:
        return np.zeros(self.state_size)

    def push(self, state, nis: float) -> tuple[np.ndarray, bool]:
        """Add one normalized innovation; returns (the new state, whether the test fires).  The
        test runs once W samples are in the window; when it fires the window starts empty."""
        s = np.asarray(state, dtype=float).reshape(-1)
        W = self.window
        if s.size != W + 1:
            raise ValueError(f"change test state must have {W + 1} entries, got {s.size}")
        if not (math.isfinite(nis) and nis >= 0.0):
            raise ValueError(f"normalized innovation must be finite and ≥ 0, got {nis!r}")
        out = np.empty(W + 1)
        out[:W - 1], out[W - 1] = s[1:W], nis
        out[W] = min(s[W] + 1.0, W)
        if out[W] >= W and float(np.sum(out[:W])) > self.threshold:
            return self.initial_state(), True
        return out, False

    def as_dict(self) -> dict:
        return {"window": int(self.window), "false_alarm": float(self.false_alarm)}
