"""qp-loop: AIRL trained on with the QP safety filter in the loop, part of its environment.

Every training rollout's inputs pass through the filter on the barrier (``--filter.*``),
so that the policy may learn to plan around what the filter blocks; the policy's
likelihood is of its own actions, before the filter. Its metrics rows add the filter's
mean intervention |u - a| (``loop_intervention``).
"""

from __future__ import annotations

import torch

from cbfirl.io import default_cache_dir
from cbfirl.stages import Interventions, StageContext, StageHooks, TrainingStage, register_stage
from solvers.filters import Filter, make_filter


class LoopFilter:
    """The filter between a run's policy and its env: (x, a) -> u, with its interventions."""

    def __init__(self, safety_filter: Filter) -> None:
        self.filter, self.interventions = safety_filter, Interventions("loop_intervention")

    def __call__(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The filtered input u [B, nu] for the policy's actions at full states x."""
        u, info = self.filter(x, action)
        self.interventions.add(float(info["intervention"].mean()))
        return u


def hooks(context: StageContext) -> StageHooks:
    """The run's filter (``--filter.*``) between the policy and the env."""
    system, config = context.env.system, context.config.filter
    loop = LoopFilter(make_filter(system, context.barrier, config, cache_dir=default_cache_dir()))
    return StageHooks(context.airl, executed=loop, metrics=loop.interventions.metrics)


register_stage(
    TrainingStage(
        "qp-loop",
        "AIRL trained on with the QP filter in its rollouts (--filter.*)",
        hooks,
        label="QP-loop policy",
        filter=True,
        description="QP-loop policy: AIRL trained on for CBFIRL's iterations with the filter in "
        "its rollouts, evaluated alone; AIRL+QP-loop: that policy behind the filter.",
        deployed="qp",
        deployed_label="AIRL+QP-loop",
        cost={"paper": 60, "smoke": 1.6},
        sweep=("alpha", (1.0, 2.0, 5.0, 10.0, 20.0)),
    )
)
