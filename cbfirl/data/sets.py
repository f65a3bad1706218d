"""Demonstrations, the safe set S_s and the potentially dangerous set S_pd.

Demonstrations are expert rollouts (all episodes in one batch). The safe set is drawn
from demonstration states (the paper's assumption that demonstrations are safe); the
potentially dangerous set is built from demonstration frames by moving the agent next to
one of its three nearest obstacles, as in the paper's code (REFERENCE.md), at an offset
from the paper's distribution scaled to the env's collision radius r:

    d in {0.01, 0.03, 0.07, 0.1, 0.125, 0.15, 0.2} * r / 0.07,
    with probabilities (0.3, 0.225, 0.175, 0.1, 0.1, 0.05, 0.05).

Offsets d < r are contacts already and keep the frame's velocity. Offsets d >= r are
made dangerous by the agent's velocity: it approaches the obstacle head-on so that, at
constant relative velocity, it is 0.1 r inside contact within ``approach_time`` (MACBF's
time-to-collision notion of danger); our barrier sees velocities, so it must learn
these too. Held-out copies of both sets come from held-out expert episodes.

Everything is cached under ``cache_dir / "data" / f"{env}-{key}.pt"`` with a key hashed
from the config, and written atomically (:mod:`cbfirl.io`), so an interrupted generation
never leaves a file that looks complete.

"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from cbfirl.envs import (
    ENV_NAMES,
    BatchedEnv,
    env_key,
    get_setting,
    make_env,
    obstacle_distances,
    sample_episodes,
)
from cbfirl.expert import Expert, ShieldConfig
from cbfirl.io import (
    default_cache_dir,
    digest,
    locked,
    mark_cache,
    notice,
    save_atomic,
    seal_problem,
)
from cbfirl.rollout import rollout
from solvers.config import ConfigError, memory_problem, require
from solvers.obstacles import ORACLE_FIELDS

DATA_VERSION = 1
"""Bumped whenever generation changes, so that stale caches are never reused."""

OFFSETS = (0.01, 0.03, 0.07, 0.1, 0.125, 0.15, 0.2)
OFFSET_PROBS = (0.3, 0.225, 0.175, 0.1, 0.1, 0.05, 0.05)
REFERENCE_RADIUS = 0.07


@dataclass(frozen=True)
class DataConfig:
    """What to generate for one environment; its hash is the cache key."""

    env: str
    """Environment name."""
    episodes: int = 200
    """Expert demonstration episodes."""
    heldout_episodes: int = 50
    """Further expert episodes, the source of the held-out state sets."""
    num_states: int = 1024
    """Size of each state set (safe and dangerous, training and held out)."""
    approach_time: float = 1.0
    """Dangerous approaching states reach contact within this many seconds."""
    seed: int = 0
    """Seed of the episodes and of the state-set sampling."""
    shield: ShieldConfig = field(default_factory=ShieldConfig)
    """The expert's shield."""

    def __post_init__(self) -> None:
        if self.env not in ENV_NAMES:
            raise ConfigError("env", f"must be one of {', '.join(ENV_NAMES)}, got {self.env!r}")
        require(self, positive=("episodes", "heldout_episodes", "num_states", "approach_time"))
        require(self, seeds=("seed",))
        setting = get_setting(self.env)
        nx = make_env(self.env).system.nx
        # demonstrations hold states, next states and observations of every step
        states = 3 * (self.episodes + self.heldout_episodes) * (setting.horizon + 1) * nx
        if (problem := memory_problem(8 * states)) is not None:
            raise ConfigError("episodes", f"{self.episodes} on {self.env} {problem}")

    def key(self) -> str:
        """Hash of the config and :data:`DATA_VERSION` (a plugin's env by its definition).

        The shield's fields added after datasets were cached count only away from the
        value those datasets were made with (:data:`solvers.obstacles.ORACLE_FIELDS`), so
        they keep their keys.
        """
        shield = {
            k: v
            for k, v in asdict(self.shield).items()
            if k not in ORACLE_FIELDS or ORACLE_FIELDS[k] != v
        }
        content = {"version": DATA_VERSION, **asdict(self), "shield": shield}
        return digest({**content, "env": env_key(self.env)})


