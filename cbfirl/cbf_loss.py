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

**The authors' form** (their public code, ``REFERENCE.md``), :func:`authors_penalties`:
the condition over a look-ahead of k steps, in units of h rather than per second,

    d(x) = h(T^k(x, u)) - h(x) + k dt gamma h(x),    u = pi(x) held for the k steps,

penalised max(-d, 0) where h >= 0 and k_u max(m - d, 0) where h < 0, averaged over all
the states given (a random subset of the sampled paths, in their code 32), both terms
together. The obstacles follow their known drift during the look-ahead (the authors: one
recorded step, then constant velocity). Their numbers: k = 2, dt = 0.1 s, gamma = 0.5/s
(their d = h_2 - h + 0.1 h), k_u = 2, m = 1e-3. The two forms share
:func:`condition`: d = k dt c with c at gain gamma over k steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

import torch

from cbfirl.airl import (
    Advantages,
    AIRLConfig,
    Baseline,
    Generator,
    GeneratorReward,
    LineSearch,
    PolicyDistribution,
    Scenarios,
    TRPORatio,
)
from cbfirl.barrier import Barrier
from cbfirl.envs import BatchedEnv
from cbfirl.nets import GaussianPolicy
from solvers.config import ConfigError, require
from solvers.obstacles import ObstacleModel

CONSTANT_VELOCITY = ObstacleModel("constant-velocity")
"""The obstacles after the recorded step of the authors' look-ahead."""

AUTHORS_TRPO = {
    "trpo_ratio": "previous-step", "line_search": "states", "gae_lambda": 0.98,
    "generator_reward": "g", "baseline": "linear", "steps_per_iteration": 10_000,
    "train_horizon": 50,
}  # fmt: skip
"""The authors' TRPO stage beyond the generator the fidelity study already varies
(``CBFIRLConfig`` fields, YY-GX/CBFIRL at 16e85a1): the surrogate ratio against each step's
own start (irl_npo_comb.py:356, 486), one draw of the loss's states per step with its action
noise redrawn (irl_npo_comb.py:317-323), GAE lambda 0.98 (irl_trpo_comb.py:68), the
state reward g(s) (airl_state.py:238-243), garage's linear feature baseline
(train_trpo_cbf.py:216) and a batch of 10 000 steps in 50-step episodes
(train_trpo_cbf.py:292, :142)."""
AUTHORS_DISCRIMINATOR = {"disc_lr": 1e-2, "disc_batch": 32, "disc_noise": 0.0,
                         "replay_paths": 2000}  # fmt: skip
"""The discriminator during the authors' stage (``CBFIRLConfig`` fields): Adam 1e-2
(irl_npo_comb.py:242), batch 32 (airl_state.py:99), a replay of 2 000 paths
(train_trpo_cbf.py:166-170), no instance noise."""
AUTHORS_SCRIPTS = {
    "racecar-8": {"weight": 1000.0, "entropy_coef": 0.01, "iterations": 65, "max_kl": 0.001},
    "racecar-16": {"weight": 7500.0, "entropy_coef": 0.001, "iterations": 75, "max_kl": 0.01},
}  # fmt: skip
"""The stage's settings per env as the authors' shell scripts pass them to
train_trpo_cbf.py (``CBFIRLConfig`` fields; 10 TRPO steps per epoch in both):
racecar-16, run_trpo_cbf.sh:67-70 and :96 (w 7500, entropy 0.001, KL 0.01, 75 epochs);
racecar-8, the second of the two runs of 8obs_run_trpo_cbf.sh, :97-100 and :121 (w 1000,
entropy 0.01, KL 0.001, 65 epochs; its first run, :48-51 and :72, is ours at w 1000 and
entropy 0.01: 30 epochs at KL 0.01). Both scripts pass ``--is_freeze_discriminator 1``,
which train_trpo_cbf.py ignores (the lines that would use it, :173-183, are commented
out): the discriminator trains on (:data:`AUTHORS_DISCRIMINATOR`)."""
AUTHORS_LOSS = {"loss": "authors", "weight": 1000.0, "states": 32}
"""The derivative loss as the authors' code runs it (``CBFIRLConfig`` fields): their form
at w = 1000, over 32 random states of each update."""
AUTHORS_POLICY = {"policy_hidden": (32, 32), "normalise": False, "policy": "gaussian"}
"""The authors' policy (``AIRLConfig`` fields, for AIRL and so for the stage that fine-tunes
it): a Gaussian MLP of 2x32 on raw observations (train_trpo_cbf.py:160-162), with
:data:`AUTHORS_OBSERVATION` as its env's observation."""
AUTHORS_OBSERVATION = {"observation": "absolute"}
"""The authors' observation, an env option (:attr:`cbfirl.envs.EnvSetting.observation`):
the nearest obstacles' and the agent's absolute states, no goal (carEnv.py:87-88, 117-118)."""
AUTHORS_LOOKAHEAD = {"lookahead_obstacles": "recorded", "pad_last": True}
"""Their look-ahead's obstacles (``CBFIRLConfig`` fields): the recorded next step, then
constant velocity (comb_core.py:546-583), with each path's last step padded with zeros
(imitation_learning.py:74-84)."""


