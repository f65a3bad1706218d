"""Diagnostics of a finished ablation study: how the filter fails, and what precedes a contact.

**How a filtered method misses goals that its policy alone reaches** (AIRL + QP against
AIRL, CBFIRL + QP against CBFIRL, AIRL + QP-loop against its policy alone: every method of
:func:`studies.methods.filtered_methods`). Every such episode is replayed and its end
classified:

- ``deadlock``: the agent is at rest and the filter is holding it there (|u - u_ref| is
  large at the last step): the policy pushes into an obstacle and the active barrier rows
  cancel it, an equilibrium the CBF-QP adds to the closed loop (Reis, Aguiar and Tabuada,
  "Control barrier function based quadratic programs introduce undesirable
  asymptotically stable equilibria", IEEE L-CSS 2021);
- ``stopped short``: at rest, the filter idle: the policy itself came to rest outside the
  success radius after the filter had changed its path;
- ``moving``: still under way when the episode ended (a detour that took too long).

Beside them, the fractions of filtered states whose QP was infeasible (the slack took up
the violation) and whose QP the backend failed to solve (the input fell back to the
clipped reference): a non-zero unsolved fraction is warned about, as evaluation does.

**What precedes a contact (AIRL, CBFIRL).** CBFIRL's derivative loss acts only at states
with h(s) >= 0. For every contact that begins in an evaluation episode we count the
steps just before it in which h(s) was already negative: where that count is large, the
loss had only the one step at which h crossed zero to act on.

    python -m studies.diagnose                 # paper profile, every env, 10 seeds
    python -m studies.diagnose --envs racecar-16 --seeds 1,2 --methods airl+qp
"""

from __future__ import annotations

import sys

import torch

from cbfirl.barrier import load_barrier
from cbfirl.cli import Parser, guarded, progress_bar
from cbfirl.envs import make_env, squared_distances
from cbfirl.policies import policy_factory
from cbfirl.rollout import initial_states, rollout
from solvers.config import UsageError
from studies.command import choose
from studies.grid import add_study_arguments, build_grid, study_from_args
from studies.methods import METHODS, filtered_methods
from studies.nodes import BarrierSpec, report_node
from studies.profiles import reported_episodes
from studies.runner import load_result, study_cache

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


def failures(node, cache, settings, barrier) -> dict[str, int]:
    """Counts of each kind over the episodes a filtered method (``node``) misses.

    Only the episodes that the run it filters reaches count (AIRL's for AIRL + QP,
    CBFIRL's for CBFIRL + QP).
    """
    run = next(d for d in node.deps if d.kind == node.spec.policy)
    # the run's own numbers on the filtered method's episodes (the study's reported ones)
    reached = load_result(report_node(run, settings), cache)["per_episode"]["success"]
    reached = torch.tensor(reached, dtype=bool)
    missed = ~torch.tensor(load_result(node, cache)["per_episode"]["success"], dtype=bool)
    episodes = (reached & missed).nonzero().flatten()
    counts = dict.fromkeys(KINDS, 0)
    if not len(episodes):
        return counts
    make = policy_factory(str(run.folder(cache)), barrier=barrier, filter_config=node.spec.config)
    evaluation = node.spec.evaluation
    x0 = initial_states(node.env, evaluation.episodes, evaluation.eval_seed)[episodes]
    env = make_env(node.env, num_envs=len(episodes))
    policy = make(env)
    r = rollout(env, policy, x0, record=True)
    last = r.states[-1]
    speed = env.system.velocities(last)[:, 0].norm(dim=-1)
    _, info = policy.filter(last, policy.policy(last))
    for s, i in zip(speed.tolist(), info["intervention"].tolist(), strict=True):
        counts[classify(s, i)] += 1
    return counts


