"""CBFIRL's loss: AIRL's policy loss plus w times the CBF derivative loss (eqs. 4-5).

Starting from a trained AIRL agent (policy, value net and discriminator), AIRL goes on,
and every PPO minibatch adds

    L_derivative = mean_x [ 1{h(x) >= 0} max(-c(x), 0) + k 1{h(x) < 0} max(eps - c(x), 0) ],
    c(x) = (h(T(x, pi(x))) - h(x)) / dt + alpha h(x),

where T is the differentiable Euler step of the full system, pi(x) the policy's
reparameterised action on the observation of x, and h = min over obstacles of the
frozen barrier h_w: L_combined = L_policy + w L_derivative. The first term is the
paper's equation 4 (states in the safe set); the second, weight k, is in the paper's
code (REFERENCE.md: k = 2, margin 1e-3 per step of 0.1 s) and off by default: outside
the safe set it makes the policy raise h, where equation 4 alone gives no gradient.
With h on positions and velocities the action reaches h(T(x, u)) after one step (the
paper's code needed a two-step look-ahead because its h saw positions only).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from cbfirl.barrier import Barrier
from cbfirl.cli import require
from cbfirl.envs import BatchedEnv
from cbfirl.nets import GaussianPolicy


@dataclass(frozen=True)
class CBFIRLConfig:
    """Hyper-parameters of the CBFIRL stage (AIRL's own are in ``AIRLConfig``)."""

    iterations: int = 30
    """Policy iterations after AIRL's."""
    weight: float = 1.0
    """w, the weight of the derivative loss: 1 kept AIRL's success where larger weights
    cost it first (validation episodes, ``docs/experiments.md``)."""
    alpha: float = 5.0
    """Class-K gain of alpha(h) = alpha h in 1/s (0: h may never fall; larger is less
    conservative): at 5, h may fall by half in one 0.1 s step."""
    unsafe_weight: float = 0.0
    """k, the weight of the condition at states with h < 0 (the paper's code: 2). Off, the
    paper's equation 4 alone: k = 2 gave no clear gain on validation episodes
    (``docs/experiments.md``)."""
    unsafe_margin: float = 0.01
    """eps: at states with h < 0, h must rise by this much per second (the code's 1e-3 per
    step of dt = 0.1)."""

    def __post_init__(self) -> None:
        require(self, positive=("iterations",))
        require(self, nonnegative=("weight", "alpha", "unsafe_weight", "unsafe_margin"))


def derivative_penalties(
    barrier: Barrier,
    env: BatchedEnv,
    policy: GaussianPolicy,
    states: torch.Tensor,
    alpha: float,
    *,
    unsafe_weight: float = 0.0,
    unsafe_margin: float = 0.0,
) -> torch.Tensor:
    """The summands of L_derivative (module docstring) at the full states [M, nx] that count.

    With ``unsafe_weight`` 0 only the states with h >= 0 count, so fewer than M may come
    back (none when none is in the safe set).
    """
    system = env.system
    with torch.no_grad():
        h = barrier.h(states)
        inside = h >= 0
    if unsafe_weight == 0:
        states, h, inside = states[inside], h[inside], inside[inside]
        if not len(states):
            return states.new_zeros(0)
    action, _ = policy.sample(env.observe(states))
    h_next = barrier.h(system.step(states, action))
    condition = (h_next - h) / system.dt + alpha * h
    return torch.where(
        inside, torch.relu(-condition), unsafe_weight * torch.relu(unsafe_margin - condition)
    )


def derivative_loss(
    barrier: Barrier,
    env: BatchedEnv,
    policy: GaussianPolicy,
    states: torch.Tensor,
    alpha: float,
    *,
    unsafe_weight: float = 0.0,
    unsafe_margin: float = 0.0,
) -> torch.Tensor:
    """L_derivative of the module docstring on full states [M, nx] (0 when no state counts)."""
    penalty = derivative_penalties(
        barrier,
        env,
        policy,
        states,
        alpha,
        unsafe_weight=unsafe_weight,
        unsafe_margin=unsafe_margin,
    )
    return penalty.mean() if len(penalty) else states.new_zeros(())


def regularizer(
    barrier: Barrier, env: BatchedEnv, policy: GaussianPolicy, config: CBFIRLConfig
) -> Callable[[dict], torch.Tensor] | None:
    """The term CBFIRL adds to each PPO minibatch loss: w L_derivative on its states.

    After each call its ``diagnostics`` hold the fraction of the minibatch's states that
    were penalised and the mean penalty (L_derivative), for the run's metrics.

    None when w = 0: the stage is then AIRL trained on for the same iterations, the
    control that separates the derivative loss from the extra training.
    """
    if config.weight == 0:
        return None
    for p in barrier.parameters():
        p.requires_grad_(False)  # the barrier is frozen

    def term(minibatch: dict) -> torch.Tensor:
        states = minibatch["states"]
        penalty = derivative_penalties(
            barrier,
            env,
            policy,
            states,
            config.alpha,
            unsafe_weight=config.unsafe_weight,
            unsafe_margin=config.unsafe_margin,
        )
        loss = penalty.mean() if len(penalty) else states.new_zeros(())
        # whether the loss was active at all: read by the PPO update into the metrics
        term.diagnostics = {
            "penalised_fraction": (penalty > 0).sum().item() / states.shape[0],
            "mean_penalty": loss.item(),
        }
        return config.weight * loss

    return term
