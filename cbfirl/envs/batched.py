"""The batched env: B episodes of one setting simulated as one tensor.

The step is the differentiable Euler step of the full system; the observation is computed
from the full state alone (:func:`observe`, the package docstring); episodes' starts are
drawn by :func:`sample_episodes` under the setting's conditions, and the obstacles move by
their behaviour (:class:`ObstacleMotion`).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from cbfirl.envs.settings import (
    EnvSetting,
    check_setting,
    format_value,
    get_setting,
    start_bytes,
)
from cbfirl.systems import FullSystem, make_system
from solvers.config import UsageError, check_seed, memory_problem


def observe(
    system: FullSystem, setting: EnvSetting, x: torch.Tensor, sq_dist: torch.Tensor | None = None
) -> torch.Tensor:
    """Observation s [B, obs_dim] of full states x [B, nx] (see the module docstring).

    ``sq_dist`` [B, N], the squared agent-obstacle distances, saves recomputing them.
    """
    if sq_dist is None:
        sq_dist = squared_distances(system, x)
    if setting.observation == "absolute":
        return _absolute(system, setting, x, sq_dist)
    n = system.robot.readout_dim
    z = system.readouts(x)
    agent = z[..., 0, :]
    own = system.agent_error(x)
    k = min(setting.num_observed, system.num_obstacles, setting.observed_limit or math.inf)
    nearest, order = torch.sort(sq_dist, dim=-1)
    nearest, order = nearest[..., :k], order[..., :k]
    rows = order.unsqueeze(-1).expand(*order.shape, n)
    rel = torch.gather(z[..., 1:, :], -2, rows) - agent.unsqueeze(-2)
    mask = (nearest < setting.observation_radius**2).to(x.dtype).unsqueeze(-1)
    slots = torch.cat([rel * mask, mask], dim=-1)
    if k < setting.num_observed:
        pad = slots.new_zeros(*slots.shape[:-2], setting.num_observed - k, n + 1)
        slots = torch.cat([slots, pad], dim=-2)
    return torch.cat([own, slots.flatten(-2)], dim=-1)


def _absolute(system: FullSystem, setting: EnvSetting, x: torch.Tensor, sq_dist: torch.Tensor):
    """The authors' observation: the K nearest obstacles' states, then the agent's.

    As they are: no goal, no mask (``carEnv.py``'s ``remove_dist_obs``).
    """
    z = system.bodies(x)[..., : system.robot.n]  # each body's state, without its goal
    k = observed_bodies(system, setting)
    order = torch.sort(sq_dist, dim=-1, stable=True).indices[..., :k]
    rows = order.unsqueeze(-1).expand(*order.shape, z.shape[-1])
    nearest = torch.gather(z[..., 1:, :], -2, rows)
    return torch.cat([nearest, z[..., :1, :]], dim=-2).flatten(-2)


def observed_bodies(system: FullSystem, setting: EnvSetting) -> int:
    """The obstacles an ``absolute`` observation holds: the K nearest, or all if fewer."""
    return min(setting.num_observed, system.num_obstacles)


def squared_distances(system: FullSystem, x: torch.Tensor) -> torch.Tensor:
    """Squared distance [B, N] from the agent to every obstacle."""
    z = system.bodies(x)
    total = None
    for i in range(system.robot.dim):  # per coordinate: ~2x faster than a reduction over 2-3
        d = z[..., 1:, i] - z[..., :1, i]
        total = d * d if total is None else total + d * d
    return total


def obstacle_distances(system: FullSystem, x: torch.Tensor) -> torch.Tensor:
    """Distance [B, N] from the agent to every obstacle."""
    return squared_distances(system, x).sqrt()


MAX_REDRAWS = 1000
"""Rounds of redraws of :func:`sample_episodes` before it gives up on a setting's start
conditions: 20,000 episodes of any built-in setting took at most an eighth of it
(``docs/experiments.md``)."""


class SceneError(UsageError, ValueError):
    """Episodes a setting cannot give: start conditions no redraw meets, or too many to draw.

    Bad input, so a one-line error of every command.
    """


def _cannot_draw(setting: EnvSetting, short, crowded, parked, episodes: int):
    """The SceneError of start conditions that :data:`MAX_REDRAWS` rounds did not meet."""
    bodies = {
        "min_agent_travel": int(short[:, 0].sum()),
        "min_obstacle_travel": int(short[:, 1:].sum()),
        "start_separation": int(crowded.sum()),
        "clearance": int(parked.sum()),
    }
    failing = sorted((n, name) for name, n in bodies.items() if n)[::-1]  # the worst first
    words = [f"{name}={format_value(getattr(setting, name))} ({n} bodies)" for n, name in failing]
    raise SceneError(
        f"env {setting.name!r}: after {MAX_REDRAWS} rounds of redraws {episodes} episodes' "
        f"starts still fail {', '.join(words)}, with goal_offset="
        f"{format_value(setting.goal_offset)} in a map of {format_value(setting.map_size)}: "
        "relax them or enlarge the map"
    )


def _goals(start: torch.Tensor, u: torch.Tensor, offset: float, extent: torch.Tensor):
    """Goals: the starts plus offsets (2 u - 1) offset per axis, u uniform, kept in the map."""
    return (start + (2 * u - 1) * offset).clamp(torch.zeros(len(extent)), extent)


def _failing(s, g, setting: EnvSetting, min_travel, earlier_or_self):
    """Which bodies of starts s, goals g [B, N + 1, d] fail each condition: three [B, N + 1]."""
    # a body too close to an earlier one is redrawn (random sequential addition)
    gap = (s[:, :, None] - s[:, None, :]).norm(dim=-1).masked_fill(earlier_or_self, math.inf)
    short = (g - s).norm(dim=-1) < min_travel
    crowded = gap.min(-1).values < setting.start_separation
    # the agent's goal must stay free: no obstacle may park on it
    parked = torch.zeros_like(short)
    parked[:, 1:] = (g[:, 1:] - g[:, :1]).norm(dim=-1) < setting.clearance
    return short, crowded, parked


def sample_episodes(
    system: FullSystem, setting: EnvSetting, num: int, generator: torch.Generator
) -> torch.Tensor:
    """Draw ``num`` initial full states [num, nx], all bodies at rest.

    As in MACBF, every body starts uniformly in the map, at least ``start_separation``
    from every other, and its goal is its start plus a uniform offset in
    [-goal_offset, goal_offset] per axis, kept inside the map. The agent travels at least
    ``min_agent_travel`` and every obstacle at least ``min_obstacle_travel``; no obstacle
    goal lies within ``clearance`` of the agent's goal (an obstacle parked there would
    make the task infeasible). Rejected bodies are redrawn until all are valid, for at
    most :data:`MAX_REDRAWS` rounds: conditions that cannot be met are a
    :class:`SceneError` naming them.
    """
    robot, n_obs = system.robot, system.num_obstacles
    L = setting.map_size
    d = robot.dim
    if (problem := memory_problem(start_bytes(d, num, n_obs))) is not None:
        raise SceneError(
            f"env {setting.name!r}: drawing {num} episodes' starts among {n_obs} obstacles "
            f"{problem}; draw fewer episodes at once, or use fewer obstacles"
        )
    extent = torch.tensor([L, L, setting.map_height][:d])

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=generator)

    start = uniform(num, n_obs + 1, d) * extent
    goal = _goals(start, uniform(num, n_obs + 1, d), setting.goal_offset, extent)
    min_travel = torch.full((n_obs + 1,), setting.min_obstacle_travel)
    min_travel[0] = setting.min_agent_travel
    earlier_or_self = torch.ones(n_obs + 1, n_obs + 1, dtype=torch.bool).triu()
    # Only episodes with a body redrawn in the last round are checked again (kept apart,
    # compacted every round): the others are valid for good. The redrawn bodies, in
    # episode-major order, are those of a check of every episode, so the draws (and the
    # episodes of a seed) do not depend on it.
    active, s, g = torch.arange(num), start, goal
    for round_ in range(MAX_REDRAWS + 1):
        short, crowded, parked = _failing(s, g, setting, min_travel, earlier_or_self)
        bad = short | crowded | parked
        retry = bad.any(-1)
        valid = ~retry
        start[active[valid]], goal[active[valid]] = s[valid], g[valid]
        active, s, g, bad = active[retry], s[retry], g[retry], bad[retry]
        k = int(bad.sum())
        if k == 0:
            break
        if round_ == MAX_REDRAWS:
            _cannot_draw(setting, short[retry], crowded[retry], parked[retry], len(active))
        s[bad] = uniform(k, d) * extent
        g[bad] = _goals(s[bad], uniform(k, d), setting.goal_offset, extent)

    body = torch.zeros(num, system.num_bodies, system.body_dim)
    body[..., robot.pos] = start
    body[..., robot.n :] = goal
    return body.reshape(num, system.nx)


class ObstacleMotion:
    """The obstacles' steps under a behaviour other than ``lqr-to-goal`` (the module docstring).

    Its random draws come from a generator of its own, seeded from the env's seed, and
    are the same in number at every step, so that a seed gives the same episodes.
    ``goal_switches`` [B] counts each episode's new goals.
    """

    def __init__(self, system: FullSystem, setting: EnvSetting, num_envs: int, seed: int) -> None:
        self.system, self.setting = system, setting
        robot = system.robot
        self.extent = torch.tensor([setting.map_size] * 2 + [setting.map_height])[: robot.dim]
        self.switch_probability = min(1.0, setting.goal_switches / setting.horizon)
        pursuers = max(1, round(setting.pursuers * system.num_obstacles))
        self.pursuers = pursuers if setting.pursuers > 0 else 0
        self.generator = torch.Generator()
        self.reseed(seed)
        self.goal_switches = torch.zeros(num_envs, dtype=torch.long)

    def reseed(self, seed: int) -> None:
        """Seed the draws from the env's seed (a stream apart from the episodes')."""
        self.generator.manual_seed(int(np.random.SeedSequence([seed, 1]).generate_state(1)[0]))

    def reset(self, num_envs: int) -> None:
        """Count the goal switches of new episodes from zero."""
        self.goal_switches = torch.zeros(num_envs, dtype=torch.long)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The next full state [B, nx] under the agent's inputs u [B, nu]."""
        system, setting, robot = self.system, self.setting, self.system.robot
        n, pos = robot.n, robot.pos
        z = system.bodies(x).clone()
        if setting.behaviour == "goal-switching":
            b, m = z.shape[0], system.num_obstacles
            switch = torch.rand(b, m, generator=self.generator) < self.switch_probability
            offset = 2 * torch.rand(b, m, robot.dim, generator=self.generator) - 1
            goal = (z[:, 1:, pos] + offset * setting.goal_offset).clamp(
                torch.zeros(robot.dim), self.extent
            )
            # the agent's goal stays free, as at the start (sample_episodes); a draw that
            # the map's edge clamps back onto the old goal is no switch
            switch &= (goal - z[:, :1, n:]).norm(dim=-1) >= setting.clearance
            switch &= (goal != z[:, 1:, n:]).any(-1)
            z[:, 1:, n:] = torch.where(switch[..., None], goal, z[:, 1:, n:])
            self.goal_switches += switch.sum(-1)
        elif setting.behaviour == "pursuit":
            z[:, 1 : 1 + self.pursuers, n:] = z[:, :1, pos]
        nxt = system.bodies(system.step(z.reshape(x.shape), u)).clone()
        if setting.behaviour == "pursuit":  # the pursuers' inputs within the bound
            chase = z[:, 1 : 1 + self.pursuers]
            s = chase[..., :n]
            f, g = robot.dynamics_torch(s)
            command = robot.controller_torch(s, chase[..., n:])
            command = torch.maximum(torch.minimum(command, system.u_max), system.u_min)
            rate = f + (g @ command.unsqueeze(-1)).squeeze(-1)
            nxt[:, 1 : 1 + self.pursuers, :n] = s + system.dt * rate
        elif setting.behaviour == "noisy":
            s = z[:, 1:, :n]
            _, g = robot.dynamics_torch(s)
            w = torch.randn(*s.shape[:-1], system.nu, generator=self.generator)
            w = w * setting.obstacle_noise * system.u_max
            nxt[:, 1:, :n] += system.dt * (g @ w.unsqueeze(-1)).squeeze(-1)
        return nxt.reshape(x.shape)


