"""Meta-training (paper Algorithm 1, "Meta-training (offline)"; DESIGN §1) -> checkpoint dict.

Methods:

- ``"mmpc"``: SoR basis; maximize Σ_m ELBO_m over θ = {Z, ℓ, s², σ²} (Z initialized at quantiles).
- ``"mmpc-gp"``: maximize Σ_m exact GP LML over {ℓ, s², σ²}; SoR basis with Z fixed at E quantiles.
- ``"alpaca"``: neural basis (tanh MLP, ≈100× the MMPC parameter count), ALPaCA loss.
- ``"cosine"``: known basis −Ts·cos(ω p); maximize Σ_m ELBO_m over {ω, λ, σ²}.

Internally inputs are normalized (u = (x − mean)/scale; scalar scale for SoR, per-dim for neural,
none for cosine) and outputs divided by their RMS c_d, so one set of initial values and one Adam step
size fit badly scaled data.  The checkpoint describes everything in original units (the bases fold
their normalization into ``spec()``; α moments scale by c_d, σ² by c_d²); losses are reported in
original units too (−log p(y) shifts by N·Σ_d log c_d under y = c·y_norm).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from .bases import DTYPE, CosineBasis, MetaModel, NeuralBasis, SoRBasis, neural_param_count
from .checkpoint import make_checkpoint
from .objectives import TaskBatch, alpaca_loss, as_task_tensors, exact_gp_lml, mmpc_elbo
from .posterior import blr_posterior

METHODS = ("mmpc", "mmpc-gp", "alpaca", "cosine")
TASK_MOMENTS_RULE = (
    "task-moments: mean = average of the meta-training task posterior means mu_m; cov = spread^2 * sample "
    "covariance (ddof=1; 0 for one task) of the mu_m + average task posterior covariance Sigma_m "
    "+ 1e-9*(trace/E)*I, with spread = {spread:g}; per output dim, in original units")
ALPACA_RULE = "learned: N(alpha0, sigma^2 Lambda0^-1) (ALPaCA prior), per output dim, in original units"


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


def alpaca_hidden(input_dim: int, num_features: int, output_dim: int, target: int, layers: int = 2) -> list[int]:
    """Width h of ``layers`` equal tanh layers whose parameter count is closest to ``target``."""
    best = min(range(1, 4097), key=lambda h: abs(neural_param_count(input_dim, num_features, output_dim, [h] * layers) - target))
    return [best] * layers


def task_moments(means: torch.Tensor, covs: torch.Tensor, spread: float = 1.0):
    """Task-moments online prior from task posteriors means (M, D, E), covs (M, D, E, E).

    The between-task covariance is widened by ``spread²``: seven task means underestimate the
    spread of the task distribution, and meta-test tasks may lie outside the training range.
    """
    M, D, E = means.shape
    mean = means.mean(0)
    dev = means - mean
    scov = torch.einsum("mdi,mdj->dij", dev, dev) / (M - 1) if M > 1 else torch.zeros(D, E, E, dtype=DTYPE)
    cov = spread**2 * scov + covs.mean(0)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    tr = torch.diagonal(cov, dim1=-2, dim2=-1).mean(-1).clamp_min(1e-300)
    cov = cov + 1e-9 * tr.reshape(D, 1, 1) * torch.eye(E, dtype=DTYPE)
    return mean, cov


def meta_train(tasks, method: str, num_features: int = 4, seed: int = 0, system: str = "mountain-car", Ts=None,
               max_steps: int = 2000, lr: float = 0.02, patience: int = 100, progress: bool = True, hidden=None, *,
               tol: float = 1e-6, task_labels=None, jitter: float = 1e-8, noise_var_init: float = 0.1,
               lengthscale_init: float = 1.0, outputscale_init: float = 1.0, omega_init: float = 2.0,
               prior_var_init: float = 1.0, expectation: str = "analytic", num_samples: int = 16,
               trace_term: bool = True, context_max: int | None = None, shuffle_context: bool = False,
               alpaca_layers: int = 2, alpaca_param_ratio: float = 100.0, standardize: bool = True,
               prior_spread: float = 4.0) -> dict:
    """Meta-train a basis on ``tasks`` and return a checkpoint dict (see ``checkpoint.py``).

    ``tasks``: list of (X (N_m, d), Y (N_m,) or (N_m, D)) or (X, Y, label), numpy or torch.
    Initial values ``noise_var_init``, ``lengthscale_init``, ``outputscale_init``, ``prior_var_init``
    are in the normalized units (data scaled to unit RMS output, unit-scale inputs); ``omega_init`` in
    original units.  Adam with step ``lr``; stops when the best loss has not improved by a relative
    ``tol`` for ``patience`` steps, or after ``max_steps``.  Bit-for-bit reproducible for a seed.
    ``prior_spread`` widens the between-task part of the online task-moments prior (std factor).
    """
    if not prior_spread > 0:
        raise ValueError(f"prior_spread must be positive, got {prior_spread}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    data, labels = _split_tasks(tasks, task_labels)
    if not data:
        raise ValueError("meta_train needs at least one task")
    d, D = data[0][0].shape[1], data[0][1].shape[1]
    for X, Y in data:
        if X.shape[1] != d or Y.shape[1] != D:
            raise ValueError("all tasks need the same input and output dimensions")
    E = int(num_features)
    if method == "cosine":
        if d != 1:
            raise ValueError(f"the cosine basis takes a 1-D input, got d={d}")
        E = 1
        if Ts is None:
            if system != "mountain-car":
                raise ValueError("the cosine basis needs Ts")
            Ts = 0.2

    old_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _meta_train(data, labels, method, E, d, D, seed, system, Ts, max_steps, lr, patience, progress,
                           hidden, tol, jitter, noise_var_init, lengthscale_init, outputscale_init, omega_init,
                           prior_var_init, expectation, num_samples, trace_term, context_max, shuffle_context,
                           alpaca_layers, alpaca_param_ratio, standardize, prior_spread)
    finally:
        torch.set_num_threads(old_threads)


def _meta_train(data, labels, method, E, d, D, seed, system, Ts, max_steps, lr, patience, progress, hidden, tol,
                jitter, noise_var_init, lengthscale_init, outputscale_init, omega_init, prior_var_init,
                expectation, num_samples, trace_term, context_max, shuffle_context, alpaca_layers,
                alpaca_param_ratio, standardize, prior_spread):
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)

    # ---- normalization (inputs inside the basis, outputs here)
    Xall = torch.cat([X for X, _ in data])
    Yall = torch.cat([Y for _, Y in data])
    if standardize:
        shift = Xall.mean(0)
        dim_std = Xall.std(0, correction=0)
        dim_std = torch.where(dim_std > 0, dim_std, torch.ones_like(dim_std))
        scalar_scale = float(dim_std.pow(2).mean().sqrt())
        c = Yall.pow(2).mean(0).sqrt()
        c = torch.where(c > 0, c, torch.ones_like(c))
    else:
        shift, dim_std, scalar_scale, c = torch.zeros(d, dtype=DTYPE), torch.ones(d, dtype=DTYPE), 1.0, torch.ones(D, dtype=DTYPE)
    norm_data = [(X, Y / c) for X, Y in data]
    batch = TaskBatch.from_tasks(norm_data)
    n_total = sum(X.shape[0] for X, _ in data)
    log_c = float(torch.log(c).sum())
    mmpc_count = E * d + 2 + D  # Z, ℓ, s², σ² of the MMPC model for the same E, d, D

    # ---- model and objective
    info: dict = {}
    if method in ("mmpc", "mmpc-gp"):
        U = (Xall - shift) / scalar_scale
        Z0 = inducing_quantiles(U, E, seed)
        basis = SoRBasis(Z0, lengthscale=lengthscale_init, outputscale=outputscale_init, jitter=jitter,
                         learn_inducing=(method == "mmpc"), input_shift=shift, input_scale=scalar_scale)
        model = MetaModel(basis, D, noise_var_init)
        if method == "mmpc":
            objective_name = f"-ELBO (MMPC, SoR, {expectation} expectation, trace term {'on' if trace_term else 'off'})"

            def loss_fn(g):
                return -mmpc_elbo(basis, model.noise_var, batch, expectation=expectation,
                                  num_samples=num_samples, generator=g, trace_term=trace_term)
        else:
            objective_name = "-sum_m exact GP log marginal likelihood (MMPC-GP)"

            def loss_fn(g):
                return -exact_gp_lml(basis.kernel, model.noise_var, batch)
        orig_shift = n_total * log_c
    elif method == "cosine":
        basis = CosineBasis(omega=omega_init, prior_var=prior_var_init, Ts=Ts)
        model = MetaModel(basis, D, noise_var_init)
        objective_name = f"-ELBO (known cosine basis, {expectation} expectation)"

        def loss_fn(g):
            return -mmpc_elbo(basis, model.noise_var, batch, expectation=expectation,
                              num_samples=num_samples, generator=g, trace_term=False)
        orig_shift = n_total * log_c
    else:  # alpaca
        if hidden is None:
            hidden = alpaca_hidden(d, E, D, int(round(alpaca_param_ratio * mmpc_count)), alpaca_layers)
        basis = NeuralBasis(d, E, D, hidden=hidden, input_shift=shift, input_scale=dim_std)
        model = MetaModel(basis, D, noise_var_init)
        objective_name = "ALPaCA negative mean posterior-predictive log-likelihood"
        info["hidden"] = [int(h) for h in hidden]
        info["context_max"] = -1 if context_max is None else int(context_max)

        def loss_fn(g):
            return alpaca_loss(basis, model.noise_var, batch, generator=g, context_max=context_max,
                               shuffle=shuffle_context)
        orig_shift = log_c

    params = [p for p in model.parameters() if p.requires_grad]
    param_count = sum(p.numel() for p in params)
    eval_seed = seed + 1_000_003

    def evaluate():
        with torch.no_grad():
            return float(loss_fn(torch.Generator().manual_seed(eval_seed)))

    initial_loss = evaluate()

    # ---- Adam with plateau stopping
    opt = torch.optim.Adam(params, lr=lr)
    history: list[float] = []
    best_ref, last_improve = math.inf, 0
    stopped, steps = "max_steps", 0
    prev_state = {k: v.clone() for k, v in model.state_dict().items()}
    bar = tqdm(total=max_steps, disable=not progress, desc=f"meta-train {method}", leave=False)
    try:
        for step in range(max_steps):
            opt.zero_grad(set_to_none=True)
            try:
                loss = loss_fn(gen)
                ok = bool(torch.isfinite(loss))
                if ok:
                    loss.backward()
                    ok = all(bool(torch.isfinite(p.grad).all()) for p in params if p.grad is not None)
            except torch.linalg.LinAlgError:
                ok = False
            if not ok:
                model.load_state_dict(prev_state)
                stopped = "numerical failure (reverted to the previous step)"
                break
            lv = float(loss.detach())
            history.append(lv)
            if lv < best_ref - tol * abs(best_ref) or not math.isfinite(best_ref):
                best_ref, last_improve = lv, step
            prev_state = {k: v.clone() for k, v in model.state_dict().items()}
            opt.step()
            steps = step + 1
            bar.update(1)
            if step % 10 == 0:
                bar.set_postfix(loss=f"{lv:.5g}")
            if step - last_improve >= patience:
                stopped = "plateau"
                break
    finally:
        bar.close()
    final_norm = evaluate()

    # ---- task posteriors, online prior (original units)
    with torch.no_grad():
        nv = model.noise_var.detach()
        prior = basis.prior_gaussian(nv)
        c2 = c.pow(2)
        bp_mean = prior.mean.expand(D, E) * c.reshape(D, 1)
        bp_cov = prior.cov().expand(D, E, E) * c2.reshape(D, 1, 1)
        means, covs = [], []
        for X, Y in norm_data:
            q = blr_posterior(basis.phi(X), Y, prior, nv)
            means.append(q.mean * c.reshape(D, 1))
            covs.append(q.cov() * c2.reshape(D, 1, 1))
        means, covs = torch.stack(means), torch.stack(covs)
        if method == "alpaca":
            prior_mean, prior_cov, rule = bp_mean.clone(), 0.5 * (bp_cov + bp_cov.transpose(-1, -2)), ALPACA_RULE
        else:
            prior_mean, prior_cov = task_moments(means, covs, prior_spread)
            rule = TASK_MOMENTS_RULE.format(spread=prior_spread)
        noise_orig = nv * c2
        spec = basis.spec()
        if method in ("mmpc", "mmpc-gp"):
            info["hyperparameters_normalized"] = {"lengthscale": float(basis.lengthscale),
                                                  "outputscale": float(basis.outputscale)}
        if method == "cosine":
            info["hyperparameters_normalized"] = {"prior_var": float(basis.prior_var)}
            info["prior_var"] = (basis.prior_var.detach() * c2).clone()  # λ in original units, per output

    training = {
        "objective": objective_name,
        "tasks": {"count": len(data), "labels": labels, "sizes": [int(X.shape[0]) for X, _ in data]},
        "steps": int(steps),
        "seed": int(seed),
        "final_loss": final_norm + orig_shift,
        "initial_loss": initial_loss + orig_shift,
        "final_loss_normalized": final_norm,
        "initial_loss_normalized": initial_loss,
        "loss_history_normalized": history,
        "seconds": time.perf_counter() - t0,
        "param_count": int(param_count),
        "mmpc_param_count": int(mmpc_count),
        "stopped": stopped,
        "optimizer": {"name": "Adam", "lr": float(lr), "max_steps": int(max_steps), "patience": int(patience),
                      "tol": float(tol)},
        "expectation": expectation,
        "num_samples": int(num_samples),
        "trace_term": bool(trace_term) and method == "mmpc",
        "normalization": {"input_shift": shift.clone(), "input_scale_sor": float(scalar_scale),
                          "input_scale_neural": dim_std.clone(), "output_scale": c.clone()},
        "basis_prior": {"mean": bp_mean.clone(), "cov": bp_cov.clone()},
        "task_posterior_means": means.clone(),
        **info,
    }
    return make_checkpoint(method=method, system=system, basis=spec, prior_mean=prior_mean, prior_cov=prior_cov,
                           noise_var=noise_orig, prior_rule=rule, training=training)
