r"""The TRPO step (Schulman et al. 2015): a natural-gradient step inside a hard KL bound.

The paper's generator (garage's TRPO, as its authors ran it): maximise a surrogate
objective L(theta) (minimise ``loss`` = -L, plus any regulariser such as CBFIRL's
w * L_derivative) subject to the mean KL divergence from the policy that sampled the
batch staying within delta:

    minimise loss(theta)   s.t.   KL(pi_old || pi_theta) <= delta.

On the quadratic model of the KL (its Fisher matrix F at theta_old) the step is

    s = F^-1 g  (conjugate gradient on Fisher-vector products, g = -grad loss),
    theta = theta_old + sqrt(2 delta / s^T F s) * beta^k * s,

with k the first backtrack (beta = 0.8) at which the loss decreases and the true KL is
within delta; no step is taken when none is. Because the step length is set by delta, a
large weight on a regulariser mostly sets the step's direction, not its size.

The policy is a diagonal Gaussian N(mu_theta(s), sigma_theta(s)), so F is exact in closed
form (:func:`gaussian_fisher`) rather than the Hessian of the KL by double backward.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn
from torch.distributions import Normal, kl_divergence

from solvers.config import require


@dataclass(frozen=True)
class TRPOConfig:
    """The TRPO step (defaults: garage's ``ConjugateGradientOptimizer``, the paper's code)."""

    max_kl: float = 0.01
    """The trust region delta: the most mean KL from the sampling policy (the paper's 0.01)."""
    cg_iterations: int = 10
    """Conjugate-gradient iterations of F^-1 g (garage: 10)."""
    cg_damping: float = 1e-5
    """Damping added to the Fisher matrix, F + damping I, for a well-posed solve (garage:
    1e-5)."""
    backtrack_ratio: float = 0.8
    """Shrinking of the step per line-search backtrack (garage: 0.8)."""
    max_backtracks: int = 15
    """Backtracks before the step is abandoned (garage: 15)."""

    def __post_init__(self) -> None:
        require(self, positive=("max_kl", "cg_iterations", "cg_damping", "max_backtracks"))
        require(self, fraction=("backtrack_ratio",))


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iterations: int
) -> torch.Tensor:
    """Approximate x = A^-1 b for a symmetric positive definite A given as ``matvec``."""
    x = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = r @ r
    for _ in range(iterations):
        if rr < 1e-20:  # converged: the residual is at round-off
            break
        ap = matvec(p)
        step = rr / (p @ ap)
        x += step * p
        r -= step * ap
        rr, previous = r @ r, rr
        p = r + (rr / previous) * p
    return x


def gaussian_fisher(
    distribution: Normal, params: list[nn.Parameter], damping: float
) -> Callable[[torch.Tensor], torch.Tensor]:
    r"""v -> (F + damping I) v, F the Fisher matrix of a diagonal Gaussian policy's mean KL.

    With the batch's means mu and standard deviations sigma [M, A] and J their Jacobian
    with respect to the parameters, the mean over the M states of KL(pi_old || pi_theta)
    has at theta_old (where its gradient is zero) the Hessian

        F = J^T diag(1 / sigma^2, 2 / sigma^2) J / M,

    which is applied as J v by the transpose of J^T u (a backward pass differentiated in
    u), then J^T by one backward pass, all on the graph of one forward pass. It equals the
    KL's Hessian by double backward (garage's Pearlmutter product) up to rounding, and
    costs less: it never differentiates through the KL (``docs/experiments.md``).
    """
    moments = torch.cat([distribution.mean, distribution.stddev], dim=-1)
    variance = distribution.stddev.detach().square()
    curvature = torch.cat([1 / variance, 2 / variance], dim=-1) / distribution.mean[..., 0].numel()
    u = torch.zeros_like(moments, requires_grad=True)
    jt_u = torch.cat(
        [g.reshape(-1) for g in torch.autograd.grad(moments, params, u, create_graph=True)]
    )

    def fisher_vector(v: torch.Tensor) -> torch.Tensor:
        (jv,) = torch.autograd.grad(jt_u, u, v, retain_graph=True)
        fv = torch.autograd.grad(moments, params, curvature * jv, retain_graph=True)
        return torch.cat([x.reshape(-1) for x in fv]) + damping * v

    return fisher_vector


def trpo_step(
    module: nn.Module,
    objective: Callable[[Normal], torch.Tensor],
    distribution: Callable[[], Normal],
    config: TRPOConfig,
    *,
    start: Normal | None = None,
    loss_before: torch.Tensor | None = None,
) -> dict[str, float]:
    """One TRPO step on ``module``'s parameters; returns what it did.

    ``distribution()`` is the policy's Gaussian over the batch at the module's current
    parameters and ``objective(dist)`` the loss to minimise given it (the sampling
    policy's log-probabilities held fixed inside it), so one forward pass serves the
    loss and the KL of every trial step. ``start``: ``distribution()`` already evaluated
    at the step's start, and ``loss_before`` the objective there, with their graphs.

    Returns
    -------
    dict
        ``loss_before``, ``loss_after``, ``kl`` (after the step), ``step_fraction``
        (beta^k, 0 when no step was accepted) and ``backtracks``.
    """
    params = [p for p in module.parameters() if p.requires_grad]
    old = nn.utils.parameters_to_vector(params).detach()
    now = distribution() if start is None else start
    loss_before = objective(now) if loss_before is None else loss_before
    # the graph is kept: the Fisher-vector products run on the same forward pass
    grad = torch.autograd.grad(loss_before, params, retain_graph=True)
    g = -torch.cat([x.reshape(-1) for x in grad]).detach()
    before = Normal(now.mean.detach(), now.stddev.detach())
    fisher_vector = gaussian_fisher(now, params, config.cg_damping)

    stats = {"loss_before": loss_before.item(), "backtracks": 0, "step_fraction": 0.0}
    if not torch.isfinite(g).all() or g.norm() == 0:
        return {**stats, "loss_after": stats["loss_before"], "kl": 0.0}
    s = conjugate_gradient(fisher_vector, g, config.cg_iterations)
    shs = s @ fisher_vector(s)
    full = torch.sqrt(2 * config.max_kl / shs.clamp_min(1e-12)) * s
    with torch.no_grad():
        for k in range(config.max_backtracks):
            fraction = config.backtrack_ratio**k
            nn.utils.vector_to_parameters(old + fraction * full, params)
            dist = distribution()
            new_loss = objective(dist).item()
            new_kl = kl_divergence(before, dist).sum(-1).mean().item()
            if new_loss < stats["loss_before"] and new_kl <= config.max_kl:
                accepted = {"backtracks": k, "step_fraction": fraction}
                return {**stats, **accepted, "loss_after": new_loss, "kl": new_kl}
        nn.utils.vector_to_parameters(old, params)  # no acceptable step: stay
    stats["backtracks"] = config.max_backtracks
    return {**stats, "loss_after": stats["loss_before"], "kl": 0.0}