@dataclass
class Dataset:
    """Demonstrations and state sets of one environment.

    Transitions are flattened episode-major: row ``i`` belongs to episode ``episode[i]``
    at step ``step[i]``; ``states`` and ``next_states`` are full states [M, nx],
    ``obs`` and ``next_obs`` observations [M, obs_dim], ``actions`` [M, nu].
    """

    obs: torch.Tensor
    actions: torch.Tensor
    next_obs: torch.Tensor
    states: torch.Tensor
    next_states: torch.Tensor
    episode: torch.Tensor
    step: torch.Tensor
    safe: torch.Tensor
    dangerous: torch.Tensor
    safe_heldout: torch.Tensor
    dangerous_heldout: torch.Tensor
    metadata: dict

    def episodes(self) -> dict[str, np.ndarray]:
        """The demonstrations episode by episode, as the field's datasets hold them.

        ``observations`` [E, T + 1, obs_dim] and ``states`` [E, T + 1, nx] (the final ones
        included), ``actions`` [E, T, nu], ``terminations`` and ``truncations`` [E, T]
        (none terminates; every episode is truncated at its last step).
        """
        e, t = int(self.episode.max()) + 1, self.horizon

        def with_final(now: torch.Tensor, after: torch.Tensor) -> np.ndarray:
            per = now.reshape(e, t, -1)
            return torch.cat([per, after.reshape(e, t, -1)[:, -1:]], dim=1).numpy()

        truncations = np.zeros((e, t), dtype=bool)
        truncations[:, -1] = True
        return {
            "observations": with_final(self.obs, self.next_obs),
            "states": with_final(self.states, self.next_states),
            "actions": self.actions.reshape(e, t, -1).numpy(),
            "terminations": np.zeros((e, t), dtype=bool),
            "truncations": truncations,
        }

    @property
    def scenarios(self) -> torch.Tensor:
        """The initial full states [E, nx] of the demonstration episodes."""
        return self.states[self.step == 0]

    @property
    def horizon(self) -> int:
        """Steps per demonstration episode."""
        return int(self.step.max()) + 1


def expert_rollout(
    env: BatchedEnv, x0: torch.Tensor, shield: ShieldConfig, *, progress: bool = False
):
    """Expert rollout from x0 with states and actions recorded."""
    return rollout(env, Expert.for_env(env, config=shield), x0, record=True, progress=progress)


