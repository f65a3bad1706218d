"""Rollouts and the metrics of every study, defined once.

A *policy* maps full states x [B, nx] to inputs [B, nu]; learned policies observe
``env.observe(x)`` themselves. Metrics over a set of episodes:

- success rate: fraction of episodes whose agent came within the success radius of its
  goal at any step;
- collision rate: fraction of episodes with at least one contact;
- collisions per episode: contact events (one per contiguous contact with one obstacle)
  per episode, the paper's "collision rate" column;
- mean time to goal: seconds until the first success, over the successful episodes.

Command line::

    python -m cbfirl.evaluate --env racecar-8 --policy expert --episodes 500 --json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from tqdm import tqdm

from cbfirl.cli import UsageError, barrier_for, check_env, guarded
from cbfirl.envs import ENV_NAMES, BatchedEnv, make_env, sample_episodes

Policy = Callable[[torch.Tensor], torch.Tensor]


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


def initial_states(env_name: str, episodes: int, seed: int) -> torch.Tensor:
    """The ``episodes`` initial full states of evaluation seed ``seed`` (shared by methods)."""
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
    steps_to_goal = torch.full((b,), -1, dtype=torch.long)
    states, actions = [env.state], []
    for t in tqdm(range(env.horizon), desc=env.setting.name, disable=not progress, leave=False):
        u = env.check_action(policy(env.state))
        _, _, _, _, info = env.step(u)
        steps_to_goal[info["success"] & ~success] = t + 1
        success |= info["success"]
        collided |= info["collision"]
        contacts += info["contacts"]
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
    )


def evaluate(env_name: str, make_policy: Callable[[BatchedEnv], Policy], **options) -> Metrics:
    """Metrics of :func:`evaluate_episodes` (same arguments), without the episodes."""
    return evaluate_episodes(env_name, make_policy, **options)[0]


def evaluate_episodes(
    env_name: str,
    make_policy: Callable[[BatchedEnv], Policy],
    *,
    episodes: int = 100,
    seed: int = 0,
    batch_size: int = 500,
    progress: bool = False,
) -> tuple[Metrics, Rollout]:
    """Metrics over ``episodes`` episodes of evaluation seed ``seed``, and their outcomes.

    ``make_policy`` builds the policy for each batch of episodes from its env. The
    episodes do not depend on ``batch_size``.
    """
    x0 = initial_states(env_name, episodes, seed)
    parts, filter_stats = [], []
    for chunk in x0.split(batch_size):
        env = make_env(env_name, num_envs=chunk.shape[0])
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
    )
    metrics = summarize(outcomes)
    if filter_stats:
        n = sum(f["states"] for f in filter_stats)
        metrics = replace(
            metrics,
            infeasible_fraction=sum(f["infeasible"] for f in filter_stats) / n,
            mean_intervention=sum(f["intervention"] for f in filter_stats) / n,
            filter_us_per_step=1e6 * sum(f["seconds"] for f in filter_stats) / n,
        )
    return metrics, outcomes


def observing(policy, env: BatchedEnv) -> Policy:
    """A learned policy (on observations) as a policy on full states, mean action."""

    @torch.no_grad()
    def act(x: torch.Tensor) -> torch.Tensor:
        return policy.act(env.observe(x))

    return act


def policy_factory(
    name: str,
    *,
    barrier=None,
    qp_backend: str = "qpsolvers:daqp",
    alpha: float = 1.0,
    slack_weight: float = 1e3,
) -> Callable[[BatchedEnv], Policy]:
    """Policy factory: ``nominal``, ``expert`` or a ``python -m cbfirl.train`` checkpoint.

    With a ``barrier`` the policy is wrapped in the QP safety filter on that barrier
    (``alpha`` and ``slack_weight`` as in :class:`solvers.qp_filter.SafetyFilter`).
    """
    from cbfirl.expert import Expert

    learned = None
    if name not in POLICIES:
        from cbfirl.train import load_policy

        learned, _ = load_policy(Path(name))

    def make(env: BatchedEnv) -> Policy:
        if name == "nominal":
            policy = env.system.nominal
        elif name == "expert":
            policy = Expert.for_env(env)
        else:
            policy = observing(learned, env)
        if barrier is None:
            return policy
        from solvers.qp_filter import FilteredPolicy, SafetyFilter

        flt = SafetyFilter(
            env.system, barrier, alpha=alpha, backend=qp_backend, slack_weight=slack_weight
        )
        return FilteredPolicy(policy, flt)

    return make


POLICIES = ("nominal", "expert")


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="python -m cbfirl.evaluate",
        description="Evaluate a policy on a moving-obstacle environment and print its "
        "success rate, collision rate, collisions per episode and mean time to goal.",
    )
    parser.add_argument("--env", required=True, help=f"environment: {', '.join(ENV_NAMES)}")
    parser.add_argument(
        "--policy",
        required=True,
        help=f"policy to evaluate: {', '.join(POLICIES)}, or a training checkpoint (PATH)",
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes (default 100)")
    parser.add_argument(
        "--seed", type=int, default=0, help="evaluation seed; same seed, same episodes"
    )
    parser.add_argument(
        "--batch-size", type=int, default=500, help="episodes simulated at once (default 500)"
    )
    parser.add_argument(
        "--filter",
        choices=["qp"],
        default=None,
        help="wrap the policy in a safety filter: qp (the CBF-QP on --barrier)",
    )
    parser.add_argument(
        "--barrier",
        type=Path,
        default=None,
        help="barrier checkpoint for --filter qp (python -m cbfirl.barrier)",
    )
    parser.add_argument(
        "--qp-backend",
        default="qpsolvers:daqp",
        help="QP backend of the filter: osqp, cvxpy or qpsolvers:<solver> (default qpsolvers:daqp)",
    )
    parser.add_argument(
        "--alpha",
        type=float,
        default=1.0,
        help="class-K gain of the filter, alpha(h) = alpha h (default 1)",
    )
    parser.add_argument(
        "--slack-weight",
        type=float,
        default=1e3,
        help="rho, the filter's weight on its squared slack: smaller is a softer filter "
        "(default 1000)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def check_policy(name: str, env: str) -> None:
    """Raise a UsageError unless ``name`` is a named policy or a checkpoint of ``env``."""
    if name in POLICIES:
        return
    from cbfirl.train import load_policy

    if not Path(name).exists():
        raise UsageError(f"unknown policy {name!r}; valid: {', '.join(POLICIES)} or a checkpoint")
    _, policy_env = load_policy(Path(name))
    if policy_env != env:
        raise UsageError(f"policy {name} was trained on {policy_env}, not {env}")


def _run(args: argparse.Namespace) -> int:
    check_env(args.env)
    check_policy(args.policy, args.env)
    if args.episodes < 1 or args.batch_size < 1:
        raise UsageError("--episodes and --batch-size must be positive")
    if args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    barrier = None
    if args.filter == "qp":
        from solvers.qp import available_backends

        if args.barrier is None:
            raise UsageError("--filter qp needs --barrier PATH")
        if args.qp_backend not in available_backends():
            raise UsageError(
                f"unknown QP backend {args.qp_backend!r}; "
                f"installed: {', '.join(available_backends())}"
            )
        if args.alpha <= 0 or args.slack_weight <= 0:
            raise UsageError("--alpha and --slack-weight must be positive")
        barrier = barrier_for(args.env, args.barrier)
    elif args.barrier is not None:
        raise UsageError("--barrier needs --filter qp")
    torch.set_num_threads(args.threads)
    m = evaluate(
        args.env,
        policy_factory(
            args.policy,
            barrier=barrier,
            qp_backend=args.qp_backend,
            alpha=args.alpha,
            slack_weight=args.slack_weight,
        ),
        episodes=args.episodes,
        seed=args.seed,
        batch_size=args.batch_size,
        progress=sys.stderr.isatty(),
    )
    if args.json:
        out = {"env": args.env, "policy": args.policy, "filter": args.filter, **asdict(m)}
        print(json.dumps(out))
    else:
        print(f"{args.env}  policy={args.policy}  episodes={m.episodes}")
        print(f"  success rate           {m.success_rate:.3f}")
        print(f"  collision rate         {m.collision_rate:.3f}")
        print(f"  collisions per episode {m.collisions_per_episode:.3f}")
        print(f"  mean time to goal      {m.mean_time_to_goal:.2f} s")
        if m.infeasible_fraction is not None:
            print(f"  filter: infeasible     {m.infeasible_fraction:.4f} of states")
            print(f"  filter: intervention   {m.mean_intervention:.4f} mean |u - u_ref|")
            print(f"  filter: time           {m.filter_us_per_step:.1f} us per state")
    return 0


if __name__ == "__main__":
    sys.exit(main())
