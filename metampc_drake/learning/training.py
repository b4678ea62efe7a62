"""Meta-training (paper Algorithm 1, "Meta-training (offline)"; docs/method.md) -> checkpoint dict.

Methods:

- ``"mmpc"``: SoR basis; maximize Σ_m ELBO_m over θ = {Z, ℓ, s², σ²} (Z initialized at quantiles, or
  with ``inducing_init="kmeans"`` at k-means centres of the inputs).
- ``"mmpc-gp"``: maximize Σ_m exact GP LML over {ℓ, s², σ²}; SoR basis with Z fixed at those points.
- ``"alpaca"``: neural basis (tanh MLP, ≈100× the MMPC parameter count), ALPaCA loss.
- ``"cosine"``: known basis −Ts·cos(ω p); maximize Σ_m ELBO_m over {ω, λ, σ²}.

Internally inputs are normalized (u = (x − mean)/scale; for SoR one scalar scale or, with
``input_scaling="per-dim"``, one per input; per-dim for neural, none for cosine) and outputs divided
by their RMS c_d, so one set of initial values and one Adam step size fit badly scaled data.

:data:`DATA_SETTINGS` (``metampc meta-train --data``) trains at real-log sizes: the minibatch ELBO
(:func:`~.objectives.mmpc_elbo_minibatch`), MMPC-GP on fresh row draws, ALPaCA on empty and
log-uniform contexts, stopping on held-out blocks of each task (:func:`holdout_split`), the prior's
spread and floor chosen by the leave-one-task-out evidence (:mod:`.priors`) and the linear meta-test
baseline (:mod:`.baselines`); docs/method.md.  The checkpoint describes everything in original units (the bases fold
their normalization into ``spec()``; α moments scale by c_d, σ² by c_d²); losses are reported in
original units too (−log p(y) shifts by N·Σ_d log c_d under y = c·y_norm).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import torch
from tqdm.auto import tqdm

from .bases import DTYPE, CosineBasis, MetaModel, NeuralBasis, SoRBasis, neural_param_count
from .checkpoint import make_checkpoint
from .baselines import fit_linear_baseline
from .objectives import (TaskBatch, alpaca_loss, alpaca_minibatch_loss, as_task_tensors, exact_gp_lml,
                         exact_gp_lml_subsets, holdout_log_density, mmpc_elbo, mmpc_elbo_minibatch,
                         task_posteriors)
from .posterior import blr_posterior
from .priors import choose_prior, rule_text, sufficient_stats, task_moments

METHODS = ("mmpc", "mmpc-gp", "alpaca", "cosine")
TASK_MOMENTS_RULE = (
    "task-moments: mean = average of the meta-training task posterior means mu_m; cov = spread^2 * sample "
    "covariance (ddof=1; 0 for one task) of the mu_m + average task posterior covariance Sigma_m "
    "+ 1e-9*(trace/E)*I, with spread = {spread:g}; per output dim, in original units")
ALPACA_RULE = "learned: N(alpha0, sigma^2 Lambda0^-1) (ALPaCA prior), per output dim, in original units"
HOLDOUT_RULE = ("each task's rows, in time order, cut into min({blocks}, N_m) contiguous blocks; round({fraction:g} x "
                "blocks) of them (at least 1) held out, chosen by numpy default_rng([{seed}, m]); every "
                "eval_every steps the held-out rows' mean log predictive density (BLR from the task's other rows) "
                "is scored; training stops after holdout_patience evaluations without a rise of holdout_tol "
                "and keeps the parameters of the best score")
MINIBATCH_RULE = ("per step and task a uniform draw of B rows without replacement (torch.randperm, the training "
                  "seed's generator); q_m the exact posterior of all rows, recomputed every posterior_every steps "
                  "and held fixed; (N_m/B) x the batch's expected log-likelihood and trace terms minus "
                  "KL(q_m || p): at a recomputation an unbiased estimate of the ELBO and of its gradient, in "
                  "between unbiased for ELBO(theta, q_m), a lower bound")
GP_SUBSAMPLE_RULE = ("per step and task a uniform draw of {points} rows without replacement (torch.randperm, "
                     "seed {seed}'s generator), sorted in time; the exact GP log marginal likelihood of those rows")
ALPACA_DRAW_RULE = ("per step and task: context size 0 with probability p_empty, else log-uniform on 1..H "
                    "(H = min(context_max, N - T)); a uniform draw of n + T rows, the first n the context, the "
                    "last T (test_points) scored")


def _split_tasks(tasks, task_labels):
    pairs, labels = [], []
    for i, t in enumerate(tasks):
        if len(t) not in (2, 3):
            raise ValueError("each task must be (X, Y) or (X, Y, label)")
        pairs.append((t[0], t[1]))
        lab = t[2] if len(t) == 3 else (task_labels[i] if task_labels is not None else str(i))
        if isinstance(lab, np.generic):
            lab = lab.item()
        labels.append(lab if isinstance(lab, (str, int, float)) and not isinstance(lab, bool) else str(lab))
    return as_task_tensors(pairs), labels


def inducing_quantiles(U: torch.Tensor, E: int, seed: int = 0) -> torch.Tensor:
    """E inducing inputs at the marginal quantiles (i + ½)/E of U (N, d).

    For d > 1 the quantile levels of dims 2..d are permuted (seeded), a Latin-hypercube layout over
    the marginals instead of E points on the diagonal.
    """
    levels = (np.arange(E) + 0.5) / E
    Un = U.detach().numpy()
    rng = np.random.default_rng(seed)
    cols = []
    for j in range(Un.shape[1]):
        lv = levels if j == 0 else rng.permutation(levels)
        cols.append(np.quantile(Un[:, j], lv))
    return torch.tensor(np.stack(cols, axis=1), dtype=DTYPE)


def inducing_kmeans(U: torch.Tensor, E: int, seed: int = 0, rows: int = 5000, iterations: int = 20) -> torch.Tensor:
    """E inducing inputs at k-means centres of the rows of U (N, d): k-means++ seeding and
    ``iterations`` Lloyd steps on a seeded draw of at most ``rows`` rows (numpy default_rng(seed)).
    In many dimensions the inputs of a log fill a thin set, which marginal quantiles miss; the
    centres lie on it, where the data are dense."""
    Un = U.detach().numpy()
    rng = np.random.default_rng(seed)
    if Un.shape[0] > rows:
        Un = Un[np.sort(rng.choice(Un.shape[0], rows, replace=False))]
    E = min(E, Un.shape[0])
    centres = [Un[int(rng.integers(Un.shape[0]))]]
    dist = ((Un - centres[0]) ** 2).sum(1)
    for _ in range(1, E):
        p = dist / dist.sum() if dist.sum() > 0 else None
        centres.append(Un[int(rng.choice(Un.shape[0], p=p))])
        dist = np.minimum(dist, ((Un - centres[-1]) ** 2).sum(1))
    C = np.array(centres)
    for _ in range(iterations):
        label = (((Un[:, None, :] - C[None]) ** 2).sum(-1)).argmin(1)
        for k in range(E):
            members = Un[label == k]
            if len(members):
                C[k] = members.mean(0)
    return torch.tensor(C, dtype=DTYPE)


def alpaca_hidden(input_dim: int, num_features: int, output_dim: int, target: int, layers: int = 2) -> list[int]:
    """Width h of ``layers`` equal tanh layers whose parameter count is closest to ``target``."""
    best = min(range(1, 4097), key=lambda h: abs(neural_param_count(input_dim, num_features, output_dim, [h] * layers) - target))
    return [best] * layers


@dataclass(frozen=True)
class TrainingSettings:
    """How a basis is meta-trained; the defaults are those of the shipped checkpoints.

    Initial values ``noise_var_init``, ``lengthscale_init``, ``outputscale_init``,
    ``prior_var_init`` are in the normalized units (data scaled to unit RMS output, unit-scale
    inputs); ``omega_init`` in original units.  Adam with step ``lr``; stops when the best loss
    has not improved by a relative ``tol`` for ``patience`` steps, or after ``max_steps``.
    ``prior_spread`` widens the between-task part of the online task-moments prior (std factor),
    ``prior_floor`` adds its floor (:mod:`.priors`); None chooses them.  With ``holdout`` > 0 the
    held-out score stops training instead (``HOLDOUT_RULE``).
    """

    num_features: int = 4  #: E (the cosine basis has 1)
    seed: int = 0
    system: str = "mountain-car"  #: recorded in the checkpoint
    Ts: float | None = None  #: sampling time of the cosine basis (None: 0.2 s for the mountain car)
    max_steps: int = 2000
    lr: float = 0.02
    patience: int = 100
    tol: float = 1e-6
    hidden: list | None = None  #: ALPaCA hidden widths (None: about alpaca_param_ratio x the MMPC count)
    jitter: float = 1e-8
    noise_var_init: float = 0.1
    lengthscale_init: float = 1.0
    outputscale_init: float = 1.0
    omega_init: float = 2.0
    prior_var_init: float = 1.0
    expectation: str = "analytic"  #: ELBO expectation: analytic or sampled (num_samples)
    num_samples: int = 16
    trace_term: bool = True  #: the SoR ELBO's trace term
    context_max: int | None = None  #: ALPaCA context size (None: all)
    shuffle_context: bool = False
    alpaca_layers: int = 2
    alpaca_param_ratio: float = 100.0
    standardize: bool = True  #: normalize inputs and outputs (module docstring)
    prior_spread: float | None = 4.0  #: None: chosen by the leave-one-task-out evidence (priors.py)
    prior_floor: float | None = 0.0  #: κ of the isotropic floor (priors.py); None: chosen likewise
    input_scaling: str = "scalar"  #: SoR input scale: "scalar" (one, isotropic) or "per-dim"
    inducing_init: str = "quantiles"  #: SoR Z: "quantiles" (inducing_quantiles) or "kmeans" (inducing_kmeans)
    ard: bool = False  #: SoR: one learned lengthscale per input dimension
    batch_size: int | None = None  #: MMPC: rows per task per step (None: all; the minibatch ELBO)
    posterior_every: int = 1  #: MMPC minibatch: steps between recomputations of the exact q_m
    gp_points: int | None = None  #: MMPC-GP: rows per task per step (None: all; a fresh seeded draw)
    alpaca_minibatch: bool = False  #: ALPaCA: a draw of rows per task (objectives.alpaca_minibatch_loss)
    alpaca_test_points: int = 128
    alpaca_p_empty: float = 0.25  #: probability of an empty context (the prior alone is scored)
    holdout: float = 0.0  #: fraction of each task's blocks held out for stopping (0: the plateau rule)
    holdout_blocks: int = 10
    eval_every: int = 20  #: steps between held-out evaluations
    holdout_patience: int = 10  #: evaluations without improvement before stopping
    holdout_tol: float = 1e-3  #: an improvement: the held-out mean log density rises by this (nats per value)
    linear_baseline: bool = False  #: fit the linear meta-test baseline into the checkpoint


#: the settings of ``metampc meta-train --data`` (a user's task dataset; docs/method.md): per-dimension
#: input scaling with one lengthscale per input, minibatches at real-log sizes, held-out stopping, the
#: prior's spread and floor chosen by the leave-one-task-out evidence, the linear baseline stored
DATA_SETTINGS = TrainingSettings(system="user", input_scaling="per-dim", ard=True, inducing_init="kmeans",
                                 batch_size=1000, posterior_every=4,
                                 gp_points=400, alpaca_minibatch=True, context_max=1000, holdout=0.2,
                                 prior_spread=None, prior_floor=None, linear_baseline=True, lr=0.03, max_steps=3000)


@dataclass
class _Scaling:
    """Input shift and scales (in the basis) and the output RMS ``c`` (module docstring)."""

    shift: torch.Tensor
    dim_std: torch.Tensor
    scalar_scale: float
    c: torch.Tensor


@dataclass
class _Objective:
    basis: object
    model: MetaModel
    loss_fn: object  #: generator -> loss (normalized units)
    name: str
    orig_shift: float  #: add to a normalized loss for the loss in original units
    info: dict
    report_fn: object = None  #: generator -> the reported loss (None: loss_fn)


def meta_train(tasks, method: str, settings: TrainingSettings | None = None, *, progress: bool = True,
               task_labels=None, **overrides) -> dict:
    """Meta-train a basis on ``tasks`` and return a checkpoint dict (see ``checkpoint.py``).

    ``tasks``: list of (X (N_m, d), Y (N_m,) or (N_m, D)) or (X, Y, label), numpy or torch.
    ``settings`` (default :class:`TrainingSettings`), with ``overrides`` of its fields by keyword.
    Bit-for-bit reproducible for a seed.
    """
    s = replace(settings or TrainingSettings(), **overrides)
    if s.prior_spread is not None and not s.prior_spread > 0:
        raise ValueError(f"prior_spread must be positive, got {s.prior_spread}")
    if s.prior_floor is not None and not s.prior_floor >= 0:
        raise ValueError(f"prior_floor must be non-negative, got {s.prior_floor}")
    if s.input_scaling not in ("scalar", "per-dim"):
        raise ValueError(f"input_scaling must be 'scalar' or 'per-dim', got {s.input_scaling!r}")
    if not 0.0 <= s.holdout < 1.0:
        raise ValueError(f"holdout must be in [0, 1), got {s.holdout}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    data, labels = _split_tasks(tasks, task_labels)
    if not data:
        raise ValueError("meta_train needs at least one task")
    d, D = data[0][0].shape[1], data[0][1].shape[1]
    for X, Y in data:
        if X.shape[1] != d or Y.shape[1] != D:
            raise ValueError("all tasks need the same input and output dimensions")
    E = int(s.num_features)
    if method == "cosine":
        if d != 1:
            raise ValueError(f"the cosine basis takes a 1-D input, got d={d}")
        E = 1
        if s.Ts is None:
            if s.system != "mountain-car":
                raise ValueError("the cosine basis needs Ts")
            s = replace(s, Ts=0.2)

    old_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _meta_train(data, labels, method, E, s, progress)
    finally:
        torch.set_num_threads(old_threads)


def _meta_train(data, labels, method: str, E: int, s: TrainingSettings, progress: bool) -> dict:
    t0 = time.perf_counter()
    torch.manual_seed(s.seed)
    gen = torch.Generator().manual_seed(s.seed)
    d, D = data[0][0].shape[1], data[0][1].shape[1]
    scaling = _scaling(data, d, D, s.standardize)
    norm_data = [(X, Y / scaling.c) for X, Y in data]
    splits = [holdout_split(X.shape[0], s.holdout, s.holdout_blocks, s.seed, m) for m, (X, _) in enumerate(data)]
    train = [(X[tr], Y[tr]) for (X, Y), (tr, _) in zip(norm_data, splits)]
    held_out = [(X[va], Y[va]) for (X, Y), (_, va) in zip(norm_data, splits)]
    use_holdout = s.holdout > 0 and all(len(va) for _, va in splits)
    mmpc_count = E * d + (1 + (d - 1) * bool(s.ard)) + 1 + D  # Z, ℓ, s², σ² of the MMPC model for the same E, d, D
    obj = _objective(method, [(data[m][0][tr], data[m][1][tr]) for m, (tr, _) in enumerate(splits)], train,
                     scaling, E, d, D, mmpc_count, s)
    params = [p for p in obj.model.parameters() if p.requires_grad]
    param_count = sum(p.numel() for p in params)
    eval_seed = s.seed + 1_000_003

    def evaluate():
        with torch.no_grad():
            return float((obj.report_fn or obj.loss_fn)(torch.Generator().manual_seed(eval_seed)))

    initial_loss = evaluate()
    if use_holdout:
        history, steps, stopped, holdout_info = _adam_holdout(obj, params, gen, s, progress, method, train, held_out)
        holdout_info["rule"] = HOLDOUT_RULE.format(blocks=s.holdout_blocks, fraction=s.holdout, seed=s.seed)
        obj.info["holdout"] = holdout_info
    else:
        history, steps, stopped = _adam(obj, params, gen, s, progress, method)
    final_norm = evaluate()
    prior = _online_prior(obj, norm_data, scaling.c, E, D, method, s)
    training = {
        "objective": obj.name,
        "tasks": {"count": len(data), "labels": labels, "sizes": [int(X.shape[0]) for X, _ in data]},
        "steps": int(steps),
        "seed": int(s.seed),
        "final_loss": final_norm + obj.orig_shift,
        "initial_loss": initial_loss + obj.orig_shift,
        "final_loss_normalized": final_norm,
        "initial_loss_normalized": initial_loss,
        "loss_history_normalized": history,
        "seconds": time.perf_counter() - t0,
        "param_count": int(param_count),
        "mmpc_param_count": int(mmpc_count),
        "stopped": stopped,
        "optimizer": {"name": "Adam", "lr": float(s.lr), "max_steps": int(s.max_steps), "patience": int(s.patience),
                      "tol": float(s.tol)},
        "expectation": s.expectation,
        "num_samples": int(s.num_samples),
        "trace_term": bool(s.trace_term) and method == "mmpc",
        "normalization": {"input_shift": scaling.shift.clone(), "input_scale_sor": float(scaling.scalar_scale),
                          "input_scale_neural": scaling.dim_std.clone(), "output_scale": scaling.c.clone()},
        "basis_prior": {"mean": prior["bp_mean"].clone(), "cov": prior["bp_cov"].clone()},
        "task_posterior_means": prior["means"].clone(),
        **obj.info,
    }
    baselines = None
    if s.linear_baseline:
        baselines = {"linear": fit_linear_baseline([(X.numpy(), Y.numpy()) for X, Y in data],
                                                   spread=s.prior_spread, floor=s.prior_floor)}
    training["seconds"] = time.perf_counter() - t0
    return make_checkpoint(method=method, system=s.system, basis=prior["spec"], prior_mean=prior["mean"],
                           prior_cov=prior["cov"], noise_var=prior["noise_var"], prior_rule=prior["rule"],
                           training=training, baselines=baselines)


def _scaling(data, d: int, D: int, standardize: bool) -> _Scaling:
    """Normalization of the pooled data (inputs inside the basis, outputs here)."""
    Xall = torch.cat([X for X, _ in data])
    Yall = torch.cat([Y for _, Y in data])
    if not standardize:
        return _Scaling(torch.zeros(d, dtype=DTYPE), torch.ones(d, dtype=DTYPE), 1.0, torch.ones(D, dtype=DTYPE))
    shift = Xall.mean(0)
    dim_std = Xall.std(0, correction=0)
    dim_std = torch.where(dim_std > 0, dim_std, torch.ones_like(dim_std))
    scalar_scale = float(dim_std.pow(2).mean().sqrt())
    c = Yall.pow(2).mean(0).sqrt()
    c = torch.where(c > 0, c, torch.ones_like(c))
    return _Scaling(shift, dim_std, scalar_scale, c)


def _objective(method, data, norm_data, scaling: _Scaling, E, d, D, mmpc_count, s: TrainingSettings) -> _Objective:
    """The basis, its model and the loss of ``method`` (module docstring)."""
    batch = TaskBatch.from_tasks(norm_data)
    n_total = sum(X.shape[0] for X, _ in data)
    log_c = float(torch.log(scaling.c).sum())
    info: dict = {}
    if method in ("mmpc", "mmpc-gp"):
        Xall = torch.cat([X for X, _ in data])
        in_scale = scaling.dim_std if (s.input_scaling == "per-dim" and d > 1) else scaling.scalar_scale
        U = (Xall - scaling.shift) / in_scale
        Z0 = inducing_kmeans(U, E, s.seed) if s.inducing_init == "kmeans" else inducing_quantiles(U, E, s.seed)
        basis = SoRBasis(Z0, lengthscale=s.lengthscale_init, outputscale=s.outputscale_init, jitter=s.jitter,
                         learn_inducing=(method == "mmpc"), input_shift=scaling.shift, input_scale=in_scale,
                         ard=s.ard)
        model = MetaModel(basis, D, s.noise_var_init)
        if s.input_scaling != "scalar" or s.ard:
            info["input_scaling"] = s.input_scaling if d > 1 else "scalar"
            info["ard"] = bool(s.ard)
        if method == "mmpc" and s.batch_size is not None:
            name = (f"-ELBO (MMPC, SoR, minibatch of {s.batch_size} rows per task and step: the unbiased estimate "
                    f"of objectives.mmpc_elbo_minibatch, trace term {'on' if s.trace_term else 'off'})")
            info["minibatch"] = {"rows_per_task": int(s.batch_size), "posterior_every": int(s.posterior_every),
                                 "rule": MINIBATCH_RULE}
            tensors = [(X, Y) for X, Y in norm_data]
            cache = {"calls": 0, "q": None}

            def report_fn(g):  # the reported losses: q_m exact at the parameters reported
                return -mmpc_elbo_minibatch(basis, model.noise_var, tensors, s.batch_size, g, trace_term=s.trace_term)

            def loss_fn(g):
                if cache["calls"] % max(1, s.posterior_every) == 0:
                    cache["q"] = task_posteriors(basis, model.noise_var, tensors)
                cache["calls"] += 1
                return -mmpc_elbo_minibatch(basis, model.noise_var, tensors, s.batch_size, g,
                                            trace_term=s.trace_term, posteriors=cache["q"])
            return _Objective(basis, model, loss_fn, name, n_total * log_c, info, report_fn)
        elif method == "mmpc-gp" and s.gp_points is not None and any(X.shape[0] > s.gp_points for X, _ in norm_data):
            name = (f"-sum_m exact GP log marginal likelihood (MMPC-GP) on {s.gp_points} rows of each task, "
                    "drawn afresh every step")
            info["subsample"] = {"points_per_task": int(s.gp_points), "rule": GP_SUBSAMPLE_RULE.format(
                points=s.gp_points, seed=s.seed)}
            tensors = [(X, Y) for X, Y in norm_data]

            def loss_fn(g):
                return -exact_gp_lml_subsets(basis.kernel, model.noise_var, tensors, s.gp_points, g)
        elif method == "mmpc":
            name = f"-ELBO (MMPC, SoR, {s.expectation} expectation, trace term {'on' if s.trace_term else 'off'})"

            def loss_fn(g):
                return -mmpc_elbo(basis, model.noise_var, batch, expectation=s.expectation,
                                  num_samples=s.num_samples, generator=g, trace_term=s.trace_term)
        else:
            name = "-sum_m exact GP log marginal likelihood (MMPC-GP)"

            def loss_fn(g):
                return -exact_gp_lml(basis.kernel, model.noise_var, batch)
        return _Objective(basis, model, loss_fn, name, n_total * log_c, info)
    if method == "cosine":
        basis = CosineBasis(omega=s.omega_init, prior_var=s.prior_var_init, Ts=s.Ts)
        model = MetaModel(basis, D, s.noise_var_init)

        def loss_fn(g):
            return -mmpc_elbo(basis, model.noise_var, batch, expectation=s.expectation,
                              num_samples=s.num_samples, generator=g, trace_term=False)
        return _Objective(basis, model, loss_fn, f"-ELBO (known cosine basis, {s.expectation} expectation)",
                          n_total * log_c, info)
    hidden = s.hidden  # alpaca
    if hidden is None:
        hidden = alpaca_hidden(d, E, D, int(round(s.alpaca_param_ratio * mmpc_count)), s.alpaca_layers)
    basis = NeuralBasis(d, E, D, hidden=hidden, input_shift=scaling.shift, input_scale=scaling.dim_std)
    model = MetaModel(basis, D, s.noise_var_init)
    info["hidden"] = [int(h) for h in hidden]
    info["context_max"] = -1 if s.context_max is None else int(s.context_max)
    if s.alpaca_minibatch:
        tensors = [(X, Y) for X, Y in norm_data]
        cmax = 1000 if s.context_max is None else int(s.context_max)
        info["minibatch"] = {"context_max": cmax, "test_points": int(s.alpaca_test_points),
                             "p_empty": float(s.alpaca_p_empty), "rule": ALPACA_DRAW_RULE}

        def loss_fn(g):
            return alpaca_minibatch_loss(basis, model.noise_var, tensors, g, context_max=cmax,
                                         test_points=s.alpaca_test_points, p_empty=s.alpaca_p_empty)
        return _Objective(basis, model, loss_fn, "ALPaCA negative mean posterior-predictive log-likelihood "
                          "(context sizes: empty or log-uniform)", log_c, info)

    def loss_fn(g):
        return alpaca_loss(basis, model.noise_var, batch, generator=g, context_max=s.context_max,
                           shuffle=s.shuffle_context)
    return _Objective(basis, model, loss_fn, "ALPaCA negative mean posterior-predictive log-likelihood", log_c, info)


def _gradient(opt, loss_fn, gen, params):
    """Zero the gradients, evaluate the loss and back-propagate; the loss, or None when the loss or
    a gradient is not finite (or a Cholesky failed)."""
    opt.zero_grad(set_to_none=True)
    try:
        loss = loss_fn(gen)
        if not bool(torch.isfinite(loss)):
            return None
        loss.backward()
    except torch.linalg.LinAlgError:
        return None
    return loss if all(bool(torch.isfinite(p.grad).all()) for p in params if p.grad is not None) else None


def _adam(obj: _Objective, params, gen, s: TrainingSettings, progress: bool, method: str):
    """Adam with plateau stopping; (loss history, steps, why it stopped).  A step whose loss or
    gradient is not finite reverts the model to the previous step and stops."""
    model, loss_fn = obj.model, obj.loss_fn
    opt = torch.optim.Adam(params, lr=s.lr)
    history: list[float] = []
    best_ref, last_improve = math.inf, 0
    stopped, steps = "max_steps", 0
    prev_state = {k: v.clone() for k, v in model.state_dict().items()}
    bar = tqdm(total=s.max_steps, disable=not progress, desc=f"meta-train {method}", leave=False)
    try:
        for step in range(s.max_steps):
            loss = _gradient(opt, loss_fn, gen, params)
            ok = loss is not None
            if not ok:
                model.load_state_dict(prev_state)
                stopped = "numerical failure (reverted to the previous step)"
                break
            lv = float(loss.detach())
            history.append(lv)
            if lv < best_ref - s.tol * abs(best_ref) or not math.isfinite(best_ref):
                best_ref, last_improve = lv, step
            prev_state = {k: v.clone() for k, v in model.state_dict().items()}
            opt.step()
            steps = step + 1
            bar.update(1)
            if step % 10 == 0:
                bar.set_postfix(loss=f"{lv:.5g}")
            if step - last_improve >= s.patience:
                stopped = "plateau"
                break
    finally:
        bar.close()
    return history, steps, stopped


def _online_prior(obj: _Objective, norm_data, c, E: int, D: int, method: str, s: TrainingSettings) -> dict:
    """Task posteriors and the online prior in original units; the basis spec and σ²."""
    basis, model, info = obj.basis, obj.model, obj.info
    with torch.no_grad():
        nv = model.noise_var.detach()
        prior = basis.prior_gaussian(nv)
        c2 = c.pow(2)
        bp_mean = prior.mean.expand(D, E) * c.reshape(D, 1)
        bp_cov = prior.cov().expand(D, E, E) * c2.reshape(D, 1, 1)
        means, covs, means_n, covs_n, stats = [], [], [], [], []
        for X, Y in norm_data:
            Phi = basis.phi(X)
            q = blr_posterior(Phi, Y, prior, nv)
            means_n.append(q.mean)
            covs_n.append(q.cov())
            means.append(q.mean * c.reshape(D, 1))
            covs.append(q.cov() * c2.reshape(D, 1, 1))
            if method != "alpaca" and (s.prior_spread is None or s.prior_floor is None):
                stats.append(sufficient_stats(Phi.numpy(), Y.numpy()))
        means, covs = torch.stack(means), torch.stack(covs)
        if method == "alpaca":
            prior_mean, prior_cov, rule = bp_mean.clone(), 0.5 * (bp_cov + bp_cov.transpose(-1, -2)), ALPACA_RULE
        else:
            spread, floor = s.prior_spread, s.prior_floor
            chosen = spread is None or floor is None
            shape = None
            if chosen or floor:
                Phis = [basis.phi(X) for X, _ in norm_data]
                gram = sum(P.T @ P for P in Phis) / sum(P.shape[0] for P in Phis)
                shape = (prior.cov(), gram)  # the floor: the basis' own prior (K_ZZ^-1 for SoR)
            if chosen:
                spread, floor, table = choose_prior(
                    torch.stack(means_n), torch.stack(covs_n), stats, nv.numpy(),
                    **({"spreads": [spread]} if spread is not None else {}),
                    **({"floors": [floor]} if floor is not None else {}), shape=shape)
                info["prior_choice"] = table
            prior_mean, prior_cov = task_moments(means, covs, spread, floor, shape)
            rule = (TASK_MOMENTS_RULE.format(spread=spread) if not chosen and not floor
                    else rule_text(spread, floor, chosen))
        noise_orig = nv * c2
        spec = basis.spec()
        if method in ("mmpc", "mmpc-gp"):
            ell = basis.lengthscale.detach()
            info["hyperparameters_normalized"] = {"lengthscale": float(ell) if ell.numel() == 1 else ell.clone(),
                                                  "outputscale": float(basis.outputscale)}
        if method == "cosine":
            info["hyperparameters_normalized"] = {"prior_var": float(basis.prior_var)}
            info["prior_var"] = (basis.prior_var.detach() * c2).clone()  # λ in original units, per output
    return {"mean": prior_mean, "cov": prior_cov, "rule": rule, "noise_var": noise_orig, "spec": spec,
            "bp_mean": bp_mean, "bp_cov": bp_cov, "means": means}


def holdout_split(n: int, fraction: float, blocks: int, seed: int, task_index: int):
    """(training rows, held-out rows) of a task of n rows (``HOLDOUT_RULE``; no held-out rows when
    ``fraction`` is 0 or the task is too short to keep two training rows)."""
    rows = np.arange(n)
    if fraction <= 0:
        return torch.as_tensor(rows), torch.as_tensor(rows[:0])
    B = max(1, min(int(blocks), n))
    k = max(1, int(round(fraction * B)))
    parts = np.array_split(rows, B)
    chosen = np.random.default_rng([int(seed), int(task_index)]).choice(B, size=k, replace=False)
    val = np.sort(np.concatenate([parts[i] for i in chosen]))
    train = np.setdiff1d(rows, val)
    if train.size < 2:
        return torch.as_tensor(rows), torch.as_tensor(rows[:0])
    return torch.as_tensor(train), torch.as_tensor(val)


def _adam_holdout(obj: _Objective, params, gen, s: TrainingSettings, progress: bool, method: str, train, held_out):
    """Adam stopped on the held-out score (``HOLDOUT_RULE``); keeps the best parameters.
    (loss history, steps, why it stopped, the held-out record)."""
    model, loss_fn = obj.model, obj.loss_fn
    opt = torch.optim.Adam(params, lr=s.lr)
    history, scores = [], []
    best_score, best_step, best_state, since = -math.inf, 0, None, 0
    stopped, steps = "max_steps", 0

    def score():
        return holdout_log_density(obj.basis, model.noise_var.detach(), train, held_out)

    bar = tqdm(total=s.max_steps, disable=not progress, desc=f"meta-train {method}", leave=False)
    try:
        for step in range(s.max_steps + 1):
            if step % s.eval_every == 0 or step == s.max_steps:
                try:
                    sc = score()
                except torch.linalg.LinAlgError:
                    sc = -math.inf
                scores.append([step, sc])
                if sc > best_score:
                    since = 0 if sc > best_score + s.holdout_tol else since + 1
                    best_score, best_step = sc, step
                    best_state = {k: v.clone() for k, v in model.state_dict().items()}
                else:
                    since += 1
                if since >= s.holdout_patience:
                    stopped = "held-out score"
                    break
            if step == s.max_steps:
                break
            loss = _gradient(opt, loss_fn, gen, params)
            ok = loss is not None
            if not ok:
                stopped = "numerical failure (kept the best held-out step)"
                break
            history.append(float(loss.detach()))
            opt.step()
            steps = step + 1
            bar.update(1)
            if step % 10 == 0:
                bar.set_postfix(loss=f"{history[-1]:.5g}", held_out=f"{best_score:.4g}")
    finally:
        bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    return history, steps, stopped, {"best_step": int(best_step), "best_score": float(best_score),
                                     "scores": scores, "fraction": float(s.holdout),
                                     "blocks": int(s.holdout_blocks)}
