"""Meta-training objectives (paper §3.2, eqs. ELBO, loss_meta_training; docs/method.md).

``tasks`` everywhere is a list of (X (N_m, d), Y (N_m,) or (N_m, D)) pairs; m indexes tasks, i data
points, d output dimensions.  Objectives are summed over tasks and output dimensions unless noted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .bases import DTYPE, Basis, CosineBasis, NeuralBasis
from .posterior import LOG_2PI, Gaussian, blr_posterior, gaussian_kl, predict_y

Tensor = torch.Tensor


def as_task_tensors(tasks) -> list[tuple[Tensor, Tensor]]:
    """Convert [(X, Y, *label)] (numpy or torch) to float64 [(X (N, d), Y (N, D))]."""
    out = []
    for t in tasks:
        X = torch.as_tensor(np.asarray(t[0], dtype=float) if not torch.is_tensor(t[0]) else t[0], dtype=DTYPE)
        Y = torch.as_tensor(np.asarray(t[1], dtype=float) if not torch.is_tensor(t[1]) else t[1], dtype=DTYPE)
        X = X.unsqueeze(-1) if X.dim() == 1 else X
        Y = Y.unsqueeze(-1) if Y.dim() == 1 else Y
        if X.dim() != 2 or Y.dim() != 2 or X.shape[0] != Y.shape[0]:
            raise ValueError(f"task needs X (N, d) and Y (N,) or (N, D) with equal N, got {tuple(X.shape)}, {tuple(Y.shape)}")
        out.append((X, Y))
    return out


@dataclass
class TaskBatch:
    """M tasks zero-padded to a common length: X (M, N, d), Y (M, N, D), mask (M, N) in {0, 1}, counts (M,).

    Padded rows of X repeat the task's first input (finite features); padded Φ rows and Y rows are set
    to zero, which leaves every BLR sum unchanged.  Lets the objectives run all tasks in one batch.
    """

    X: Tensor
    Y: Tensor
    mask: Tensor
    counts: Tensor

    @classmethod
    def from_tasks(cls, tasks) -> "TaskBatch":
        if isinstance(tasks, TaskBatch):
            return tasks
        data = as_task_tensors(tasks)
        if not data:
            raise ValueError("no tasks")
        N = max(X.shape[0] for X, _ in data)
        Xs, Ys, Ms = [], [], []
        for X, Y in data:
            n = X.shape[0]
            if n == 0:
                raise ValueError("empty task")
            Xs.append(torch.cat([X, X[:1].expand(N - n, -1)]))
            Ys.append(torch.cat([Y, Y.new_zeros(N - n, Y.shape[1])]))
            Ms.append(torch.cat([torch.ones(n, dtype=DTYPE), torch.zeros(N - n, dtype=DTYPE)]))
        mask = torch.stack(Ms)
        return cls(torch.stack(Xs), torch.stack(Ys), mask, mask.sum(-1))

    def features(self, basis: Basis) -> Tensor:
        """Φ (M, N, E) with zero rows at padded points."""
        return basis.phi(self.X) * self.mask.unsqueeze(-1)


def expected_loglik(Phi: Tensor, Y: Tensor, q: Gaussian, noise_var: Tensor, expectation: str = "analytic",
                    num_samples: int = 16, generator: torch.Generator | None = None,
                    counts: Tensor | None = None) -> Tensor:
    """Σ_i E_q[log N(y_i | φ_iᵀα, σ²)] per task and output dim, (*B, D).

    analytic: −½log(2πσ²) − ((y_i − φ_iᵀμ)² + φ_iᵀΣφ_i)/(2σ²) (docs/method.md);
    mc: the paper's Monte Carlo estimate with S reparameterized draws α ~ q (seeded ``generator``).
    Phi (*B, N, E), Y (*B, N, D), q with mean (*B, D, E); ``counts`` (*B,) = number of real points
    (padded rows must be zero in Phi and Y).
    """
    D = Y.shape[-1]
    s2 = noise_var.reshape(D)
    n = torch.full(Y.shape[:-2], Y.shape[-2], dtype=DTYPE) if counts is None else counts
    const = -0.5 * n.unsqueeze(-1) * torch.log(2 * math.pi * s2)
    Yt = Y.transpose(-1, -2)  # (*B, D, N)
    if expectation == "analytic":
        resid = Yt - q.mean @ Phi.transpose(-1, -2)
        return const - (resid.pow(2) + q.quad(Phi)).sum(-1) / (2 * s2)
    if expectation == "mc":
        alpha = q.sample(num_samples, generator)  # (S, *B, D, E)
        f = alpha @ Phi.transpose(-1, -2).unsqueeze(-3)  # (S, *B, D, N)
        return const - ((Yt - f).pow(2).sum(-1) / (2 * s2)).mean(0)
    raise ValueError(f"expectation must be 'analytic' or 'mc', got {expectation!r}")


def _elbo_terms(Phi, Y, prior, noise_var, gap, expectation, num_samples, generator, counts):
    """ELBO_m per task and output dim (*B, D) (see :func:`elbo_from_features`)."""
    q = blr_posterior(Phi, Y, prior, noise_var)
    val = expected_loglik(Phi, Y, q, noise_var, expectation, num_samples, generator, counts)
    val = val - gaussian_kl(q, prior)
    if gap is not None:
        val = val - gap.unsqueeze(-1) / (2 * noise_var)
    return val


def _elbo(*args):
    return _elbo_terms(*args).sum()


def elbo_from_features(Phi: Tensor, Y: Tensor, prior: Gaussian, noise_var: Tensor, trace_gap: Tensor | None = None,
                       expectation: str = "analytic", num_samples: int = 16,
                       generator: torch.Generator | None = None) -> Tensor:
    """ELBO_m of one task (paper eq. loss_meta_training, docs/method.md), summed over output dims:

    Σ_i E_q[log N(y_i | φ_iᵀα, σ²)] − KL(q_m(α) ‖ p(α)) − tr(K_XX − ΦΣ_pΦᵀ)/(2σ²),

    q_m the BLR posterior; KL in weight space (the function-space KL of the paper is infinite for
    N_m > E); ``trace_gap`` = tr(K_XX − ΦΣ_pΦᵀ) or None to drop the trace term.
    Phi (N, E), Y (N,) or (N, D), noise_var (D,).
    """
    Y = Y.unsqueeze(-1) if Y.dim() == 1 else Y
    gap = None if trace_gap is None else torch.as_tensor(trace_gap, dtype=DTYPE)
    return _elbo(Phi, Y, prior, noise_var, gap, expectation, num_samples, generator, None)


def mmpc_elbo(basis: Basis, noise_var: Tensor, tasks, *, expectation: str = "analytic", num_samples: int = 16,
              generator: torch.Generator | None = None, trace_term: bool = True) -> Tensor:
    """MMPC meta-training objective Σ_m ELBO_m (paper Algorithm 1, to be maximized), all tasks batched.

    ``tasks``: list of (X, Y) or a :class:`TaskBatch`.  ``trace_term`` toggles the Titsias term.
    """
    tb = TaskBatch.from_tasks(tasks)
    prior = basis.prior_gaussian(noise_var)
    Phi = tb.features(basis)
    gap = basis.trace_gap(tb.X, Phi, prior, tb.mask) if trace_term and not basis.degenerate else None
    return _elbo(Phi, tb.Y, prior, noise_var, gap, expectation, num_samples, generator, tb.counts)


def gp_lml(K: Tensor, Y: Tensor, noise_var: Tensor, mask: Tensor | None = None) -> Tensor:
    """Σ_d log N(y_d | 0, K + σ²_d I) by Cholesky; K (*B, N, N), Y (*B, N) or (*B, N, D).

    With ``mask`` (*B, N), padded points are replaced by an identity block (and y = 0) so they add 0.
    """
    if Y.dim() == K.dim() - 1:
        Y = Y.unsqueeze(-1)
    N, D = Y.shape[-2], Y.shape[-1]
    eye = torch.eye(N, dtype=K.dtype)
    C = K.unsqueeze(-3) + noise_var.reshape(D, 1, 1) * eye  # (*B, D, N, N)
    if mask is None:
        n = torch.full(K.shape[:-2], N, dtype=DTYPE)
    else:
        mm = (mask.unsqueeze(-1) * mask.unsqueeze(-2)).unsqueeze(-3)
        C = C * mm + (1 - mask)[..., None, :, None] * eye
        Y = Y * mask.unsqueeze(-1)
        n = mask.sum(-1)
    L = torch.linalg.cholesky(C)
    a = torch.linalg.solve_triangular(L, Y.transpose(-1, -2).unsqueeze(-1), upper=False).squeeze(-1)
    logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
    return (-0.5 * a.pow(2).sum(-1) - 0.5 * logdet - 0.5 * n.unsqueeze(-1) * LOG_2PI).sum()


def exact_gp_lml(kernel, noise_var: Tensor, tasks) -> Tensor:
    """MMPC-GP objective Σ_m log N(y_m | 0, K_XX + σ²I), shared hyperparameters (docs/method.md).

    ``kernel`` is a callable (X1, X2) -> K, batched over leading axes, e.g. ``SoRBasis.kernel``.
    """
    tb = TaskBatch.from_tasks(tasks)
    return gp_lml(kernel(tb.X, tb.X), tb.Y, noise_var, tb.mask)


def alpaca_loss(basis: NeuralBasis, noise_var: Tensor, tasks, *, generator: torch.Generator | None = None,
                context_max: int | None = None, shuffle: bool = False) -> Tensor:
    """ALPaCA loss (Harrison, Sharma, Pavone 2018; docs/method.md), to be minimized.

    Per task: draw n ∈ {0..H}, H = min(context_max, N_m − 1), condition on the first n points
    (after a seeded permutation if ``shuffle``): Λ_n = Λ₀ + ΦᵀΦ, ᾱ_n = Λ_n⁻¹(Λ₀ᾱ₀ + Φᵀy); score the
    remaining points by N(y | ᾱ_nᵀφ, σ²(1 + φᵀΛ_n⁻¹φ)).  Returns the negative log-likelihood averaged
    over each task's scored points (summed over output dims), then over tasks.  Tasks with fewer
    than two points are skipped.  Draws: n_m = ⌊u_m(H_m + 1)⌋ with u = torch.rand(M, generator=...),
    then (if ``shuffle``) one torch.randperm(N_m) per task, in task order.
    """
    tb = TaskBatch.from_tasks(tasks)
    keep = tb.counts >= 2
    if not bool(keep.any()):
        raise ValueError("alpaca_loss needs at least one task with two or more points")
    M, N = tb.mask.shape
    counts = tb.counts.long()
    H = counts - 1 if context_max is None else torch.clamp(counts - 1, max=max(0, int(context_max)))
    # one draw per task, n_m uniform on {0..H_m}
    u = torch.rand(M, generator=generator, dtype=DTYPE)
    n = torch.minimum(torch.floor(u * (H + 1).to(DTYPE)).long(), H)
    X, Y = tb.X, tb.Y
    if shuffle:
        idx = torch.arange(N).expand(M, N).clone()
        for m in range(M):
            c = int(counts[m])
            idx[m, :c] = torch.randperm(c, generator=generator)
        X = torch.gather(X, 1, idx.unsqueeze(-1).expand_as(X))
        Y = torch.gather(Y, 1, idx.unsqueeze(-1).expand_as(Y))
    pos = torch.arange(N).unsqueeze(0)
    ctx = (pos < n.unsqueeze(-1)).to(DTYPE) * tb.mask
    test = (pos >= n.unsqueeze(-1)).to(DTYPE) * tb.mask
    Phi = basis.phi(X)
    Pc = Phi * ctx.unsqueeze(-1)
    L0 = basis.lam_chol()
    lam0 = L0 @ L0.T
    a0 = basis.alpha0  # (D, E)
    lam_n = lam0 + Pc.transpose(-1, -2) @ Pc  # (M, E, E)
    Ln = torch.linalg.cholesky(lam_n)
    abar = torch.cholesky_solve(lam0 @ a0.T + Pc.transpose(-1, -2) @ (Y * ctx.unsqueeze(-1)), Ln)  # (M, E, D)
    mean = Phi @ abar  # (M, N, D)
    w = torch.linalg.solve_triangular(Ln, Phi.transpose(-1, -2), upper=False).pow(2).sum(-2)  # (M, N)
    var = noise_var.reshape(1, 1, -1) * (1 + w).unsqueeze(-1)
    ll = (-0.5 * (LOG_2PI + torch.log(var) + (Y - mean).pow(2) / var)).sum(-1)  # (M, N)
    per_task = (ll * test).sum(-1) / test.sum(-1).clamp_min(1)
    return -(per_task[keep]).mean()


@torch.no_grad()
def neg_elbo_cosine_landscape(tasks, omegas, Ts, prior_var: float = 1.0, noise_var: float = 1e-6) -> np.ndarray:
    """−Σ_m ELBO_m for the known basis φ(p) = −Ts·cos(ω p) at each ω, fixed λ and σ² (paper's −ELBO vs σ).

    The trace term is 0 for this basis, so the value is −Σ_m log N(y_m | 0, λΦΦᵀ + σ²I).
    Inputs: X (N,) or (N, 1) positions p (first column used), Y (N,) residuals.
    """
    tb = TaskBatch.from_tasks(tasks)
    w = torch.as_tensor(np.asarray(omegas, dtype=float).ravel(), dtype=DTYPE).reshape(-1, 1, 1, 1)
    nv = torch.tensor([noise_var], dtype=DTYPE)
    prior = CosineBasis(omega=0.0, prior_var=prior_var, Ts=Ts).prior_gaussian()
    Phi = -float(Ts) * torch.cos(w * tb.X[..., :1]) * tb.mask.unsqueeze(-1)  # (W, M, N, 1)
    terms = _elbo_terms(Phi, tb.Y.unsqueeze(0), prior, nv, None, "analytic", 0, None, tb.counts)  # (W, M, 1)
    return (-terms.sum((-2, -1))).numpy()


# ----------------------------------------------------------------------------- real-log sizes

def _rows(N: int, size: int | None, generator, indices=None):
    """(row indices, N/B): ``indices`` if given, all rows if ``size`` ≥ N or None, else a uniform
    draw of ``size`` rows without replacement (torch.randperm with ``generator``), sorted."""
    if indices is not None:
        idx = torch.as_tensor(indices, dtype=torch.long)
        return idx, N / idx.numel()
    if size is None or size >= N:
        return None, 1.0
    idx = torch.randperm(N, generator=generator)[:size].sort().values
    return idx, N / size


def task_posteriors(basis: Basis, noise_var: Tensor, tasks) -> list:
    """The exact task posteriors q_m of all rows at the current θ, without a gradient."""
    with torch.no_grad():
        prior = basis.prior_gaussian(noise_var)
        return [blr_posterior(basis.phi(X), Y, prior, noise_var.detach()) for X, Y in tasks]


def mmpc_elbo_minibatch(basis: Basis, noise_var: Tensor, tasks, batch_size: int | None,
                        generator: torch.Generator | None = None, *, trace_term: bool = True,
                        indices=None, posteriors=None) -> Tensor:
    """An unbiased estimate of Σ_m ELBO_m (:func:`mmpc_elbo`) from B rows of each task (docs/method.md,
    "Minibatch objective").

    The ELBO is a sum over samples once q_m is fixed:
    ELBO_m(θ, q) = Σ_i ℓ_i(θ, q) − KL(q ‖ p_θ) with ℓ_i the expected log-likelihood and trace term of
    sample i. Here q_m is the exact task posterior at the current θ, computed from all rows without a
    gradient, and Σ_i ℓ_i is estimated by (N_m/B)·Σ_{i∈batch}: the expectation over the uniform draw
    of the batch is the full ELBO, exactly. Since q_m maximizes ELBO_m(θ, ·), ∂ELBO_m/∂q = 0 there and
    the gradient with q held fixed is the full objective's gradient (the envelope theorem): its
    expectation is the full gradient too. ``tasks``: [(X (N, d), Y (N, D))] tensors (normalized);
    ``indices``: one row-index list per task instead of the draws (tests enumerate them);
    ``posteriors``: q_m computed earlier (:func:`task_posteriors`; then the estimate is unbiased for
    ELBO(θ, q_m) ≤ ELBO(θ), the training loop's refresh every few steps).
    """
    D = noise_var.shape[0]
    qs = task_posteriors(basis, noise_var, tasks) if posteriors is None else posteriors
    prior = basis.prior_gaussian(noise_var)
    total = torch.zeros((), dtype=DTYPE)
    for m, ((X, Y), q) in enumerate(zip(tasks, qs)):
        idx, scale = _rows(X.shape[0], batch_size, generator, None if indices is None else indices[m])
        Xb, Yb = (X, Y) if idx is None else (X[idx], Y[idx])
        Phi = basis.phi(Xb)
        ll = expected_loglik(Phi, Yb, q, noise_var)
        if trace_term and not basis.degenerate:
            ll = ll - basis.trace_gap(Xb, Phi, prior).reshape(1) / (2 * noise_var.reshape(D))
        total = total + scale * ll.sum() - gaussian_kl(q, prior).sum()
    return total


def exact_gp_lml_subsets(kernel, noise_var: Tensor, tasks, points: int, generator: torch.Generator | None = None
                         ) -> Tensor:
    """MMPC-GP at real-log sizes: Σ_m log N(y_S | 0, K_SS + σ²I) on a seeded uniform draw S of
    ``points`` rows of each task (all rows of a shorter task), drawn afresh at every call; the
    expected value of this objective (over S) is what Adam maximizes (docs/method.md)."""
    total = torch.zeros((), dtype=DTYPE)
    for X, Y in tasks:
        idx, _ = _rows(X.shape[0], points, generator)
        Xs, Ys = (X, Y) if idx is None else (X[idx], Y[idx])
        total = total + gp_lml(kernel(Xs, Xs), Ys, noise_var)
    return total


def alpaca_minibatch_loss(basis: NeuralBasis, noise_var: Tensor, tasks, generator: torch.Generator | None = None,
                          *, context_max: int = 1000, test_points: int = 128, p_empty: float = 0.25) -> Tensor:
    """ALPaCA's loss (:func:`alpaca_loss`) on a draw of rows per task, so its prior alone is trained too.

    Per task: a context size n = 0 with probability ``p_empty``, else log-uniform on 1..H
    (n = ⌊exp(u·log(H + 1))⌋ clamped to 1..H, H = min(context_max, N − T)); a uniform draw of n + T
    rows without replacement, T = min(test_points, N − 1): the first n condition the last layer,
    the last T are scored by the posterior predictive. Mean over scored points, then over tasks.
    """
    L0 = basis.lam_chol()
    lam0 = L0 @ L0.T
    a0 = basis.alpha0
    losses = []
    for X, Y in tasks:
        N = X.shape[0]
        T = min(int(test_points), N - 1)
        H = max(0, min(int(context_max), N - T))
        u = torch.rand(2, generator=generator, dtype=DTYPE)
        if H == 0 or float(u[0]) < p_empty:
            n = 0
        else:
            n = int(min(max(math.floor(math.exp(float(u[1]) * math.log(H + 1))), 1), H))
        perm = torch.randperm(N, generator=generator)[:n + T]
        ctx, test = perm[:n], perm[n:]
        Phi = basis.phi(X[perm])
        Pc, Pt = Phi[:n], Phi[n:]
        lam_n = lam0 + Pc.T @ Pc
        Ln = torch.linalg.cholesky(lam_n)
        abar = torch.cholesky_solve(lam0 @ a0.T + Pc.T @ Y[ctx], Ln)  # (E, D)
        mean = Pt @ abar
        w = torch.linalg.solve_triangular(Ln, Pt.T, upper=False).pow(2).sum(0)  # (T,)
        var = noise_var.reshape(1, -1) * (1 + w).unsqueeze(-1)
        ll = (-0.5 * (LOG_2PI + torch.log(var) + (Y[test] - mean).pow(2) / var)).sum(-1)
        losses.append(-ll.mean())
    return torch.stack(losses).mean()


@torch.no_grad()
def holdout_log_density(basis: Basis, noise_var: Tensor, train, held_out) -> float:
    """Mean log predictive density of the held-out rows of every task (all outputs pooled): the
    task's BLR posterior from its training rows, under the basis prior (MMPC, MMPC-GP) or the learned
    prior (ALPaCA), predicting y = φᵀα + w (docs/method.md, "Held-out stopping")."""
    prior = basis.prior_gaussian(noise_var)
    total, count = 0.0, 0
    for (X, Y), (Xv, Yv) in zip(train, held_out):
        q = blr_posterior(basis.phi(X), Y, prior, noise_var)
        mean, var = predict_y(q, basis.phi(Xv), noise_var)  # (D, Nv)
        ll = -0.5 * (LOG_2PI + torch.log(var) + (Yv.T - mean).pow(2) / var)
        total += float(ll.sum())
        count += ll.numel()
    return total / max(count, 1)
