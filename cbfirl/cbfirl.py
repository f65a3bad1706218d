"""CBFIRL: AIRL's policy loss plus w times the CBF derivative loss (the paper's eqs. 4-5).

Starting from a trained AIRL agent (policy, value net and discriminator), AIRL goes on,
and every PPO minibatch adds

    L_derivative = mean_{x : h(x) >= 0} max(-(h(T(x, pi(x))) - h(x)) / dt - lambda h(x), 0)

where T is the differentiable Euler step of the full system, pi(x) the policy's
reparameterised action on the observation of x, and h = min over obstacles of the
frozen barrier h_w: L_combined = L_policy + w L_derivative. With h on positions and
velocities the action reaches h(T(x, u)) after one step (the paper's code needed a
two-step look-ahead because its h saw positions only).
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
    """w, the weight of the derivative loss. Racecar-8, seed 1, from one AIRL run (success
    0.87): w = 1 with lambda = 5 kept success (0.86) and cut collisions per episode by 15%;
    w >= 10 with lambda = 1 cut them by half or more but left the agent short of its goal."""
    lam: float = 5.0
    """lambda of the class-K function alpha(h) = lambda h (larger is less conservative)."""


def derivative_loss(
    barrier: Barrier, env: BatchedEnv, agent: Agent, states: torch.Tensor, lam: float
) -> torch.Tensor:
    """L_derivative of the module docstring on full states [M, nx] (0 if none has h >= 0)."""
    system = env.system
    with torch.no_grad():
        h = barrier.h(states)
        inside = h >= 0
    if not inside.any():
        return states.new_zeros(())
    x = states[inside]
    action, _ = agent.policy.sample(env.observe(x))
    h_next = barrier.h(system.step(x, action))
    deriv = (h_next - h[inside]) / system.dt + lam * h[inside]
    return torch.relu(-deriv).mean()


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
        return config.weight * derivative_loss(barrier, env, agent, minibatch["states"], config.lam)

    return term
