"""The third system: swing-up and balance of Drake's own cart-pole under unknown payloads and friction.

Everything here is the generic learned-residual MPC (:mod:`metampc_drake.control.learned`) on the
``MultibodyPlant`` of Drake's model file (:mod:`metampc_drake.systems.cart_pole`):

* nominal model F: the model file's plant (``ToSymbolic``), RK4 at T = 0.1 s;
* residual: r = Φ(z)ᵀα for the two velocities, entering as x⁺ = F(x, u) + B_d r with
  B_d = [T/2·I; I] (an acceleration error held over the step moves the positions by T/2 of the
  velocity change), z = [sin θ, cos θ, ẋ/2, θ̇/8, u/u_max] (the cart's position does not matter);
* MPC: N = 20 stages (2 s), cost ‖x − x_up‖²_Q + ‖u‖²_R with x_up = [0, π, 0, 0], ``|u| ≤ 150`` N,
  ``|cart| ≤ 2`` m; SNOPT; process noise 0.02 on both velocities per step;
* tasks: 7 training tasks and 3 held-out ones (two inside the training ranges, one outside);
* the figure: the time to swing up and balance, the first t after which the pole stays within
  0.2 rad of upright to the end of the 8 s run (∞: it never settles), per held-out task over 10
  noise seeds, for nominal, MMPC, MMPC-GP, ALPaCA and the perfect-model MPC in the same configuration.
"""

from __future__ import annotations

import math
import time

import numpy as np

from ..builders.learned_mpc import build_learned_mpc_diagram
from ..control.learned import LearnedResidualMpc, NominalDynamics, QuadraticCost, ResidualModel
from ..learning.featuremap import FeatureModel
from ..systems.cart_pole import CartPoleTask, cart_pole_plant, task_context
from .learned_mpc import collect_task_data, simulate

__all__ = ["DT", "HORIZON", "U_MAX", "X_MAX", "COST", "NOISE_STD", "DURATION", "TRAIN_TASKS", "TEST_TASKS",
           "CONTROLLERS", "SPLIT", "feature_input", "oracle_alpha", "CartPoleSetup", "time_to_balance", "collect", "closed_loop",
           "evaluate", "summarize"]

DT = 0.1  #: control period and model step (s)
HORIZON = 20  #: MPC stages (2 s)
U_MAX = 150.0  #: the bound on ``|force|`` (N)
X_MAX = 2.0  #: the MPC's bound on ``|cart position|`` (m)
COST = QuadraticCost(Q=[1.0, 10.0, 0.01, 0.01], R=[1e-3], Qf=[10.0, 100.0, 1.0, 1.0], x_ref=[0.0, math.pi, 0.0, 0.0])
NOISE_STD = (0.0, 0.0, 0.02, 0.02)  #: process noise per step on [x, θ, ẋ, θ̇]
SOLVER_OPTIONS = {"snopt": {"Major optimality tolerance": 1e-4}, "ipopt": {"tol": 1e-6}}
DURATION = 8.0  #: s of one closed-loop run, from rest hanging down
UPRIGHT = 0.2  #: rad from upright that counts as balanced
#: cold starts of the first solve: constant pushes either way break the hanging pole's symmetry
COLD_STARTS = ([0.3 * U_MAX], [-0.3 * U_MAX])

TRAIN_TASKS = (
    CartPoleTask(0.0, 0.0, 0.0, 0.0),
    CartPoleTask(1.0, 0.6, 4.0, 0.05),
    CartPoleTask(2.0, 0.2, 1.0, 0.20),
    CartPoleTask(3.0, 1.0, 2.5, 0.10),
    CartPoleTask(4.0, 0.4, 5.0, 0.15),
    CartPoleTask(5.0, 0.8, 0.5, 0.0),
    CartPoleTask(2.5, 0.5, 3.0, 0.12),
)
#: held-out: two inside the training ranges, one outside every range
TEST_TASKS = (
    CartPoleTask(1.5, 0.3, 1.5, 0.05),
    CartPoleTask(4.5, 0.9, 4.5, 0.18),
    CartPoleTask(8.0, 1.5, 8.0, 0.30),
)
#: initial states of the data-collection episodes (each task runs all of them): at rest, and two
#: pairs of mirror images (x, θ, ẋ, θ̇) -> (−x, −θ, −ẋ, −θ̇), so that the data hold swings either
#: way (the cart-pole is symmetric; from one side only, the basis has no data for the other)
COLLECT_X0 = ((0.0, 0.0, 0.0, 0.0), (0.5, 0.3, -0.5, 0.0), (-0.5, -0.3, 0.5, 0.0), (0.0, 0.6, 0.0, -1.0),
              (0.0, -0.6, 0.0, 1.0))