class BatchedEnv:
    """B episodes of one setting, simulated as one tensor.

    Parameters
    ----------
    setting
        The environment setting.
    num_envs
        Number of episodes B simulated together.
    seed
        Seed of the episode generator; :meth:`reset` draws the next B episodes from it.
        It seeds the obstacles' random behaviours too (:class:`ObstacleMotion`).
    device
        Torch device of the state.
    """

    def __init__(
        self, setting: EnvSetting, *, num_envs: int = 1, seed: int = 0, device: str = "cpu"
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        check_seed(seed)
        self.setting = setting
        self.system = make_system(setting.robot, num_obstacles=setting.num_obstacles)
        self.num_envs = num_envs
        self.device = torch.device(device)
        r = self.system.robot.readout_dim
        self.obs_dim = r + setting.num_observed * (r + 1)
        if setting.observation == "absolute":
            self.obs_dim = (observed_bodies(self.system, setting) + 1) * self.system.robot.n
        self.horizon = setting.horizon
        self._generator = torch.Generator().manual_seed(seed)
        self.motion = None
        if setting.behaviour != "lqr-to-goal":
            self.motion = ObstacleMotion(self.system, setting, num_envs, seed)
        self.state: torch.Tensor | None = None
        self.t = 0

    def __repr__(self) -> str:
        return f"BatchedEnv({self.setting.name!r}, num_envs={self.num_envs})"

    def observe(self, x: torch.Tensor, sq_dist: torch.Tensor | None = None) -> torch.Tensor:
        """Observation [B, obs_dim] of full states x [B, nx]."""
        return observe(self.system, self.setting, x, sq_dist)

    def reset(self, *, seed: int | None = None, state: torch.Tensor | None = None) -> torch.Tensor:
        """Start B new episodes and return their observations [B, obs_dim].

        ``seed`` reseeds the episode generator first; ``state`` [B, nx] starts from given
        full states instead of drawing them.
        """
        if seed is not None:
            self._generator.manual_seed(check_seed(seed))
            if self.motion is not None:
                self.motion.reseed(seed)
        if state is None:
            state = sample_episodes(self.system, self.setting, self.num_envs, self._generator)
        elif state.shape != (self.num_envs, self.system.nx):
            raise ValueError(
                f"state must have shape ({self.num_envs}, {self.system.nx}), "
                f"got {tuple(state.shape)}"
            )
        elif not bool(torch.isfinite(state).all()):
            raise ValueError("state contains NaN or infinite values")
        self.state = state.to(self.device, torch.float32)
        self.t = 0
        if self.motion is not None:
            self.motion.reset(self.num_envs)
        # a contact present at the start counts as one event, at the first step
        self._contact = torch.zeros(self.num_envs, self.system.num_obstacles, dtype=torch.bool)
        return self.observe(self.state)

    def check_action(self, action: torch.Tensor) -> torch.Tensor:
        """Validate an action batch (any real dtype, as float32) and clip it to the bounds."""
        expected = (self.num_envs, self.system.nu)
        if not isinstance(action, torch.Tensor):
            action = torch.as_tensor(np.asarray(action))
        if action.is_complex() or action.dtype == torch.bool:
            raise ValueError(f"action must be real numbers, got {action.dtype}")
        action = action.to(self.device, torch.float32)
        if tuple(action.shape) != expected:
            raise ValueError(f"action must have shape {expected}, got {tuple(action.shape)}")
        if not bool(torch.isfinite(action).all()):
            raise ValueError("action contains NaN or infinite values")
        return torch.maximum(torch.minimum(action, self.system.u_max), self.system.u_min)

    def step(self, action: torch.Tensor):
        """Apply ``action`` [B, nu] (clipped to the input bounds) for one step.

        Returns
        -------
        obs, reward, terminated, truncated, info
            ``reward`` is a reference task reward, minus the goal distance times dt
            minus one per new contact; the learners never use it. ``terminated`` is
            always False and ``truncated`` becomes True for all episodes at the horizon.
            ``info`` holds, for this step, ``collision`` (any obstacle in contact),
            ``contacts`` (contacts that began at this step), ``success`` (agent within
            the success radius of its goal).
        """
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        if self.t >= self.horizon:
            raise RuntimeError(f"episodes ended at the horizon ({self.horizon}); call reset()")
        u = self.check_action(action)
        step = self.system.step if self.motion is None else self.motion.step
        state = step(self.state, u)
        if not bool(torch.isfinite(state).all()):  # a robot's dynamics that blow up there
            raise SceneError(
                f"env {self.setting.name!r}: a step from finite states gave non-finite ones at "
                f"t = {self.t}: robot {self.setting.robot!r}'s f or g is not finite there"
            )
        self.state = state
        self.t += 1
        sq_dist = squared_distances(self.system, self.state)
        contact = sq_dist < self.setting.collision_radius**2
        new = (contact & ~self._contact).sum(-1)
        self._contact = contact
        obs = self.observe(self.state, sq_dist)
        goal_dist = obs[:, self.system.robot.pos].norm(dim=-1)  # the agent's own slot
        info = {
            "collision": contact.any(-1),
            "contacts": new,
            "success": goal_dist < self.setting.success_radius,
        }
        reward = -goal_dist * self.system.dt - new
        terminated = torch.zeros(self.num_envs, dtype=torch.bool)
        truncated = torch.full((self.num_envs,), self.t >= self.horizon)
        return obs, reward, terminated, truncated, info


def make_env(
    env: str | EnvSetting, *, num_envs: int = 1, seed: int = 0, device: str = "cpu"
) -> BatchedEnv:
    """Build the batched environment of a setting: a name of :data:`ENV_NAMES`, or one.

    A setting given as itself need not be registered (its robot must be); it is checked
    as :func:`register_setting` checks one.
    """
    if isinstance(env, EnvSetting):
        check_setting(env)
        return BatchedEnv(env, num_envs=num_envs, seed=seed, device=device)
    return BatchedEnv(get_setting(env), num_envs=num_envs, seed=seed, device=device)


