"""Meta-training at real-log sizes (issue 36): synthetic task data of the shape of a vehicle's logged
residual force (3 training tasks x 15,000 samples, 11 inputs, 3 outputs), the wall time of
``metampc meta-train --data`` for each method, and ``metampc meta-test`` on held-out tasks against
both baselines.

The synthetic residual (seeded): inputs x(t) are smooth random signals (a sum of 6 sinusoids of
random frequency and phase per input, plus a small AR(1) noise), of spreads from 0.005 to 0.92
(log-spaced over the 11 inputs, as in the issue's log). With u = x/spread, output d of task m is

    y_d = Σ_k A_dk θ_mk g_k(u) + b_md·u_7 + w_d,   w_d ~ N(0, 0.05²)

with g_1 = sin(u_0 + 0.5u_1), g_2 = u_2u_3/(1 + u_2²), g_3 = exp(−u_4²/2), g_4 = tanh(u_5 − u_6);
inputs 8..10 do not enter (ARD should ignore them). The task parameters θ_m (4,) and b_m (3,) are
drawn from N(1, 0.3²) and N(0, 0.3²); A (3 x 4) is fixed. Held-out tasks come from the same
distribution, one with θ scaled by 1.6 (outside the training range).

    python benchmarks/own_data.py --out /tmp/own [--methods mmpc,mmpc-gp,alpaca] [--n 15000]

writes train.npz, test.npz, one checkpoint and one meta-test JSON per method, and timing.json
(wall and CPU seconds of each ``meta-train --data``, the load average before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

D_IN, D_OUT = 11, 3
SPREADS = np.geomspace(0.005, 0.92, D_IN)
A = np.array([[1.0, 0.5, -0.8, 0.3], [-0.4, 1.0, 0.6, -0.7], [0.7, -0.6, 0.4, 1.0]])


def inputs(n: int, rng) -> np.ndarray:
    t = np.arange(n) * 0.01
    x = np.zeros((n, D_IN))
    for j in range(D_IN):
        f = rng.uniform(0.05, 2.0, 6)
        ph = rng.uniform(0, 2 * np.pi, 6)
        x[:, j] = np.sin(2 * np.pi * f[None, :] * t[:, None] + ph).sum(1) / np.sqrt(3)
        e = rng.normal(size=n) * 0.05
        ar = np.zeros(n)
        for i in range(1, n):
            ar[i] = 0.95 * ar[i - 1] + e[i]
        x[:, j] += ar
    return x * SPREADS


def residual(x: np.ndarray, theta, b) -> np.ndarray:
    u = x / SPREADS
    g = np.stack([np.sin(u[:, 0] + 0.5 * u[:, 1]), u[:, 2] * u[:, 3] / (1 + u[:, 2] ** 2),
                  np.exp(-0.5 * u[:, 4] ** 2), np.tanh(u[:, 5] - u[:, 6])], 1)
    return (g * theta) @ A.T + u[:, 7:8] * b


def make_tasks(n: int, count: int, seed: int, outside: bool = False, noise_free: bool = False):
    """(x, y, task) of ``count`` tasks of n samples; with ``noise_free`` also the residual f without
    the noise (the floor: a perfect model's online RMSE is the noise's)."""
    rng = np.random.default_rng(seed)
    xs, ys, ids, fs = [], [], [], []
    for m in range(count):
        theta = rng.normal(1.0, 0.3, 4)
        b = rng.normal(0.0, 0.3, 3)
        if outside and m == count - 1:
            theta = 1.6 * theta
        x = inputs(n, rng)
        xs.append(x)
        fs.append(residual(x, theta, b))
        ys.append(fs[-1] + 0.05 * rng.normal(size=(n, D_OUT)))
        ids.append(np.full(n, m))
    out = np.vstack(xs), np.vstack(ys), np.concatenate(ids)
    return out + (np.vstack(fs),) if noise_free else out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--methods", default="mmpc,mmpc-gp,alpaca")
    p.add_argument("--n", type=int, default=15000, help="samples per task")
    p.add_argument("--test-tasks", type=int, default=4)
    p.add_argument("--features", type=int, default=32)
    p.add_argument("--reuse-data", action="store_true", help="keep train.npz / test.npz already in --out")
    p.add_argument("--json", metavar="PATH", help="also write the timings here (always: OUT/timing.json)")
    args = p.parse_args(argv)
    from metampc_drake.learning.datasets import make_dataset, save_dataset
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [f"x{j}" for j in range(D_IN)]
    if not (args.reuse_data and (out / "train.npz").exists() and (out / "test.npz").exists()):
        x, y, task = make_tasks(args.n, 3, seed=0)
        save_dataset(make_dataset(x, y, task, input_names=names, output_names=["F0", "F1", "F2"]), out / "train.npz")
        x, y, task = make_tasks(args.n, args.test_tasks, seed=1, outside=True)
        save_dataset(make_dataset(x, y, task, input_names=names, output_names=["F0", "F1", "F2"]),
                     out / "test.npz")
    _, y, task, f = make_tasks(args.n, args.test_tasks, seed=1, outside=True, noise_free=True)
    floor = [float(np.sqrt(np.mean((y[task == m] - f[task == m]) ** 2))) for m in range(args.test_tasks)]
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    timing = {"load_before": os.getloadavg(), "n": args.n, "features": args.features, "methods": {},
              "floor_rmse": floor, "floor_mean": float(np.mean(floor))}
    for method in [m.strip() for m in args.methods.split(",") if m.strip()]:
        ckpt = out / f"{method}.pt"
        cmd = [sys.executable, "-m", "metampc_drake", "meta-train", "--data", str(out / "train.npz"), "--method",
               method, "--features", str(args.features), "--out", str(ckpt), "--quiet",
               "--json", str(out / f"{method}_train.json")]
        t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run(cmd, check=True, env=env)
        wall = time.perf_counter() - t0
        c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
        cmd = [sys.executable, "-m", "metampc_drake", "meta-test", "--checkpoint", str(ckpt), "--data",
               str(out / "test.npz"), "--json", str(out / f"{method}_test.json")]
        subprocess.run(cmd, check=True, env=env)
        test = json.loads((out / f"{method}_test.json").read_text())
        train = json.loads((out / f"{method}_train.json").read_text())
        timing["methods"][method] = {"meta_train_wall_s": wall, "meta_train_cpu_s": cpu, "steps": train["steps"],
                                     "stopped": train["stopped"], "meta_test_mean": test["mean"],
                                     "meta_test_tasks": test["tasks"],
                                     "load_after": os.getloadavg()}
        print(f"{method}: meta-train {wall:.1f} s wall, {cpu:.1f} s CPU, {train['steps']} steps; meta-test mean RMSE {test['mean']['rmse']:.4f} "
              f"(zero {test['mean']['baseline_zero_rmse']:.4f}, linear {test['mean']['baseline_linear_rmse']:.4f})",
              flush=True)
    print(f"floor (the noise: a perfect model's online RMSE) per test task {', '.join(f'{v:.4f}' for v in floor)}")
    for path in [out / "timing.json"] + ([Path(args.json)] if args.json else []):
        path.write_text(json.dumps(timing, indent=2) + "\n")


if __name__ == "__main__":
    main()
