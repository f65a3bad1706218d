"""Rollouts and the metrics of every study, defined once.

A *policy* maps full states x [B, nx] to inputs [B, nu] (:class:`Policy`); learned
policies observe ``env.observe(x)`` themselves (:mod:`cbfirl.policies`). Metrics over a
set of episodes:

- success rate: fraction of episodes whose agent came within the success radius of its
  goal at any step;
- collision rate: fraction of episodes with at least one contact;
- collisions per episode: contact events (one per contiguous contact with one obstacle)
  per episode, the paper's "collision rate" column;
- mean time to goal: seconds until the first success, over the successful episodes.

Beside them every rollout counts contacts as the paper's code does
(``Rollout.paper_contacts``): one event per contiguous contact with *any* obstacle, none
while the agent is inside the goal radius. :func:`evaluate_scenarios` is the paper's
evaluation protocol: fixed scenarios (the demonstrations' own, whose obstacles then move
exactly as they did there, since an obstacle does not react to the agent) and, with a
stochastic policy, sampled actions.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
import torch

from cbfirl.cli import progress_bar
from cbfirl.envs import BatchedEnv, EnvSetting, make_env, sample_episodes
from solvers.config import UsageError, memory_problem

BATCH_SIZE = 500
"""Episodes simulated at once by default: a few MB of state on every env, and most of the
speed of a larger batch."""


class Policy(Protocol):
    """A policy on full states: x [B, nx] -> u [B, nu].

    A filtered policy also has ``stats()``, the totals of its filter (see
    :class:`cbfirl.policies.FilteredPolicy`), which the metrics summarise.
    """

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """The input at full states x."""
        ...


@dataclass(frozen=True)
class Metrics:
    """Summary of a set of episodes (see the module docstring)."""

    episodes: int
    success_rate: float
    collision_rate: float
    collisions_per_episode: float
    mean_time_to_goal: float
    infeasible_fraction: float | None = None
    """Filters only: fraction of filtered states whose QP needed slack."""
    mean_intervention: float | None = None
    """Filters only: mean |u - u_ref| over filtered states."""
    unsolved_fraction: float | None = None
    """Filters only: fraction of filtered states whose QP the backend failed to solve (the
    input fell back to the clipped reference)."""
    filter_us_per_step: float | None = None
    """Filters only: microseconds per filtered state (Lie derivatives, build, solve)."""


@dataclass
class Rollout:
    """Per-episode outcomes of :func:`rollout`; tensors have one entry per episode."""

    success: torch.Tensor
    collided: torch.Tensor
    contacts: torch.Tensor
    steps_to_goal: torch.Tensor
    dt: float
    states: torch.Tensor | None = None
    actions: torch.Tensor | None = None
    paper_contacts: torch.Tensor | None = None
    """Contact events counted the paper's way (module docstring), per episode."""

    def metrics(self) -> Metrics:
        """Summarise the episodes."""
        return summarize(self)

    def per_episode(self) -> dict[str, list[int]]:
        """Success, collision and contact count of every episode, as JSON-ready lists."""
        return {
            "success": self.success.int().tolist(),
            "collided": self.collided.int().tolist(),
            "contacts": self.contacts.tolist(),
        }


UNSOLVED_LIMIT = 0.01
"""The share of filtered states left unsolved past which a result is more the unfiltered
policy's than the filter's (their inputs fell back to it), and the command says so."""


def unsolved_warning(unsolved_fraction: float | None, where: str) -> str | None:
    """The warning line of a result whose filter left too many states unsolved, or None."""
    if unsolved_fraction is None or unsolved_fraction <= UNSOLVED_LIMIT:
        return None
    return (
        f"warning: {where}: the filter left {unsolved_fraction:.1%} of states unsolved (more "
        f"than {UNSOLVED_LIMIT:.0%}): their inputs fell back to the policy's, so these are "
        "largely the unfiltered policy's results"
    )


def summarize(r: Rollout) -> Metrics:
    """The metrics of the module docstring from per-episode outcomes."""
    reached = r.steps_to_goal[r.success].float()
    return Metrics(
        episodes=int(r.success.numel()),
        success_rate=r.success.float().mean().item(),
        collision_rate=r.collided.float().mean().item(),
        collisions_per_episode=r.contacts.float().mean().item(),
        mean_time_to_goal=(reached.mean().item() * r.dt) if reached.numel() else math.nan,
    )


def check_episodes(env_name: str | EnvSetting, episodes: int, *, steps: int = 1) -> None:
    """UsageError unless ``episodes`` of ``env_name``, ``steps`` states each, fit in memory.

    Sampling and simulating hold several state-sized tensors at once: 8 is a safe count.
    """
    env = make_env(env_name)
    if (problem := memory_problem(8 * 4 * episodes * steps * env.system.nx)) is not None:
        raise UsageError(f"--episodes {episodes} on {env.setting.name} {problem}")


def initial_states(env_name: str | EnvSetting, episodes: int, seed: int) -> torch.Tensor:
    """The ``episodes`` initial full states of evaluation seed ``seed`` (shared by methods)."""
    check_episodes(env_name, episodes)
    env = make_env(env_name)
    return sample_episodes(env.system, env.setting, episodes, torch.Generator().manual_seed(seed))