STAGE_AIRL_FIELDS = (
    "generator", "trpo_steps", "bc_coef", "scenarios", "entropy_coef", "advantages",
    "line_search", "policy", "trpo_ratio", "generator_reward", "gae_lambda", "disc_lr",
    "disc_batch", "disc_noise", "replay_paths", "baseline", "steps_per_iteration",
    "train_horizon",
)  # fmt: skip
"""The stage's fields that set AIRL's of the same name where not None
(:meth:`CBFIRLConfig.stage_airl`; ``max_kl`` sets ``trpo.max_kl``)."""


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
    loss: Literal["eq4", "authors"] = "eq4"
    """The derivative loss: ``eq4`` (the paper's equation 4, the fields above) or
    ``authors`` (their code's form, the fields below; module docstring). eq4: it is the
    paper's method as written."""
    lookahead: int = 2
    """``authors``: k, the steps of the look-ahead (theirs: 2, since their h saw positions)."""
    lookahead_obstacles: Literal["drift", "recorded"] = "drift"
    """``authors``: how the obstacles move over the look-ahead: ``drift`` (their own, known
    to the full state) or ``recorded`` (the sampled path's next state, then constant
    velocity: the authors', comb_core.py:546-583). Drift: the model of every other term."""
    pad_last: bool = False
    """``recorded``: a path's last step, whose next state the authors' batch lacks, padded
    with zeros (every obstacle at the origin, at rest: imitation_learning.py:74-84); off,
    the env's own final state."""
    gain: float = 0.5
    """``authors``: gamma, the class-K gain in 1/s (theirs: 0.5, their 0.1 h over 0.2 s)."""
    authors_unsafe_weight: float = 2.0
    """``authors``: k_u, the weight of their h < 0 term (theirs: 2)."""
    authors_unsafe_margin: float = 1e-3
    """``authors``: m, the rise of h over the look-ahead asked for where h < 0 (theirs:
    1e-3)."""
    states: int = 0
    """States the loss averages over at each update: 0, all of the update's (a PPO
    minibatch, or TRPO's whole batch); n, n of them drawn at random (the authors: 32)."""
    replacement: bool = False
    """Whether those n states are drawn with replacement (the authors: yes). Without: n
    distinct states, each update's loss over as many of them as it asks for."""
    generator: Generator | None = None
    """The stage's policy update, ``ppo`` or ``trpo`` (None: AIRL's, ``AIRLConfig.generator``;
    the authors: trpo)."""
    trpo_steps: int | None = None
    """The stage's TRPO steps per iteration (None: AIRL's; the authors: 10)."""
    bc_coef: float | None = None
    """The stage's behaviour-cloning weight (None: AIRL's ``bc_coef``; the authors: 0)."""
    scenarios: Scenarios | None = None
    """Where the stage's training episodes start (None: AIRL's, ``AIRLConfig.scenarios``;
    the authors: ``demonstrations``)."""
    entropy_coef: float | None = None
    """The stage's entropy bonus (None: AIRL's ``entropy_coef``; the authors: 0.01)."""
    advantages: Advantages | None = None
    """The stage's TRPO advantage normalisation (None: AIRL's, ``AIRLConfig.advantages``;
    the authors: ``per-step``)."""
    line_search: LineSearch | None = None
    """The stage's TRPO line-search draws (None: AIRL's, ``AIRLConfig.line_search``; the
    authors: ``redrawn``)."""
    policy: PolicyDistribution | None = None
    """The stage's policy distribution (None: AIRL's, ``AIRLConfig.policy``; the authors:
    ``gaussian``, unbounded)."""
    trpo_ratio: TRPORatio | None = None
    """What the stage's TRPO surrogate ratio is against (None: AIRL's,
    ``AIRLConfig.trpo_ratio``; the authors: ``previous-step``)."""
    generator_reward: GeneratorReward | None = None
    """The stage's generator reward (None: AIRL's, ``AIRLConfig.generator_reward``; the
    authors: ``g``)."""
    gae_lambda: float | None = None
    """The stage's GAE lambda (None: AIRL's, ``AIRLConfig.gae_lambda``; the authors: 0.98,
    irl_trpo_comb.py:68)."""
    disc_lr: float | None = None
    """The stage's discriminator step size (None: AIRL's; the authors: Adam 1e-2,
    irl_npo_comb.py:242)."""
    disc_batch: int | None = None
    """The stage's discriminator batch (None: AIRL's; the authors: 32, airl_state.py:99)."""
    disc_noise: float | None = None
    """The stage's instance noise (None: AIRL's; the authors: none, 0)."""
    replay_paths: int | None = None
    """The stage's replay in paths (None: AIRL's; the authors: 2 000)."""
    baseline: Baseline | None = None
    """The stage's GAE baseline (None: AIRL's, ``AIRLConfig.baseline``; the authors:
    ``linear``, garage's linear feature baseline, train_trpo_cbf.py:216)."""
    steps_per_iteration: int | None = None
    """The stage's batch in agent-steps (None: AIRL's; the authors: 10 000,
    train_trpo_cbf.py:292)."""
    train_horizon: int | None = None
    """The stage's training episodes' length (None: AIRL's; the authors: 50,
    train_trpo_cbf.py:142)."""
    max_kl: float | None = None
    """The stage's TRPO step size, the KL bound (None: AIRL's ``trpo.max_kl``; the authors:
    0.01 on racecar-16, 0.001 in their longer racecar-8 run, :data:`AUTHORS_SCRIPTS`)."""

    def __post_init__(self) -> None:
        require(self, positive=("iterations", "lookahead"))
        if self.lookahead_obstacles == "recorded" and self.loss != "authors":
            raise ConfigError("lookahead_obstacles", "recorded is the authors' form's; set loss "
                              "authors")  # fmt: skip
        if self.pad_last and self.lookahead_obstacles != "recorded":
            raise ConfigError("pad_last", "pads the recorded next state; set "
                              "lookahead_obstacles recorded")  # fmt: skip
        require(
            self,
            nonnegative=(
                "weight", "alpha", "unsafe_weight", "unsafe_margin", "gain",
                "authors_unsafe_weight", "authors_unsafe_margin", "states",
            ),
        )  # fmt: skip
        if self.entropy_coef is not None and not (
            math.isfinite(self.entropy_coef) and self.entropy_coef >= 0
        ):
            raise ConfigError("entropy_coef", f"must be non-negative, got {self.entropy_coef}")
        if self.trpo_steps is not None and self.trpo_steps < 1:
            raise ConfigError("trpo_steps", f"must be positive, got {self.trpo_steps}")
        if self.bc_coef is not None and not (math.isfinite(self.bc_coef) and self.bc_coef >= 0):
            raise ConfigError("bc_coef", f"must be non-negative, got {self.bc_coef}")
        if self.gae_lambda is not None and not 0 <= self.gae_lambda <= 1:
            raise ConfigError("gae_lambda", f"must be in [0, 1], got {self.gae_lambda}")
        for name in ("disc_lr", "disc_batch", "replay_paths", "max_kl", "steps_per_iteration",
                     "train_horizon"):  # fmt: skip
            if (value := getattr(self, name)) is not None and not value > 0:
                raise ConfigError(name, f"must be positive, got {value}")
        if self.disc_noise is not None and not self.disc_noise >= 0:
            raise ConfigError("disc_noise", f"must be non-negative, got {self.disc_noise}")

    def stage_airl(self, airl: AIRLConfig) -> AIRLConfig:
        """AIRL's config as the stage runs it: with the stage's generator, cloning and so on."""
        changes = {name: getattr(self, name) for name in STAGE_AIRL_FIELDS}
        changes = {k: v for k, v in changes.items() if v is not None}
        if self.max_kl is not None:
            changes["trpo"] = replace(airl.trpo, max_kl=self.max_kl)
        return replace(airl, **changes) if changes else airl


