r"""AIRL through the filter: the QP safety filter as the last layer of the policy.

A differentiable safety layer in the spirit of BarrierNet (Xiao et al. 2023), trained by
AIRL's policy gradient. The policy's mean action is passed through the QP filter on the
barrier, and the policy is the Gaussian around the filtered mean:

    pi_theta(u | s) = N(u; F(u_max tanh mu_theta(s), x), sigma),
    F(u_ref, x) = argmin_u |u - u_ref|^2 + rho delta^2
                  s.t. L_f h_i(x) + L_g h_i(x) u + alpha h_i(x) + delta >= 0, |u| <= u_max,

so its likelihood is taken *through* the filter: log pi of each sampled input, and the
gradient of PPO's surrogate reaches theta through dF/du_ref
(:meth:`solvers.qp_filter.SafetyFilter.differentiable`, exact wherever the QP's active
set is locally constant; zero along a row's normal where the row is active, so the policy
is not pushed against a constraint it cannot move). The rollouts execute the sampled
input itself; the discriminator and the behaviour-cloning term score states' actions
under the same filtered Gaussian. The network's own mean mu_theta is what the run's
evaluation acts with (the policy alone); the studies deploy it behind the same filter,
where its action is F(mu_theta, x), the layer's output. The policy is unsquashed (a layer
on a tanh-squashed sample has no density), as the authors' runs are.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from cbfirl.io import default_cache_dir
from cbfirl.stages import Interventions, StageContext, StageHooks, TrainingStage, register_stage
from solvers.filters import make_filter


class FilterLayer:
    """(mean, x) -> F(mean, x): the filter as a torch function of the mean action."""

    def __init__(self, safety_filter) -> None:
        if not hasattr(safety_filter, "differentiable"):
            raise ValueError("the filter of a layer must have a differentiable form")
        self.filter, self.interventions = safety_filter, Interventions("layer_intervention")

    def __call__(self, mean: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """F(mean, x) [B, nu], with its graph to ``mean`` where gradients are on."""
        u = self.filter.differentiable(x, mean).to(mean.dtype)
        if not torch.is_grad_enabled():  # the rollouts' steps, not the updates' repeats
            self.interventions.add(float((u - mean).norm(dim=-1).mean()))
        return u


def hooks(context: StageContext) -> StageHooks:
    """The run's QP filter (``--filter.*``) as the policy's mean layer; the policy unsquashed."""
    for p in context.barrier.parameters():
        p.requires_grad_(False)  # the barrier is given, not trained: no gradient into it
    system, config = context.env.system, context.config.filter
    layer = FilterLayer(make_filter(system, context.barrier, config, cache_dir=default_cache_dir()))
    # AIRL's replay holds no states, which the filtered likelihood reads: its own replay only
    context.agent.replay = [b for b in context.agent.replay if "states" in b]
    return StageHooks(replace(context.airl, policy="gaussian"), mean_layer=layer,
                      metrics=layer.interventions.metrics)  # fmt: skip


register_stage(
    TrainingStage(
        "qp-through",
        "AIRL trained on with the QP filter as its policy's last layer, the gradient "
        "through it (--filter.*)",
        hooks,
        label="QP-through policy",
        filter=True,
        description="QP-through policy: AIRL trained on for CBFIRL's iterations with the filter "
        "as its policy's last layer (the likelihood and gradient through the QP), evaluated "
        "alone; AIRL through QP: that policy behind the filter.",
        deployed="qp",
        deployed_label="AIRL through QP",
        cost={"paper": 150, "smoke": 3.0},
        sweep=("alpha", (1.0, 5.0, 20.0)),
    )
)
