"""Environment throughput: the batched torch env against a per-episode NumPy loop.

The NumPy loop simulates one episode at a time with the same coefficients, the way the
reference implementation steps its environments (one state array per episode, a Python
loop over episodes). Throughput is agent-steps per second, the median of ``--repeats``
timed runs, with one torch thread: of steps alone, and of full episodes (a reset, then
the env's horizon of steps), so that the cost of drawing episodes counts too; and full
episodes through the gymnasium vector env (:class:`cbfirl.envs.GymVectorEnv`, numpy in
and out) against the same episodes on the torch env.

    python -m studies.env_benchmark [--envs ...] [--batch-sizes 1 64 1024] [--json]
"""

from __future__ import annotations

import json
import statistics
import sys
import time

import numpy as np
import torch

from cbfirl.cli import Parser, guarded
from cbfirl.envs import ENV_NAMES, PAPER_ENVS, BatchedEnv, GymVectorEnv, make_env, sample_episodes
from solvers.config import UsageError


def torch_steps_per_second(env: BatchedEnv, steps: int) -> float:
    """Agent-steps per second of ``env.step`` over ``steps`` steps with random inputs."""
    gen = torch.Generator().manual_seed(0)
    actions = (torch.rand(steps, env.num_envs, env.system.nu, generator=gen) * 2 - 1) * 0.5
    env.reset(seed=0)
    t0 = time.perf_counter()
    for t in range(steps):
        env.step(actions[t])
    return steps * env.num_envs / (time.perf_counter() - t0)


def reset_seconds(env: BatchedEnv) -> float:
    """Seconds of one ``reset`` of the env's B episodes (drawing them included)."""
    t0 = time.perf_counter()
    env.reset(seed=2)
    return time.perf_counter() - t0


def torch_episodes_per_second(env: BatchedEnv) -> float:
    """Agent-steps per second of full episodes: ``reset`` of B episodes, then the horizon."""
    gen = torch.Generator().manual_seed(0)
    actions = (torch.rand(env.horizon, env.num_envs, env.system.nu, generator=gen) * 2 - 1) * 0.5
    t0 = time.perf_counter()
    env.reset(seed=1)
    for t in range(env.horizon):
        env.step(actions[t])
    return env.horizon * env.num_envs / (time.perf_counter() - t0)


def vector_env_episodes_per_second(name: str, num_envs: int) -> float:
    """Agent-steps per second of full episodes through the gymnasium vector env (numpy)."""
    vec = GymVectorEnv(name, num_envs=num_envs)
    horizon = vec.batched.horizon
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.5, 0.5, size=(horizon, num_envs, vec.batched.system.nu))
    actions = actions.astype(np.float32)
    t0 = time.perf_counter()
    vec.reset(seed=1)
    for t in range(horizon):
        vec.step(actions[t])
    return horizon * num_envs / (time.perf_counter() - t0)


class NumpyEpisode:
    """One episode of the same env in NumPy, stepped one agent at a time."""

    def __init__(self, env: BatchedEnv, x0: np.ndarray) -> None:
        sys_, s = env.system, env.setting
        self.fa, self.fo, self.ga = sys_.F_agent, sys_.F_obstacle, sys_.G_agent
        self.dt, self.n = sys_.dt, sys_.robot.n
        self.pos = list(sys_.robot.position)
        self.p_ref = sys_.robot.P
        self.r, self.k, self.r_obs = s.collision_radius, s.num_observed, s.observation_radius
        self.u_max = sys_.robot.u_max
        self.z = x0.reshape(sys_.num_bodies, sys_.body_dim).copy()
        self.contact = np.zeros(sys_.num_obstacles, dtype=bool)

    def step(self, u: np.ndarray):
        """Advance one step; returns the observation and the number of new contacts."""
        u = np.clip(u, -self.u_max, self.u_max)
        z = self.z
        dz = np.empty_like(z)
        dz[0] = self.fa @ z[0] + self.ga @ u
        for i in range(1, z.shape[0]):  # obstacles, one by one
            dz[i] = self.fo @ z[i]
        self.z = z = z + self.dt * dz
        s = z[:, : self.n]
        rel = s[1:] - s[0]
        dist = np.linalg.norm(rel[:, self.pos], axis=1)
        order = np.argsort(dist)[: self.k]
        slots = np.zeros((self.k, self.n + 1))
        for j, i in enumerate(order):
            if dist[i] < self.r_obs:
                slots[j, : self.n], slots[j, -1] = rel[i], 1.0
        obs = np.concatenate([s[0] - self.p_ref @ z[0, self.n :], slots.ravel()])
        contact = dist < self.r
        new = int((contact & ~self.contact).sum())
        self.contact = contact
        return obs, new


