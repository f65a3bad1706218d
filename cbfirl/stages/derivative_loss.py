"""CBFIRL's stage: AIRL trained on with w L_derivative in every policy update (paper eq. 4).

At w = 0 it is the control that trains AIRL on for the same iterations without the loss;
the studies name those runs ``cbfirl-w0``.
"""

from __future__ import annotations

from cbfirl.cbf_loss import regularizer
from cbfirl.stages import StageContext, StageHooks, TrainingStage, register_stage


def hooks(context: StageContext) -> StageHooks:
    """The derivative loss on the barrier, as a term of every policy-update loss."""
    term = regularizer(context.barrier, context.env, context.agent.policy, context.config.cbfirl)
    return StageHooks(context.airl, term=term)


register_stage(
    TrainingStage(
        "cbfirl",
        "CBFIRL: AIRL trained on with the derivative loss on the barrier (--cbfirl.*)",
        hooks,
        label="CBFIRL",
        loss=True,
        colour="tab:blue",
    )
)