def contact_leads(node, cache, settings, barrier) -> list[int]:
    """Steps with h(s) < 0 just before each contact of a policy run's evaluation episodes.

    One entry per contact event (an obstacle coming into contact), as the env counts them,
    on the scenarios the study reports on.
    """
    episodes = reported_episodes(settings)
    env = make_env(node.env, num_envs=episodes)
    x0 = initial_states(node.env, episodes, settings.eval_seed)
    states = rollout(env, policy_factory(str(node.folder(cache)))(env), x0, record=True).states
    flat = states.flatten(0, 1)
    with torch.no_grad():
        h = barrier.h(flat).reshape(states.shape[:2])  # [T + 1, B]
    # the env's contact: an obstacle within the collision radius (envs.BatchedEnv.step)
    r2 = env.setting.collision_radius**2
    contact = (squared_distances(env.system, flat) < r2).reshape(*states.shape[:2], -1)
    onsets = (contact[1:] & ~contact[:-1]).nonzero().tolist()  # (t, episode, obstacle)
    leads = []
    for t, b, _ in onsets:  # the contact begins at state t + 1
        k = 0
        while k <= t and h[t - k, b] < 0:
            k += 1
        leads.append(k)
    return leads


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m studies.diagnose",
        description="Diagnose a finished ablation study (python -m studies.ablation, with the "
        "same profile and settings): for every filtered method, replay the episodes that "
        "its policy alone reaches and the filtered method misses, and count how each ends "
        "(deadlock: the filter holds the agent at rest; "
        "stopped short: at rest, filter idle; moving: out of time), and count, for AIRL's "
        "and CBFIRL's contacts, the steps with h(s) < 0 just before each began.",
    )
    add_study_arguments(parser)
    parser.add_argument(
        "--methods",
        default=None,
        help="comma-separated filtered methods to diagnose, of "
        f"{','.join(filtered_methods())} (default all)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    settings, envs, seeds = study_from_args(args)
    methods = choose(args.methods, filtered_methods(), "method")
    cache = study_cache()
    nodes = build_grid(settings, envs, ["airl", "cbfirl", *methods], seeds)
    missing = [n.name for n in nodes if n.seed and load_result(n, cache) is None]
    if missing:
        raise UsageError(
            f"{len(missing)} runs have not finished (first: {missing[0]}); run python -m "
            f"studies.ablation --profile {args.profile} first, or choose --methods"
        )
    torch.set_num_threads(1)
    barriers = {
        n.env: load_barrier(n.folder(cache) / "barrier.pt", env=n.env)[0]
        for n in nodes
        if isinstance(n.spec, BarrierSpec)
    }
    replays = [n for n in nodes if n.kind in (*methods, "airl", "cbfirl")]
    bar = progress_bar(total=len(replays), desc="diagnose", enabled=not args.quiet, leave=False)
    _failure_table(nodes, cache, settings, barriers, envs, methods, bar)
    print()
    _contact_table(nodes, cache, settings, barriers, envs, bar)
    bar.close()
    return 0


def _failure_table(nodes, cache, settings, barriers, envs, methods, bar) -> None:
    """Print how each filtered method's missed episodes end, per env and method."""
    print(
        f"{'env':<11} {'method':<10} {'episodes':>8} "
        + " ".join(f"{k:>13}" for k in KINDS)
        + f" {'infeasible':>10} {'unsolved':>9}"
    )
    for env in envs:
        for kind in methods:
            total = dict.fromkeys(KINDS, 0)
            filtered = [n for n in nodes if n.env == env and n.kind == kind]
            for node in filtered:
                for k, v in failures(node, cache, settings, barriers[env]).items():
                    total[k] += v
                bar.update()
            n = sum(total.values())
            cells = " ".join(f"{total[k]:>6} ({total[k] / max(n, 1):4.0%})" for k in KINDS)
            rates = {
                k: sum(load_result(f, cache)[k] for f in filtered) / len(filtered)
                for k in ("infeasible_fraction", "unsolved_fraction")
            }
            print(
                f"{env:<11} {METHODS[kind].label:<10} {n:>8} {cells} "
                f"{rates['infeasible_fraction']:>10.2%} {rates['unsolved_fraction']:>9.2%}"
            )
            if rates["unsolved_fraction"] > 0:
                print(
                    f"warning: {env} {METHODS[kind].label}: the QP backend failed on "
                    f"{rates['unsolved_fraction']:.2%} of the filtered states",
                    file=sys.stderr,
                )


def _contact_table(nodes, cache, settings, barriers, envs, bar) -> None:
    """Print, for AIRL's and CBFIRL's contacts, the steps with h(s) < 0 before each began."""
    print(
        f"{'env':<11} {'method':<7} {'contacts':>8} {'h >= 0 just before':>19} "
        f"{'median steps with h < 0 before':>31}"
    )
    for env in envs:
        for kind in ("airl", "cbfirl"):
            runs = [n for n in nodes if n.env == env and n.kind == kind]
            found = []
            for n in runs:
                found += contact_leads(n, cache, settings, barriers[env])
                bar.update()
            leads = torch.tensor(found, dtype=torch.float)
            safe_before = (leads == 0).float().mean().item() if len(leads) else float("nan")
            median = leads.median().item() if len(leads) else float("nan")
            print(f"{env:<11} {kind:<7} {len(leads):>8} {safe_before:>19.0%} {median:>31.0f}")


if __name__ == "__main__":
    sys.exit(main())