def dangerous_states(
    env: BatchedEnv,
    frames: torch.Tensor,
    num: int,
    *,
    approach_time: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """``num`` potentially dangerous full states built from demonstration frames [M, nx].

    See the module docstring for the construction.
    """
    system, r = env.system, env.setting.collision_radius
    robot = system.robot
    pos = robot.pos
    x = frames[torch.randint(frames.shape[0], (num,), generator=generator)].clone()
    near = obstacle_distances(system, x).topk(3, largest=False).indices
    pick = near[torch.arange(num), torch.randint(3, (num,), generator=generator)]
    z = system.bodies(x)
    obstacle = z[torch.arange(num), pick + 1]

    probs = torch.tensor(OFFSET_PROBS)
    d = torch.tensor(OFFSETS)[torch.multinomial(probs, num, True, generator=generator)]
    d = d * (r / REFERENCE_RADIUS)
    direction = torch.randn(num, robot.dim, generator=generator)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    agent = z[:, 0]
    agent[:, pos] = obstacle[:, pos] + d[:, None] * direction

    # approaching states: head-on, 0.1 r inside contact by a time ttc <= approach_time
    approach = d >= r
    ttc = approach_time * (0.2 + 0.8 * torch.rand(num, generator=generator))
    speed = (d - 0.9 * r) / ttc
    velocities = system.velocities(z.reshape(num, system.nx))
    head_on = velocities[torch.arange(num), pick + 1] - speed[:, None] * direction
    agent[:, : robot.n] = robot.with_velocity(
        agent[:, : robot.n], torch.where(approach[:, None], head_on, velocities[:, 0])
    )
    return z.reshape(num, system.nx)


CONTACT_OFFSETS = (0.01, 0.03, 0.07)
CONTACT_PROBS = (0.5, 0.3, 0.2)
"""The authors' dangerous set as they ran it (``comb_cbf.py``): offsets and probabilities."""


def contact_states(
    env: BatchedEnv, frames: torch.Tensor, num: int, *, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """``num`` dangerous full states built the authors' way, and the obstacle of each.

    From a random demonstration frame [M, nx], the agent is moved next to one of its 3
    nearest obstacles: per axis, offset d / sqrt(dim) U(-1, 1) with d drawn from
    :data:`CONTACT_OFFSETS` (scaled by r / 0.07 for other collision radii r, so within
    r), and velocity -U v_ref along the same signs (toward the obstacle; v_ref = 1 map
    unit per second at r = 0.07). Every state is in contact with that obstacle, whose
    index [num] (0..N-1) labels it: the authors' barrier loss is per obstacle.
    """
    system, r = env.system, env.setting.collision_radius
    robot = system.robot
    x = frames[torch.randint(frames.shape[0], (num,), generator=generator)].clone()
    near = obstacle_distances(system, x).topk(3, largest=False).indices
    pick = near[torch.arange(num), torch.randint(3, (num,), generator=generator)]
    z = system.bodies(x)
    obstacle = z[torch.arange(num), pick + 1]
    scale = r / REFERENCE_RADIUS
    d = torch.tensor(CONTACT_OFFSETS)[
        torch.multinomial(torch.tensor(CONTACT_PROBS), num, True, generator=generator)
    ]
    signs = 2 * torch.rand(num, robot.dim, generator=generator) - 1
    agent = z[:, 0]
    agent[:, robot.pos] = obstacle[:, robot.pos] + (scale * d / robot.dim**0.5)[:, None] * signs
    agent[:, : robot.n] = robot.with_velocity(agent[:, : robot.n], -scale * signs)
    return z.reshape(num, system.nx), pick


def generate(config: DataConfig, *, progress: bool = False) -> Dataset:
    """Generate the dataset of ``config`` (no caching; see :func:`load_or_generate`).

    ``progress``: a progress report of the expert's rollouts on stderr.
    """
    setting = get_setting(config.env)
    gen = torch.Generator().manual_seed(config.seed)
    env = make_env(config.env, num_envs=config.episodes)
    x0 = sample_episodes(env.system, setting, config.episodes, gen)
    demo = expert_rollout(env, x0, config.shield, progress=progress)
    held_env = make_env(config.env, num_envs=config.heldout_episodes)
    held = expert_rollout(
        held_env,
        sample_episodes(env.system, setting, config.heldout_episodes, gen),
        config.shield,
        progress=progress,
    )

    T, E = demo.actions.shape[:2]
    states = demo.states[:-1].transpose(0, 1).reshape(E * T, -1)
    next_states = demo.states[1:].transpose(0, 1).reshape(E * T, -1)
    actions = demo.actions.transpose(0, 1).reshape(E * T, -1)
    held_states = held.states[:-1].transpose(0, 1).reshape(-1, env.system.nx)

    def sample(frames: torch.Tensor) -> torch.Tensor:
        return frames[torch.randperm(frames.shape[0], generator=gen)[: config.num_states]]

    kw = {"approach_time": config.approach_time, "generator": gen}
    m = demo.metrics()
    collided = int(demo.collided.sum()) + int(held.collided.sum())
    if collided:  # the barrier takes every demonstrated state as safe
        episodes = config.episodes + config.heldout_episodes
        notice(
            f"warning: on {config.env} the expert collided in {collided} of its {episodes} "
            f"episodes (success {m.success_rate:.3f}): its demonstrations, which the barrier "
            "takes as safe, are not; turn the shield's knobs (python -m cbfirl.data "
            "--shield.margin wider, --shield.horizon-s longer, --shield.directions more)"
        )
    return Dataset(
        obs=env.observe(states),
        actions=actions,
        next_obs=env.observe(next_states),
        states=states,
        next_states=next_states,
        episode=torch.arange(E).repeat_interleave(T),
        step=torch.arange(T).repeat(E),
        safe=sample(states),
        dangerous=dangerous_states(env, states, config.num_states, **kw),
        safe_heldout=sample(held_states),
        dangerous_heldout=dangerous_states(env, held_states, config.num_states, **kw),
        metadata={
            "config": asdict(config),
            "key": config.key(),
            "version": DATA_VERSION,
            "expert_success_rate": m.success_rate,
            "expert_collision_rate": m.collision_rate,
            "expert_collided_episodes": collided,
            "torch": str(torch.__version__),
        },
    )


def cache_path(config: DataConfig, cache_dir: Path | None = None) -> Path:
    """Where the dataset of ``config`` is cached."""
    return (cache_dir or default_cache_dir()) / "data" / f"{config.env}-{config.key()}.pt"


def load_or_generate(
    config: DataConfig, cache_dir: Path | None = None, *, progress: bool = False
) -> Dataset:
    """The dataset of ``config``, from the cache when present, else generated and cached.

    A cached file that fails its seal (corrupted, truncated, unsealed) is regenerated with
    a one-line notice; processes asking for one dataset at once generate it once.
    """
    path = cache_path(config, cache_dir)
    with locked(path.with_name(path.name + ".lock")):
        if path.exists():
            problem = seal_problem(path)
            if problem is None:
                try:
                    return Dataset(**torch.load(path, weights_only=True))
                except Exception as e:  # sealed by another toolkit version, say
                    problem = f"unreadable ({type(e).__name__})"
            notice(f"cache: {path}: {problem}; regenerating it")
        data = generate(config, progress=progress)
        save_atomic(asdict(data), path, seal=True)
        mark_cache(path.parent.parent)
    return data