COLLECT_DURATION = 5.0
CONTROLLERS = ("nominal", "mmpc", "mmpc-gp", "alpaca", "perfect")
#: the oracle split of MMPC's error: its basis with α fixed at the best fit to the task's own data,
#: and at the prior mean (``evaluate``)
SPLIT = ("mmpc-oracle", "mmpc-prior")
INPUT_NAMES = ("sin_theta", "cos_theta", "cart_velocity/2", "pole_rate/8", "force/u_max")
OUTPUT_NAMES = ("cart_velocity_residual", "pole_rate_residual")


def feature_input(x, u):
    """z = g(x, u): [sin θ, cos θ, ẋ/2, θ̇/8, u/u_max], each of about unit spread (any scalar type)."""
    return np.array([np.sin(x[1]), np.cos(x[1]), x[2] / 2.0, x[3] / 8.0, u[0] / U_MAX], dtype=object)


#: where the two learned velocity residuals enter the state (module docstring)
BD = np.array([[DT / 2, 0.0], [0.0, DT / 2], [1.0, 0.0], [0.0, 1.0]])


class CartPoleSetup:
    """The plant, the nominal model and its residual structure, built once (the symbolic model
    compiles in about a second); perfect models per task are built on demand and kept."""

    def __init__(self, solver: str = "snopt"):
        self.plant = cart_pole_plant()
        self.solver = solver
        self.nominal = NominalDynamics.from_system(self.plant, DT)
        self.residual = ResidualModel(self.nominal, feature_input, BD)
        self._perfect = {}

    def perfect_dynamics(self, task: CartPoleTask) -> NominalDynamics:
        if task not in self._perfect:
            self._perfect[task] = NominalDynamics.from_system(self.plant, DT, context=task_context(self.plant, task))
        return self._perfect[task]

    def problem(self, model) -> LearnedResidualMpc:
        """The MPC of the module docstring over ``model`` (NominalDynamics or ResidualModel)."""
        return LearnedResidualMpc(model, COST, HORIZON, -U_MAX, U_MAX, x_min=[-X_MAX, -np.inf, -np.inf, -np.inf],
                                  x_max=[X_MAX, np.inf, np.inf, np.inf], solver=self.solver,
                                  cold_starts=COLD_STARTS, options=SOLVER_OPTIONS[self.solver])

    def controller(self, name: str, task: CartPoleTask, model: FeatureModel | None = None):
        """(problem, feature model or None) of controller ``name`` ∈ CONTROLLERS (or ``oracle``:
        the features with α fixed, see :func:`oracle_alpha`) on ``task``."""
        if name == "nominal":
            return self.problem(self.nominal), None
        if name == "perfect":
            return self.problem(self.perfect_dynamics(task)), None
        if model is None:
            raise ValueError(f"controller {name!r} needs its feature model")
        return self.problem(self.residual.with_features(model.features)), model


def oracle_alpha(model: FeatureModel, X, Y) -> np.ndarray:
    """The weights an oracle would use: the batch BLR posterior mean from the model's prior on a
    task's own data (X, Y), stacked (D·E).  An MPC with these α fixed shows what the basis can do
    when adaptation is perfect: what MMPC loses beyond it is the online adaptation's."""
    from ..learning import blr
    Phi = model.features.batch(X)
    return np.concatenate([blr.batch_posterior(model.prior_mean[d], model.prior_cov[d], model.noise_var[d],
                                               Phi, Y[:, d])[0] for d in range(model.output_dim)])


def time_to_balance(x, dt: float = DT, tolerance: float = UPRIGHT) -> float:
    """The first t_k after which ``|θ − π|`` (wrapped) ≤ ``tolerance`` to the end; ∞ if the last state
    is not upright."""
    theta = np.asarray(x)[:, 1]
    off = np.abs(np.angle(np.exp(1j * (theta - math.pi)))) > tolerance
    if off[-1]:
        return math.inf
    last_off = np.flatnonzero(off)
    return 0.0 if last_off.size == 0 else float((last_off[-1] + 1) * dt)


def collect(setup: CartPoleSetup, tasks=TRAIN_TASKS, *, seed: int = 0, out=None):
    """Task data of the perfect-model MPC on each task (paper Algorithm 1 line 1), as measurements
    of the nominal model's residual (``experiments.learned_mpc.collect_task_data``): a TaskDataset
    whose task ids are the indices into ``tasks``."""
    contexts = [task_context(setup.plant, task) for task in tasks]
    return collect_task_data(setup.plant, contexts,
                             lambda i, _: setup.problem(setup.perfect_dynamics(tasks[i])), setup.residual,
                             duration=COLLECT_DURATION, x0s=COLLECT_X0, seed=seed, noise_std=NOISE_STD,
                             input_names=INPUT_NAMES, output_names=OUTPUT_NAMES, out=out)


