"""Why AIRL + QP misses goals that AIRL reaches: the episodes of a finished ablation study.

For every episode that AIRL reaches and AIRL + QP does not, the filtered rollout is
replayed and its end classified:

- ``deadlock``: the agent is at rest and the filter is holding it there (|u - u_ref| is
  large at the last step): the policy pushes into an obstacle and the active barrier rows
  cancel it, an equilibrium the CBF-QP adds to the closed loop (Reis, Aguiar and Tabuada,
  "Control barrier function based quadratic programs introduce undesirable
  asymptotically stable equilibria", IEEE L-CSS 2021);
- ``stopped short``: at rest, the filter idle: the policy itself came to rest outside the
  success radius after the filter had changed its path;
- ``moving``: still under way when the episode ended (a detour that took too long).

    python -m studies.filter_failures                 # paper profile, every env, 10 seeds
    python -m studies.filter_failures --envs racecar-16 --seeds 1,2
"""

from __future__ import annotations

import argparse
import sys

import torch

from cbfirl.cli import UsageError, guarded
from cbfirl.envs import ENV_NAMES, make_env
from cbfirl.evaluate import initial_states, policy_factory, rollout

AT_REST = 0.02
"""Speed below which the agent counts as at rest (map units per second)."""
HOLDING = 0.05
"""Intervention |u - u_ref| above which the filter counts as holding the agent."""
KINDS = ("deadlock", "stopped short", "moving")


def classify(speed: float, intervention: float) -> str:
    """The kind of failure of an episode from its final speed and filter intervention."""
    if speed >= AT_REST:
        return "moving"
    return "deadlock" if intervention > HOLDING else "stopped short"


def failures(node, cache, settings) -> dict[str, int]:
    """Counts of each kind over the episodes AIRL reaches and AIRL + QP (``node``) misses."""
    from cbfirl.cli import barrier_for
    from studies.ablation import load_result

    deps = node.dep_folders(cache)
    airl = next(d for d in node.deps if d.kind == "airl")
    reached = torch.tensor(load_result(airl, cache)["per_episode"]["success"], dtype=bool)
    missed = ~torch.tensor(load_result(node, cache)["per_episode"]["success"], dtype=bool)
    episodes = (reached & missed).nonzero().flatten()
    counts = dict.fromkeys(KINDS, 0)
    if not len(episodes):
        return counts
    barrier = barrier_for(node.env, deps["barrier"] / "barrier.pt")
    make = policy_factory(
        str(deps["airl"]), barrier=barrier, qp_backend=settings.qp_backend, alpha=settings.alpha
    )
    x0 = initial_states(node.env, settings.episodes, settings.eval_seed)[episodes]
    env = make_env(node.env, num_envs=len(episodes))
    policy = make(env)
    r = rollout(env, policy, x0, record=True)
    robot = env.system.robot
    last = r.states[-1]
    speed = env.system.bodies(last)[:, 0, robot.vel].norm(dim=-1)
    _, info = policy.filter(last, policy.policy(last))
    for s, i in zip(speed.tolist(), info["intervention"].tolist(), strict=True):
        counts[classify(s, i)] += 1
    return counts


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    from studies.ablation import PROFILES

    parser = argparse.ArgumentParser(
        prog="python -m studies.filter_failures",
        description="Replay the episodes that AIRL reaches and AIRL + QP misses in a finished "
        "ablation study (python -m studies.ablation, same profile) and count how each "
        "ends: deadlock (the filter holds the agent at rest), stopped short (at rest, "
        "filter idle) or moving (out of time).",
    )
    parser.add_argument(
        "--profile", default="paper", help=f"study profile: {', '.join(PROFILES)} (default paper)"
    )
    parser.add_argument(
        "--envs", default=None, help=f"comma-separated subset of {','.join(ENV_NAMES)}"
    )
    parser.add_argument(
        "--seeds", default=None, help="N for seeds 1..N, or a list like 1,4 (default the profile's)"
    )
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from cbfirl.data import default_cache_dir
    from studies.ablation import PROFILES, _choose, build_grid, load_result, parse_seeds

    if args.profile not in PROFILES:
        raise UsageError(f"unknown profile {args.profile!r}; valid: {', '.join(PROFILES)}")
    settings = PROFILES[args.profile]
    envs = _choose(args.envs, ENV_NAMES, "env")
    seeds = parse_seeds(args.seeds) if args.seeds else list(range(1, settings.seeds + 1))
    cache = default_cache_dir() / "ablation"
    nodes = [n for n in build_grid(settings, envs, ["airl", "airl+qp"], seeds)]
    missing = [n.name for n in nodes if n.seed and load_result(n, cache) is None]
    if missing:
        raise UsageError(
            f"{len(missing)} runs have not finished (first: {missing[0]}); "
            f"run python -m studies.ablation --profile {args.profile} first"
        )
    torch.set_num_threads(1)
    print(f"{'env':<11} {'episodes':>8} " + " ".join(f"{k:>13}" for k in KINDS))
    for env in envs:
        total = dict.fromkeys(KINDS, 0)
        for node in (n for n in nodes if n.env == env and n.kind == "airl+qp"):
            for k, v in failures(node, cache, settings).items():
                total[k] += v
        n = sum(total.values())
        cells = " ".join(f"{total[k]:>6} ({total[k] / max(n, 1):4.0%})" for k in KINDS)
        print(f"{env:<11} {n:>8} {cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
