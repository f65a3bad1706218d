"""Evaluate a policy, filtered or not, on the episodes of an evaluation seed.

    python -m cbfirl.evaluate --env racecar-8 --policy expert --episodes 500 --json
    python -m cbfirl.evaluate --env racecar-8 --policy RUN --filter qp --barrier PATH
    python -m cbfirl.evaluate --env racecar-8 --policy RUN --filter predictive --barrier PATH

RUN is a training run's folder (``cbfirl.train --out``). Prints the metrics of
:mod:`cbfirl.rollout` (success rate, collision rate, collisions per episode, mean time to
goal) and, for a filtered policy, the filter's statistics. ``--filter`` takes any filter
of :mod:`solvers.filters`, and its config's fields are flags under its slot: the QP
filter's ``--filter.*`` (:class:`solvers.qp_filter.FilterConfig`; the unprefixed
``--alpha`` and the rest are its old spelling, kept for one release), the predictive
filter's ``--predictive.*``, with the defaults the ablation study uses.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, fields
from pathlib import Path

import torch

from cbfirl.barrier import check_scene, load_barrier
from cbfirl.cli import (
    Parser,
    add_config_arguments,
    check_choice,
    config_from_args,
    guarded,
    refuse_flags,
    seed_arg,
    writable_cache,
)
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import ENV_NAMES, base_setting, make_env
from cbfirl.policies import POLICIES, check_policy, policy_factory
from cbfirl.rollout import BATCH_SIZE, evaluate_episodes, evaluate_scenarios, unsolved_warning
from solvers.config import UsageError
from solvers.filters import FILTERS, filter_named
from solvers.qp_filter import FilterConfig


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = Parser(
        prog="python -m cbfirl.evaluate",
        description="Evaluate a policy on a moving-obstacle environment and print its "
        "success rate, collision rate, collisions per episode and mean time to goal.",
    )
    parser.add_argument(
        "--env",
        required=True,
        help=f"environment: {', '.join(ENV_NAMES)}, or a variant of one: BASE:field=value:..., "
        "e.g. racecar-8:num_obstacles=32:density=1 (32 obstacles at racecar-8's density) or "
        "racecar-8:behaviour=goal-switching (behaviours: lqr-to-goal, goal-switching, noisy, "
        "pursuit); a run or barrier of BASE is evaluated on its variants",
    )
    parser.add_argument(
        "--policy",
        required=True,
        help=f"policy to evaluate: {', '.join(POLICIES)}, or a training checkpoint (PATH)",
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes (default 100)")
    parser.add_argument(
        "--seed", type=seed_arg, default=0, help="evaluation seed; same seed, same episodes"
    )
    parser.add_argument(
        "--batch-size",
        type=int,
        default=BATCH_SIZE,
        help=f"episodes simulated at once (default {BATCH_SIZE})",
    )
    _add_filter_arguments(parser)
    parser.add_argument(
        "--protocol",
        choices=["ours", "paper"],
        default="ours",
        help="ours (default): fresh episodes of --seed, mean actions; paper: the paper's "
        "evaluation, scenarios drawn (by --seed) from the training demonstrations' own, so "
        "the obstacles move as they did there, with sampled actions; both count contacts "
        "as we do and as the paper's code does (one per contiguous contact with any "
        "obstacle, none inside the goal radius)",
    )
    add_config_arguments(
        parser,
        DataConfig,
        defaults=DataConfig(env=ENV_NAMES[0]),
        prefix="data.",
        exclude=["env"],
        title="--data.*: the demonstrations whose scenarios --protocol paper draws; "
        "--data.shield.* is also the shield of --policy expert",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print the metrics as JSON")
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    check_choice(args.env, ENV_NAMES, "env")
    check_policy(args.policy, args.env)
    if args.episodes < 1 or args.batch_size < 1 or args.threads < 1:
        raise UsageError("--episodes, --batch-size and --threads must be positive")
    paper = args.protocol == "paper"
    if not paper:  # the demonstrations are drawn only by the paper's protocol
        data_only = [f"data.{f.name}" for f in fields(DataConfig) if f.name != "shield"]
        refuse_flags(args, data_only, "is read only with --protocol paper")
        if args.policy != "expert":
            refuse_flags(args, ["data.shield."], "is the expert's: for --policy expert or "
                         "--protocol paper")  # fmt: skip
    system = make_env(args.env).system
    config = _filter_config(args, system, min(args.batch_size, args.episodes))
    barrier = None
    if args.filter is not None:
        if args.barrier is None:
            raise UsageError(f"--filter {args.filter} needs --barrier PATH")
        barrier, trained = load_barrier(args.barrier, env=base_setting(args.env))
        check_scene(trained, args.env)
    elif args.barrier is not None:
        raise UsageError(f"--barrier needs --filter ({', '.join(FILTERS)})")
    data = config_from_args(args, DataConfig, DataConfig(env=args.env), prefix="data.")
    torch.set_num_threads(args.threads)
    make = policy_factory(
        args.policy, barrier=barrier, filter_config=config, stochastic=paper, shield=data.shield
    )
    options = {"episodes": args.episodes, "seed": args.seed, "batch_size": args.batch_size}
    options["progress"] = not args.quiet
    if paper:
        writable_cache()
        scenarios = load_or_generate(data, progress=not args.quiet).scenarios
        m, outcomes = evaluate_scenarios(args.env, make, scenarios, **options)
    else:
        m, outcomes = evaluate_episodes(args.env, make, **options)
    paper_count = outcomes.paper_contacts.float().mean().item()
    warning = unsolved_warning(m.unsolved_fraction, args.env)
    if args.json:
        out = {"env": args.env, "policy": args.policy, "filter": args.filter, **asdict(m)}
        out |= {"protocol": args.protocol, "paper_collisions_per_episode": paper_count}
        print(json.dumps(out | {"warning": warning.removeprefix("warning: ")} if warning else out))
    else:
        print(f"{args.env}  policy={args.policy}  episodes={m.episodes}  protocol={args.protocol}")
        print(f"  success rate           {m.success_rate:.3f}")
        print(f"  collision rate         {m.collision_rate:.3f}")
        print(f"  collisions per episode {m.collisions_per_episode:.3f}")
        print(f"    counted as the paper {paper_count:.3f}")
        print(f"  mean time to goal      {m.mean_time_to_goal:.2f} s")
        if m.infeasible_fraction is not None:
            print(f"  filter: infeasible     {m.infeasible_fraction:.4f} of states")
            print(f"  filter: unsolved       {m.unsolved_fraction:.4f} of states")
            print(f"  filter: intervention   {m.mean_intervention:.4f} mean |u - u_ref|")
            print(f"  filter: time           {m.filter_us_per_step:.1f} us per state")
    if warning is not None:  # after the metrics, JSON or not, so it is the last line
        print(warning, file=sys.stderr if args.json else sys.stdout)
    return 0


def _add_filter_arguments(parser: Parser) -> None:
    """``--filter NAME``, ``--barrier PATH`` and every registered filter's ``--SLOT.FIELD``.

    The QP filter's fields also take their old unprefixed flags (``--alpha``), for one
    release, with a notice.
    """
    parser.add_argument(
        "--filter",
        choices=list(FILTERS),
        default=None,
        help="wrap the policy in a safety filter on --barrier: qp (the CBF-QP), predictive "
        "(the predictive safety filter, N steps ahead), or another of solvers.filters",
    )
    parser.add_argument(
        "--barrier",
        type=Path,
        default=None,
        help="barrier checkpoint for --filter (python -m cbfirl.barrier)",
    )
    old = {f"filter.{f.name}": "--" + f.name.replace("_", "-") for f in fields(FilterConfig)}
    for spec in FILTERS.values():
        add_config_arguments(
            parser, spec.config, prefix=f"{spec.slot}.",
            deprecated=old if spec.config is FilterConfig else None,
            title=f"--{spec.slot}.*: the {spec.name} filter (with --filter {spec.name})",
        )  # fmt: skip


def _filter_config(args, system, batch: int):
    """The config of ``--filter`` (default: the QP filter's) from :func:`_add_filter_arguments`.

    A flag of a filter not chosen is a UsageError, not ignored; a config that can check
    itself against the env (``check_for``) is checked for ``batch`` states at once.
    """
    for other in FILTERS.values():
        if other.name != args.filter:
            refuse_flags(args, [f"{other.slot}."], f"needs --filter {other.name}")
    spec = filter_named(args.filter or "qp")
    config = config_from_args(args, spec.config, spec.config(), prefix=f"{spec.slot}.")
    if hasattr(config, "check_for"):
        config.check_for(system, batch, prefix=f"{spec.slot}.")
    return config


if __name__ == "__main__":
    sys.exit(main())