def rollout(
    env: BatchedEnv,
    policy: Policy,
    x0: torch.Tensor,
    *,
    record: bool = False,
    progress: bool = False,
) -> Rollout:
    """Run ``policy`` from initial states x0 [B, nx] (B = env.num_envs) to the horizon.

    With ``record`` the visited states [T + 1, B, nx] and actions [T, B, nu] are kept.
    """
    env.reset(state=x0)
    b = env.num_envs
    success = torch.zeros(b, dtype=torch.bool)
    collided = torch.zeros(b, dtype=torch.bool)
    contacts = torch.zeros(b, dtype=torch.long)
    paper_contacts = torch.zeros(b, dtype=torch.long)
    touching = torch.zeros(b, dtype=torch.bool)  # any obstacle in contact at the last step
    steps_to_goal = torch.full((b,), -1, dtype=torch.long)
    states, actions = [env.state], []
    steps = progress_bar(range(env.horizon), desc=env.setting.name, enabled=progress, leave=False)
    for t in steps:
        u = env.check_action(policy(env.state))
        _, _, _, _, info = env.step(u)
        steps_to_goal[info["success"] & ~success] = t + 1
        success |= info["success"]
        collided |= info["collision"]
        contacts += info["contacts"]
        paper_contacts += info["collision"] & ~touching & ~info["success"]
        touching = info["collision"]
        if record:
            states.append(env.state)
            actions.append(u)
    return Rollout(
        success=success,
        collided=collided,
        contacts=contacts,
        steps_to_goal=steps_to_goal,
        dt=env.system.dt,
        states=torch.stack(states) if record else None,
        actions=torch.stack(actions) if record else None,
        paper_contacts=paper_contacts,
    )


def evaluate_scenarios(
    env_name: str | EnvSetting,
    make_policy: Callable[[BatchedEnv], Policy],
    scenarios: torch.Tensor,
    *,
    episodes: int,
    seed: int,
    batch_size: int = BATCH_SIZE,
    progress: bool = False,
) -> tuple[Metrics, Rollout]:
    """The paper's protocol: ``episodes`` scenarios drawn from a fixed pool [E, nx].

    Scenarios are drawn with replacement by a generator seeded with ``seed``, which also
    seeds (a fork of) torch's generator for a stochastic policy's action samples. The outcomes' mean
    ``paper_contacts`` is the paper's "collision rate" column.
    """
    check_episodes(env_name, episodes)
    gen = torch.Generator().manual_seed(seed)
    x0 = scenarios[torch.randint(scenarios.shape[0], (episodes,), generator=gen)]
    with torch.random.fork_rng():  # the caller's stream goes on untouched
        torch.manual_seed(seed)
        return evaluate_episodes(
            env_name, make_policy, starts=x0, batch_size=batch_size, progress=progress
        )


def evaluate(
    env_name: str | EnvSetting, make_policy: Callable[[BatchedEnv], Policy], **options
) -> Metrics:
    """Metrics of :func:`evaluate_episodes` (same arguments), without the episodes."""
    return evaluate_episodes(env_name, make_policy, **options)[0]


def evaluate_episodes(
    env_name: str | EnvSetting,
    make_policy: Callable[[BatchedEnv], Policy],
    *,
    episodes: int = 100,
    seed: int = 0,
    batch_size: int = BATCH_SIZE,
    progress: bool = False,
    starts: torch.Tensor | None = None,
) -> tuple[Metrics, Rollout]:
    """Metrics over ``episodes`` episodes of evaluation seed ``seed``, and their outcomes.

    ``env_name``: a setting's name, or the :class:`~cbfirl.envs.EnvSetting` itself.

    ``make_policy`` builds the policy for each batch of episodes from its env. The
    episodes do not depend on ``batch_size``, but for the random draws of the obstacles'
    behaviours (:class:`cbfirl.envs.ObstacleMotion`): those of each batch are seeded from
    ``seed`` and its first episode. ``starts`` [E, nx]: these episodes instead.
    """
    x0 = initial_states(env_name, episodes, seed) if starts is None else starts
    parts, filter_stats = [], []
    for i, chunk in enumerate(x0.split(batch_size)):
        draws = int(np.random.SeedSequence([seed, i * batch_size]).generate_state(1)[0])
        env = make_env(env_name, num_envs=chunk.shape[0], seed=draws)
        policy = make_policy(env)
        parts.append(rollout(env, policy, chunk, progress=progress))
        if hasattr(policy, "stats"):
            filter_stats.append(policy.stats())
    outcomes = Rollout(
        success=torch.cat([p.success for p in parts]),
        collided=torch.cat([p.collided for p in parts]),
        contacts=torch.cat([p.contacts for p in parts]),
        steps_to_goal=torch.cat([p.steps_to_goal for p in parts]),
        dt=parts[0].dt,
        paper_contacts=torch.cat([p.paper_contacts for p in parts]),
    )
    metrics = summarize(outcomes)
    if filter_stats:
        n = sum(f["states"] for f in filter_stats)
        metrics = replace(
            metrics,
            infeasible_fraction=sum(f["infeasible"] for f in filter_stats) / n,
            mean_intervention=sum(f["intervention"] for f in filter_stats) / n,
            unsolved_fraction=sum(f["unsolved"] for f in filter_stats) / n,
            filter_us_per_step=1e6 * sum(f["seconds"] for f in filter_stats) / n,
        )
        if metrics.unsolved_fraction > 0:
            warnings.warn(
                f"{env_name}: the QP backend failed on {metrics.unsolved_fraction:.2%} of the "
                "filtered states; their inputs fell back to the clipped reference",
                RuntimeWarning,
                stacklevel=2,
            )
    return metrics, outcomes
