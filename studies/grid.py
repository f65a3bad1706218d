"""The ablation's grid: for every env and seed, the node of every method it runs.

Each method (:mod:`studies.methods`) builds its node from the env's data and barrier nodes
and the nodes of the methods it needs; a node is cached under
``$CBFIRL_CACHE/ablation/ENV/KIND-sSEED-HASH`` and run by :mod:`studies.runner`. Here too
are the ablation profile's flags, which ``studies.diagnose`` shares.
"""

from __future__ import annotations

from cbfirl.cli import Parser, add_config_arguments, check_choice, config_from_args
from cbfirl.envs import ENV_NAMES, PAPER_ENVS, make_env
from cbfirl.rollout import BATCH_SIZE, check_episodes
from cbfirl.train import PROFILES as TRAIN_PROFILES
from solvers.filters import FILTERS
from studies.command import choose, parse_seeds
from studies.methods import METHODS, Scope, with_prerequisites
from studies.nodes import (
    Node,
    barrier_node,
    data_node,
    report_node,
    reported_evaluation,
    run_evaluation,
)
from studies.profiles import PROFILES, StudyProfile, reported_episodes


def build_grid(
    profile: StudyProfile, envs: list[str], methods: list[str], seeds: list[int]
) -> list[Node]:
    """The nodes of the study; AIRL runs first (the longest), then what needs them.

    ``methods`` is completed by :func:`studies.methods.with_prerequisites`.
    """
    methods = with_prerequisites(methods)
    train = TRAIN_PROFILES[profile.train_profile]
    evaluation = run_evaluation(profile)
    reported = None if profile.report_episodes is None else reported_evaluation(profile)
    roots, airls, after, reports = [], [], [], []
    for env in envs:
        data = data_node(profile, env)
        barrier = barrier_node(data, train.barrier)
        roots += [data, barrier]
        for seed in seeds:
            scope = Scope(profile, train, evaluation, data, barrier, seed, reported=reported)
            runs: dict[str, Node] = {}
            for name in methods:
                runs[name] = METHODS[name].node(scope, runs)
            airls.append(runs["airl"])
            after += [runs[name] for name in methods if name != "airl"]
            reports += [r for name in methods if (r := report_node(runs[name], profile))
                        is not runs[name]]  # fmt: skip
    return roots + airls + after + reports


def reported_results(nodes: list[Node], results: dict, profile: StudyProfile) -> dict:
    """``results`` with each method's node mapped to its reported numbers' result.

    A training run's are its evaluation on the profile's reported episodes where it has
    one (:func:`studies.nodes.report_node`); the tables read every method's from here.
    """
    return {n: results[report_node(n, profile)] if n.kind in METHODS else results[n]
            for n in nodes}  # fmt: skip


def add_study_arguments(parser: Parser) -> None:
    """The flags that pick a study's grid: profile, its settings, envs and seeds."""
    parser.add_argument(
        "--profile",
        default="paper",
        help="paper (default: full budgets, 10 seeds, reported on 500 scenarios; its runs' "
        "seconds sum to about 7 CPU-hours) or smoke (1 seed, tiny budgets, 70-90 s on one "
        "core); the settings below start from its values",
    )
    parser.add_argument(
        "--envs",
        default=None,
        help=f"comma-separated subset of {','.join(ENV_NAMES)} (default: the paper's "
        f"{','.join(PAPER_ENVS)})",
    )
    parser.add_argument(
        "--seeds",
        default=None,
        help="N for seeds 1..N, or a list like 1,4,7 (default: the profile's)",
    )
    add_config_arguments(parser, StudyProfile, defaults=PROFILES["paper"], exclude=("seeds", "out"))


def study_from_args(args) -> tuple[StudyProfile, list[str], list[int]]:
    """The study profile, envs and seeds that :func:`add_study_arguments`'s flags chose."""
    check_choice(args.profile, tuple(PROFILES), "profile")
    profile = config_from_args(args, StudyProfile, PROFILES[args.profile])
    envs = choose(args.envs, ENV_NAMES, "env", default=PAPER_ENVS)
    seeds = parse_seeds(args.seeds) if args.seeds is not None else list(range(1, profile.seeds + 1))
    for env in envs:
        check_episodes(env, profile.episodes)
        check_episodes(env, reported_episodes(profile))
        batch, system = min(profile.episodes, BATCH_SIZE), make_env(env).system
        for spec in FILTERS.values():  # the profile's filters that can check themselves
            config = getattr(profile, spec.slot, None)
            if hasattr(config, "check_for"):
                config.check_for(system, batch, prefix=f"{spec.slot}.")
    return profile, envs, seeds
