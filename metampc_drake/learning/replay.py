"""Replay of logged tasks through the online regression (paper Algorithm 1 lines 8–12, without
the MPC): each task in time order from a checkpoint's prior, every prediction of y_k made from the
samples before k, then the update by :class:`~metampc_drake.learning.blr.MultiOutputBLR` (the
Drake estimator's update).  What ``metampc meta-test`` scores.  No Drake, no torch."""

from __future__ import annotations

import math

import numpy as np

from .blr import MultiOutputBLR

__all__ = ["ReplayResult", "replay"]


class ReplayResult:
    """One task's replay: ``mean``, ``var`` (n, D) the predictive of y made before each sample
    updated the estimate; ``y`` (n, D); ``rmse`` (all outputs pooled), ``coverage_2sigma`` (the
    fraction of the n·D samples with ``|y − mean| ≤ 2√var``), ``rmse_per_output`` (D,), ``log_score``
    (Σ log N(y | mean, var), the prequential log evidence)."""

    def __init__(self, label, y, mean, var):
        self.label = label
        self.y, self.mean, self.var = y, mean, var
        err = y - mean
        self.n = int(y.shape[0])
        self.rmse = float(np.sqrt(np.mean(err ** 2)))
        self.rmse_per_output = np.sqrt(np.mean(err ** 2, axis=0))
        self.coverage_2sigma = float(np.mean(np.abs(err) <= 2.0 * np.sqrt(var)))
        self.log_score = float(np.sum(-0.5 * (math.log(2 * math.pi) + np.log(var) + err ** 2 / var)))

    def as_dict(self) -> dict:
        return {"task": self.label, "n": self.n, "rmse": self.rmse, "coverage_2sigma": self.coverage_2sigma,
                "rmse_per_output": [float(v) for v in self.rmse_per_output], "log_score": self.log_score}


def replay(model, tasks, forgetting=1.0) -> list:
    """The online regression of each task in time order (paper Algorithm 1 lines 8–12, without
    the MPC): from ``model``'s prior, for k = 1..n predict y_k from the estimate of samples < k,
    then update with (Φ(x_k), y_k) by :class:`MultiOutputBLR` (the Drake estimator's update).

    ``model``: a :class:`~metampc_drake.learning.featuremap.FeatureModel` (its feature map, online
    prior and σ²). ``tasks``: ``[(X (n, d), Y (n, D)[, label])]`` or a
    :class:`~metampc_drake.learning.datasets.TaskDataset`. Returns one :class:`ReplayResult` each.
    """
    if hasattr(tasks, "tasks") and callable(tasks.tasks):
        tasks = tasks.tasks()
    out = []
    for i, task in enumerate(tasks):
        X = np.asarray(task[0], dtype=float)
        Y = np.asarray(task[1], dtype=float)
        X = X[:, None] if X.ndim == 1 else X
        Y = Y[:, None] if Y.ndim == 1 else Y
        if Y.shape[1] != model.output_dim or X.shape[0] != Y.shape[0]:
            raise ValueError(f"task {i}: X {X.shape} and Y {Y.shape} do not fit a model of "
                             f"{model.features.input_dim} inputs and {model.output_dim} outputs")
        Phi = model.features.batch(X)
        est = MultiOutputBLR.from_model(model, forgetting)
        mean, var = np.empty_like(Y), np.empty_like(Y)
        for k in range(Y.shape[0]):
            mean[k], var[k] = est.predict_y(Phi[k])
            est.update(Phi[k], Y[k])
        out.append(ReplayResult(task[2] if len(task) > 2 else str(i), Y, mean, var))
    return out