def closed_loop(setup: CartPoleSetup, name: str, task: CartPoleTask, seed: int, model: FeatureModel | None = None,
                duration: float = DURATION, log_plans: bool = False, alpha=None) -> dict:
    """One swing-up run of controller ``name`` on ``task`` from rest hanging down: the logs and
    figures.  ``alpha``: fixed weights instead of online learning (``name`` then names the
    basis, e.g. an oracle's; :func:`oracle_alpha`)."""
    problem, fm = setup.controller(name, task, model)
    bundle = build_learned_mpc_diagram(setup.plant, problem, fm, plant_context=task_context(setup.plant, task),
                                       x0=np.zeros(4), noise_std=NOISE_STD, log_plans=log_plans,
                                       learn=alpha is None, alpha=alpha)
    t0 = time.perf_counter()
    run = simulate(bundle, duration, seed)
    run["wall_s"] = time.perf_counter() - t0
    stats = run["solve_stats"]
    Q, R = np.diag(COST.Q), np.diag(COST.R)
    dx = run["x"] - np.asarray(COST.x_ref)
    run.update(controller=name if alpha is None else f"{name} (alpha fixed)", task=task.as_dict(), time_to_balance=time_to_balance(run["x"]),
               cost=float(np.einsum("ki,ij,kj->", dx[1:], Q, dx[1:]) + np.einsum("ki,ij,kj->", run["u"], R, run["u"])),
               max_cart=float(np.abs(run["x"][:, 0]).max()), failures=int(stats[-1, 2]),
               solve_ms=stats[:, 0].copy())
    return run


def evaluate(setup: CartPoleSetup, models: dict, tasks=TEST_TASKS, seeds=range(10), controllers=CONTROLLERS,
             progress=None, oracle_data=None) -> dict:
    """Closed-loop figures of every controller on every task and seed (``models``: method ->
    FeatureModel).  The oracle split of MMPC's error (:data:`SPLIT`): ``mmpc-oracle`` fixes α at
    :func:`oracle_alpha` of each task's ``oracle_data[i]`` = (X, Y) (what the basis can do),
    ``mmpc-prior`` at the prior mean (no adaptation)."""
    rows = []
    for ti, task in enumerate(tasks):
        for name in controllers:
            base, alpha = name, None
            if name in SPLIT:
                base, model = "mmpc", models["mmpc"]
                alpha = (model.prior_mean.ravel() if name == "mmpc-prior"
                         else oracle_alpha(model, *oracle_data[ti]))
            for seed in seeds:
                run = closed_loop(setup, base, task, int(seed), models.get(base), alpha=alpha)
                rows.append({"task": ti, "controller": name, "seed": int(seed),
                             "time_to_balance": run["time_to_balance"], "cost": run["cost"],
                             "max_cart": run["max_cart"], "failures": run["failures"],
                             "solve_ms_median": float(np.median(run["solve_ms"])),
                             "solve_ms_p99": float(np.percentile(run["solve_ms"], 99)), "wall_s": run["wall_s"]})
                if progress is not None:
                    progress(rows[-1])
    return {"tasks": [task.as_dict() for task in tasks], "rows": rows, "dt": DT}


def summarize(result: dict) -> dict:
    """Per task and controller: median [quartiles] of the time to balance, balanced runs, median
    cost, and the ratio of MMPC's median time to the perfect model's."""
    out = []
    for ti, task in enumerate(result["tasks"]):
        entry = {"task": ti, **task, "controllers": {}}
        for name in dict.fromkeys(r["controller"] for r in result["rows"]):
            rows = [r for r in result["rows"] if r["task"] == ti and r["controller"] == name]
            if not rows:
                continue
            t = np.array([r["time_to_balance"] for r in rows])
            with np.errstate(invalid="ignore"):  # ∞ − ∞ between two runs that never balance: ∞
                q1, median, q3 = np.nan_to_num(np.percentile(t, [25, 50, 75]), nan=math.inf)
            entry["controllers"][name] = {
                "runs": len(rows), "balanced": int(np.isfinite(t).sum()),
                "time_median": float(median), "time_q1": float(q1), "time_q3": float(q3),
                "cost_median": float(np.median([r["cost"] for r in rows])),
                "failures": int(sum(r["failures"] for r in rows)),
                "solve_ms_median": float(np.median([r["solve_ms_median"] for r in rows]))}
        out.append(entry)
    return {"tasks": out}