def condition(
    barrier: Barrier,
    env: BatchedEnv,
    x: torch.Tensor,
    u: torch.Tensor,
    gain: float,
    steps: int = 1,
    h: torch.Tensor | None = None,
) -> torch.Tensor:
    """c(x, u) = (h(T^k(x, u)) - h(x)) / (k dt) + gain h(x) [M], in units of h per second.

    T^k applies the Euler step k times holding u; the obstacles follow their drift.
    ``h``: h(x) when the caller has it already.
    """
    system = env.system
    h = barrier.h(x) if h is None else h
    ahead = x
    for _ in range(steps):
        ahead = system.step(ahead, u)
    return (barrier.h(ahead) - h) / (steps * system.dt) + gain * h


def recorded_ahead(env: BatchedEnv, x: torch.Tensor, u: torch.Tensor, x_next: torch.Tensor,
                   steps: int) -> torch.Tensor:  # fmt: skip
    """T^k(x, u) with the obstacles' first step the recorded one, then constant velocity.

    The agent takes k Euler steps holding u; the obstacles are x_next's [M, nx] (the sampled
    path's next state), then move at their velocity (the authors', comb_core.py:546-583).
    """
    system = env.system
    agent, obstacles = system.bodies(x)[:, 0], system.bodies(x_next)[:, 1:]
    for k in range(steps):
        agent = agent + system.dt * system.agent_rate(agent, u)
        if k:  # after the recorded step, at their velocity
            obstacles = obstacles + system.dt * CONSTANT_VELOCITY.drift(system, obstacles)
    return torch.cat([agent, obstacles.flatten(1)], 1)


