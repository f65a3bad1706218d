"""CBFIRL: AIRL's policy loss plus w times the CBF derivative loss (the paper's eqs. 4-5).

Starting from a trained AIRL agent (policy, value net and discriminator), AIRL goes on,
and every PPO minibatch adds

    L_derivative = mean_x [ 1{h(x) >= 0} max(-c(x), 0) + k 1{h(x) < 0} max(eps - c(x), 0) ],
    c(x) = (h(T(x, pi(x))) - h(x)) / dt + lambda h(x),

where T is the differentiable Euler step of the full system, pi(x) the policy's
reparameterised action on the observation of x, and h = min over obstacles of the
frozen barrier h_w: L_combined = L_policy + w L_derivative. The first term is the
paper's equation 4 (states in the safe set); the second, weight k, is in the paper's
code (REFERENCE.md: k = 2, margin 1e-3 per step of 0.1 s) and off by default: outside
the safe set it makes the policy raise h. Why it might matter: in the study only 6-21%
of contacts begin right after a state with h >= 0; before the rest h had been negative
for a median of 6 steps (17 on the drone), where equation 4 alone gives the policy no
gradient (``python -m studies.diagnose``). With h on positions and velocities the
action reaches h(T(x, u)) after one step (the paper's code needed a two-step look-ahead
because its h saw positions only).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from cbfirl.airl import Agent
from cbfirl.barrier import Barrier
from cbfirl.envs import BatchedEnv


@dataclass(frozen=True)
class CBFIRLConfig:
    """Hyper-parameters of the CBFIRL stage (AIRL's own are in ``AIRLConfig``)."""

    iterations: int = 30
    """Policy iterations after AIRL's."""
    weight: float = 1.0
    """w, the weight of the derivative loss. Racecar-8, seed 1, from one AIRL run of the
    earlier behaviour-cloning weight 0.05 (success 0.87): w = 1 with lambda = 5 kept
    success (0.86) and cut collisions per episode by 15%; w >= 10 with lambda = 1 cut them
    by half or more but left the agent short of its goal. On the current AIRL, racecar-16
    validation episodes: w = 10 and 30 cost success first (README, Reproduced Table 1)."""
    lam: float = 5.0
    """lambda of the class-K function alpha(h) = lambda h (larger is less conservative)."""
    unsafe_weight: float = 0.0
    """k, the weight of the condition at states with h < 0 (the paper's code: 2). Off, the
    paper's equation 4 alone: on validation episodes (evaluation seed 1, racecar-16 AIRL
    seeds 1-2, success 0.92 / 0.91, collisions per episode 0.89 / 0.96), k = 2 with w = 1
    gave 0.94 / 0.93 and 0.85 / 0.95, with w = 3 0.94 / 0.94 and 0.88 / 0.92, against
    0.94 / 0.89 and 0.86 / 0.91 for equation 4 with w = 1: no clear gain."""
    unsafe_margin: float = 0.01
    """eps: at states with h < 0, h must rise by this much per second (the code's 1e-3 per
    step of dt = 0.1)."""


def derivative_loss(
    barrier: Barrier,
    env: BatchedEnv,
    agent: Agent,
    states: torch.Tensor,
    lam: float,
    *,
    unsafe_weight: float = 0.0,
    unsafe_margin: float = 0.0,
) -> torch.Tensor:
    """L_derivative of the module docstring on full states [M, nx].

    With ``unsafe_weight`` 0 only the states with h >= 0 count (0 if there are none).
    """
    system = env.system
    with torch.no_grad():
        h = barrier.h(states)
        inside = h >= 0
    if unsafe_weight == 0:
        if not inside.any():
            return states.new_zeros(())
        states, h, inside = states[inside], h[inside], inside[inside]
    action, _ = agent.policy.sample(env.observe(states))
    h_next = barrier.h(system.step(states, action))
    condition = (h_next - h) / system.dt + lam * h
    penalty = torch.where(
        inside, torch.relu(-condition), unsafe_weight * torch.relu(unsafe_margin - condition)
    )
    return penalty.mean()


def regularizer(
    barrier: Barrier, env: BatchedEnv, agent: Agent, config: CBFIRLConfig
) -> Callable[[dict], torch.Tensor] | None:
    """The term CBFIRL adds to each PPO minibatch loss: w L_derivative on its states.

    None when w = 0: the stage is then AIRL trained on for the same iterations, the
    control that separates the derivative loss from the extra training.
    """
    if config.weight == 0:
        return None
    for p in barrier.parameters():
        p.requires_grad_(False)  # the barrier is frozen

    def term(minibatch: dict) -> torch.Tensor:
        loss = derivative_loss(
            barrier,
            env,
            agent,
            minibatch["states"],
            config.lam,
            unsafe_weight=config.unsafe_weight,
            unsafe_margin=config.unsafe_margin,
        )
        return config.weight * loss

    return term
