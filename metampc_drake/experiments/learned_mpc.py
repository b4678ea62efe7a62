"""Runs of a learned-residual MPC diagram on a user's plant, and task data collected from them.

:func:`simulate` advances a :class:`~metampc_drake.builders.learned_mpc.LearnedMpcDiagram` and
returns its logged signals aligned at t_k = k·T; :func:`collect_task_data` runs the user's plant
under a controller across tasks and turns each run into residual measurements of the nominal
model, (z_k, y_k) = (g(x_k, u_k), B_d⁺(x_{k+1} − F(x_k, u_k))), in the task-dataset format
(``learning.datasets``: ``x``, ``y``, ``task``, ``t``, ``input_names``, ``output_names``).
"""

from __future__ import annotations

import numpy as np

from ..builders.simulator import make_simulator
from ..learning.datasets import TaskDataset, make_dataset, save_dataset

__all__ = ["simulate", "collect_task_data"]


def simulate(bundle, duration: float, seed: int, stop=None) -> dict:
    """Simulate ``bundle`` for ``duration`` seconds (noise seed ``seed``); the logs as arrays.

    ``x`` (K+1, nx) holds x_0..x_K, ``u`` (K, nu) and the other logs (K, ·) the values of step k;
    ``t`` (K+1,).  ``stop(k, x)``, if given, ends the run after step k when it returns True.
    """
    period = bundle.plant.period
    K = int(round(duration / period))
    simulator, context = make_simulator(bundle.diagram, seed)
    plant_context = bundle.plant.GetMyContextFromRoot(context)
    state = bundle.plant.GetOutputPort("state")
    for k in range(K):
        simulator.AdvanceTo((k + 1) * period)
        if stop is not None and stop(k + 1, state.Eval(plant_context)):
            K = k + 1
            break
    logs = {name: logger.FindLog(context) for name, logger in bundle.loggers.items()}
    x = logs["state"].data().T
    out = {"t": logs["state"].sample_times()[:K + 1], "x": x[:K + 1], "seed": int(seed)}
    for name, log in logs.items():
        if name != "state":
            out[name] = log.data().T[:K]
    return out


def collect_task_data(plant, task_contexts, controller_for, residual_model, *, duration: float, x0s,
                      seed: int = 0, noise_std=None, input_names=None, output_names=None,
                      out=None) -> TaskDataset:
    """Run ``plant`` under a controller on every task and return (and with ``out`` write, atomically)
    the residual measurements as a :class:`~metampc_drake.learning.datasets.TaskDataset` (module
    docstring; task ids 0, 1, … in the order of ``task_contexts``).

    ``task_contexts``: one context of ``plant`` per task (its parameters are the task);
    ``controller_for(i, context)``: the MPC problem that drives task i (e.g. its perfect-model MPC,
    as the paper collects its data); ``x0s``: the initial states of the episodes every task runs,
    each ``duration`` seconds, concatenated in time order (episode j of task i: noise seed
    ``seed + i·len(x0s) + j``).  Measurements are of ``residual_model``'s nominal model.
    """
    from ..builders.learned_mpc import build_learned_mpc_diagram

    xs, ys, ids, ts = [], [], [], []
    x0s = [np.asarray(x0, dtype=float) for x0 in x0s]
    for i, context in enumerate(task_contexts):
        problem = controller_for(i, context)
        t0 = 0.0
        for j, x0 in enumerate(x0s):
            bundle = build_learned_mpc_diagram(plant, problem, plant_context=context, x0=x0, noise_std=noise_std)
            run = simulate(bundle, duration, seed + i * len(x0s) + j)
            Z, Y = residual_model.measurements(run["x"], run["u"])
            xs.append(Z)
            ys.append(Y)
            ids.append(np.full(len(Y), i, dtype=np.int64))
            ts.append(t0 + run["t"][:-1])
            t0 += run["t"][-1]
    data = make_dataset(np.concatenate(xs), np.concatenate(ys), np.concatenate(ids), np.concatenate(ts),
                        input_names, output_names, source=str(out or ""))
    if out is not None:
        save_dataset(data, out)
    return data