def authors_penalties(
    barrier: Barrier,
    env: BatchedEnv,
    policy: GaussianPolicy,
    states: torch.Tensor,
    *,
    steps: int = 2,
    gain: float = 0.5,
    unsafe_weight: float = 2.0,
    unsafe_margin: float = 1e-3,
    next_states: torch.Tensor | None = None,
) -> torch.Tensor:
    """The summands [M] of the authors' derivative loss (module docstring) at every state.

    Defaults: their code's (two steps, 0.5/s, h < 0 term weight 2 with margin 1e-3 of h).
    ``next_states``: the recorded next states, for :func:`recorded_ahead` (None: the
    obstacles' drift).
    """
    with torch.no_grad():
        h = barrier.h(states)
        inside = h >= 0
    action, _ = policy.sample(env.observe(states))
    if next_states is None:
        d = steps * env.system.dt * condition(barrier, env, states, action, gain, steps)
    else:
        ahead = recorded_ahead(env, states, action, next_states, steps)
        d = barrier.h(ahead) - h + steps * env.system.dt * gain * h
    return torch.where(inside, torch.relu(-d), unsafe_weight * torch.relu(unsafe_margin - d))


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
    with torch.no_grad():
        h = barrier.h(states)
        inside = h >= 0
    if unsafe_weight == 0:
        states, h, inside = states[inside], h[inside], inside[inside]
        if not len(states):
            return states.new_zeros(0)
    action, _ = policy.sample(env.observe(states))
    c = condition(barrier, env, states, action, alpha, h=h)
    return torch.where(inside, torch.relu(-c), unsafe_weight * torch.relu(unsafe_margin - c))


def derivative_loss(penalty: torch.Tensor) -> torch.Tensor:
    """L_derivative from :func:`derivative_penalties`: their mean (0 when no state counts)."""
    return penalty.mean() if len(penalty) else penalty.new_zeros(())


def drawn_rows(minibatch: dict, keys: tuple[str, ...], count: int, replacement: bool) -> dict:
    """``keys``' rows of the minibatch: all, or ``count`` at random (torch's generator)."""
    n = minibatch["states"].shape[0]
    rows = None
    if count and replacement:
        rows = torch.randint(n, (count,))
    elif 0 < count < n:
        rows = torch.randperm(n)[:count]
    return {k: minibatch[k] if rows is None else minibatch[k][rows] for k in keys}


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

    recorded = ("next_states", "last") if config.lookahead_obstacles == "recorded" else ()

    def draw(minibatch: dict) -> dict:
        """The rows the loss averages over: all, or ``config.states`` of them at random."""
        rows = drawn_rows(minibatch, ("states", *recorded), config.states, config.replacement)
        if config.pad_last:  # the authors' padding: zeros after each path's last step
            rows["next_states"] = rows["next_states"] * ~rows["last"][:, None]
        return rows

    def term(minibatch: dict, drawn: bool = False) -> torch.Tensor:
        """``drawn``: the minibatch's states are the ones to average over (:func:`draw`'s)."""
        rows = minibatch if drawn else draw(minibatch)
        states = rows["states"]
        if config.loss == "authors":
            penalty = authors_penalties(
                barrier, env, policy, states, steps=config.lookahead, gain=config.gain,
                unsafe_weight=config.authors_unsafe_weight,
                unsafe_margin=config.authors_unsafe_margin, next_states=rows.get("next_states"),
            )  # fmt: skip
        else:
            penalty = derivative_penalties(
                barrier, env, policy, states, config.alpha, unsafe_weight=config.unsafe_weight,
                unsafe_margin=config.unsafe_margin,
            )  # fmt: skip
        loss = derivative_loss(penalty)
        # whether the loss was active at all: read by the PPO update into the metrics
        term.diagnostics = {
            "penalised_fraction": (penalty > 0).sum().item() / states.shape[0],
            "mean_penalty": loss.item(),
        }
        return config.weight * loss

    term.draw = draw  # TRPO's ``states`` line search draws them once per step
    return term
