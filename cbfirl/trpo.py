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
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from cbfirl.config import require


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


def trpo_step(
    module: nn.Module,
    loss: Callable[[], torch.Tensor],
    kl: Callable[[], torch.Tensor],
    config: TRPOConfig,
) -> dict[str, float]:
    """One TRPO step on ``module``'s parameters; returns what it did.

    ``loss()`` is the objective to minimise and ``kl()`` the mean KL from the sampling
    policy, both recomputed at the module's current parameters (the sampling policy's
    log-probabilities held fixed inside them).

    Returns
    -------
    dict
        ``loss_before``, ``loss_after``, ``kl`` (after the step), ``step_fraction``
        (beta^k, 0 when no step was accepted) and ``backtracks``.
    """
    params = [p for p in module.parameters() if p.requires_grad]
    old = nn.utils.parameters_to_vector(params).detach()
    loss_before = loss()
    grad = torch.autograd.grad(loss_before, params)
    g = -torch.cat([x.reshape(-1) for x in grad]).detach()

    kl_now = kl()
    kl_grad = torch.cat(
        [x.reshape(-1) for x in torch.autograd.grad(kl_now, params, create_graph=True)]
    )

    def fisher_vector(v: torch.Tensor) -> torch.Tensor:
        # F v is the gradient of (grad KL . v) at theta_old, where grad KL itself is zero
        hv = torch.autograd.grad(kl_grad @ v, params, retain_graph=True)
        return torch.cat([x.reshape(-1) for x in hv]).detach() + config.cg_damping * v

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
            new_loss, new_kl = loss().item(), kl().item()
            if new_loss < stats["loss_before"] and new_kl <= config.max_kl:
                accepted = {"backtracks": k, "step_fraction": fraction}
                return {**stats, **accepted, "loss_after": new_loss, "kl": new_kl}
        nn.utils.vector_to_parameters(old, params)  # no acceptable step: stay
    stats["backtracks"] = config.max_backtracks
    return {**stats, "loss_after": stats["loss_before"], "kl": 0.0}