def numpy_episodes_per_second(env: BatchedEnv, episodes: int) -> float:
    """Agent-steps per second of the NumPy loop's full episodes, each drawn on its own."""
    gen = torch.Generator().manual_seed(1)
    rng = np.random.default_rng(0)
    actions = (rng.random((episodes, env.horizon, env.system.nu)) * 2 - 1) * 0.5
    t0 = time.perf_counter()
    for e in range(episodes):
        x0 = sample_episodes(env.system, env.setting, 1, gen)[0].numpy()
        ep = NumpyEpisode(env, x0)
        for t in range(env.horizon):
            ep.step(actions[e, t])
    return env.horizon * episodes / (time.perf_counter() - t0)


def numpy_steps_per_second(env: BatchedEnv, steps: int, episodes: int) -> float:
    """Agent-steps per second of the per-episode NumPy loop."""
    env.reset(seed=0)
    x0 = env.state[:episodes].numpy()
    rng = np.random.default_rng(0)
    actions = (rng.random((episodes, steps, env.system.nu)) * 2 - 1) * 0.5
    t0 = time.perf_counter()
    for e in range(episodes):
        ep = NumpyEpisode(env, x0[e])
        for t in range(steps):
            ep.step(actions[e, t])
    return steps * episodes / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m studies.env_benchmark",
        description="Agent-steps per second of the batched torch envs against a "
        "per-episode NumPy loop of the same dynamics (one thread), of steps and of full "
        "episodes (reset included).",
    )
    parser.add_argument(
        "--envs",
        nargs="+",
        default=list(PAPER_ENVS),
        choices=list(ENV_NAMES),
        help="environments to time (default: the paper's)",
    )
    parser.add_argument(
        "--batch-sizes",
        nargs="+",
        type=int,
        default=[1, 64, 1024],
        help="episodes per batch for the torch env (default: 1 64 1024)",
    )
    parser.add_argument("--steps", type=int, default=100, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs; the median counts")
    parser.add_argument("--json", action="store_true", help="print JSON rows")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    if min(args.batch_sizes) < 1 or args.steps < 1 or args.repeats < 1:
        raise UsageError("--batch-sizes, --steps and --repeats must be positive")
    torch.set_num_threads(1)
    rows = []
    for name in args.envs:
        ref_env = make_env(name, num_envs=8)
        base = statistics.median(
            numpy_steps_per_second(ref_env, args.steps, 8) for _ in range(args.repeats)
        )
        base_episodes = statistics.median(
            numpy_episodes_per_second(ref_env, 4) for _ in range(args.repeats)
        )
        row = {"env": name, "numpy_loop": base, "numpy_loop_episodes": base_episodes}
        for b in args.batch_sizes:
            env = make_env(name, num_envs=b)
            row[f"torch_B{b}"] = statistics.median(
                torch_steps_per_second(env, args.steps) for _ in range(args.repeats)
            )
            row[f"torch_B{b}_episodes"] = statistics.median(
                torch_episodes_per_second(env) for _ in range(args.repeats)
            )
            row[f"gym_vector_B{b}_episodes"] = statistics.median(
                vector_env_episodes_per_second(name, b) for _ in range(args.repeats)
            )
            row[f"reset_B{b}_ms"] = 1e3 * statistics.median(
                reset_seconds(env) for _ in range(args.repeats)
            )
        rows.append(row)
        if not args.json:
            for kind, suffix, ref in (
                ("steps", "", base),
                ("episodes", "_episodes", base_episodes),
            ):
                cells = "  ".join(
                    f"B={b}: {row[f'torch_B{b}{suffix}']:.3g} "
                    f"({row[f'torch_B{b}{suffix}'] / ref:.1f}x)"
                    for b in args.batch_sizes
                )
                print(f"{name:11s} {kind:8s} numpy loop: {ref:.3g}  torch {cells}  agent-steps/s")
            resets = "  ".join(
                f"B={b}: {row[f'reset_B{b}_ms']:.1f} ms "
                f"({row[f'reset_B{b}_ms'] * 1e-3 * row[f'torch_B{b}'] / b:.0f} steps)"
                for b in args.batch_sizes
            )
            print(f"{name:11s} reset    {resets}")
            vector = "  ".join(
                f"B={b}: {row[f'gym_vector_B{b}_episodes']:.3g} "
                f"({row[f'gym_vector_B{b}_episodes'] / row[f'torch_B{b}_episodes']:.2f}x torch)"
                for b in args.batch_sizes
            )
            print(f"{name:11s} gymnasium vector env, episodes: {vector}  agent-steps/s")
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
