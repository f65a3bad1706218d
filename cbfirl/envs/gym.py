"""The gymnasium adapters of the batched env: one episode (:class:`GymEnv`) or a vector.

Registered as ``cbfirl/Racecar8-v0`` and the rest when :mod:`cbfirl.envs` is imported
(:func:`cbfirl.envs.settings.register_setting`), numpy in and out.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch

from cbfirl.envs.batched import BatchedEnv, make_env
from solvers.config import UsageError


class GymEnv(gymnasium.Env):
    """One episode of a setting as a standard gymnasium environment (numpy in and out)."""

    metadata = {"render_modes": []}

    def __init__(self, name: str) -> None:
        self._env = make_env(name, num_envs=1)
        self.observation_space, self.action_space = self.spaces(self._env)

    @staticmethod
    def spaces(env: BatchedEnv) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Box]:
        """The observation and action spaces of one episode of ``env``."""
        system = env.system
        obs = gymnasium.spaces.Box(-np.inf, np.inf, shape=(env.obs_dim,), dtype=np.float32)
        act = gymnasium.spaces.Box(system.u_min.numpy(), system.u_max.numpy(), dtype=np.float32)
        return obs, act

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``seed`` makes it reproducible."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31))
        obs = self._env.reset(seed=seed)
        return obs[0].numpy(), {}

    def step(self, action):
        """Advance one step with a numpy action of shape (nu,), real numbers."""
        act = np.asarray(action)
        if act.dtype.kind not in "iuf":  # a complex part or a string would be dropped or read
            raise ValueError(f"action must be real numbers, got dtype {act.dtype}")
        if act.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {act.shape}")
        act = torch.as_tensor(act.astype(np.float32)).reshape(1, -1)
        obs, reward, terminated, truncated, info = self._env.step(act)
        info = {k: v[0].item() for k, v in info.items()}
        return obs[0].numpy(), float(reward[0]), bool(terminated[0]), bool(truncated[0]), info


_GYMNASIUM = tuple(int(p) for p in gymnasium.__version__.split(".")[:2])
# gymnasium >= 1.1 names its autoreset modes; 1.0 autoresets at the next step by default
_NEXT_STEP = getattr(getattr(gymnasium.vector, "AutoresetMode", None), "NEXT_STEP", "next_step")


class GymVectorEnv(gymnasium.vector.VectorEnv):
    """B episodes of a setting as one gymnasium vector env (numpy in and out).

    A thin layer over :class:`BatchedEnv`, so that other libraries step B episodes as one
    batch instead of B single envs. Every episode runs to the horizon (none terminates),
    so all B are truncated at the same step; by gymnasium's next-step autoreset, the step
    after that one ignores its actions and returns the first observations of B new
    episodes, with zero rewards, nothing terminated or truncated and an empty info.
    ``info`` otherwise holds per-env arrays ``collision``, ``contacts`` and ``success``;
    ``batched`` is the :class:`BatchedEnv` it steps.
    """

    metadata = {"render_modes": [], "autoreset_mode": _NEXT_STEP}

    def __init__(self, name: str, num_envs: int = 1) -> None:
        if _GYMNASIUM < (1, 0):
            raise UsageError(
                f"the vector env needs gymnasium >= 1.0 (its vector API); this is "
                f"{gymnasium.__version__}: use GymEnv, or BatchedEnv itself"
            )
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.batched = make_env(name, num_envs=int(num_envs))
        self.num_envs = int(num_envs)
        single = GymEnv.spaces(self.batched)
        self.single_observation_space, self.single_action_space = single
        self.observation_space = gymnasium.vector.utils.batch_space(single[0], num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(single[1], num_envs)
        self._ended = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start B episodes; ``seed`` makes them, and the ones after them, reproducible."""
        super().reset(seed=seed)
        self._ended = False
        return self.batched.reset(seed=self._next_seed(seed)).numpy(), {}

    def _next_seed(self, seed: int | None = None) -> int:
        return seed if seed is not None else int(self.np_random.integers(2**31))

    def step(self, actions):
        """Advance the B episodes one step with actions [B, nu] (or autoreset them)."""
        if self._ended:  # the previous step truncated every episode: start new ones
            self._ended = False
            obs = self.batched.reset(seed=self._next_seed())
            none = np.zeros(self.num_envs, dtype=bool)
            return obs.numpy(), np.zeros(self.num_envs, np.float32), none, none.copy(), {}
        actions = np.asarray(actions)
        if actions.dtype.kind not in "iuf":
            raise ValueError(f"actions must be real numbers, got dtype {actions.dtype}")
        obs, reward, terminated, truncated, info = self.batched.step(torch.as_tensor(actions))
        self._ended = bool(truncated.all())
        info = {k: v.numpy() for k, v in info.items()}
        return obs.numpy(), reward.numpy(), terminated.numpy(), truncated.numpy(), info


