r"""The ablation study of the paper's Table 1: AIRL, CBFIRL and AIRL + QP filter.

For every env and training seed: AIRL is trained, CBFIRL is trained from that AIRL run,
and the AIRL policy is wrapped in the QP safety filter on the same learned barrier (one
barrier per env, the one CBFIRL's derivative loss uses); so is the CBFIRL policy
(``cbfirl+qp``: does a policy trained on the barrier need the filter less?), and so is
``qp-loop``, AIRL trained on with the filter in its rollouts (``airl+qp-loop``: does a
policy that learned behind the filter plan around what it blocks?), and every other
registered training stage deployed behind its filter (:mod:`cbfirl.stages` lists them,
each with its label and row). A control,
``cbfirl-w0``, trains the same AIRL run on for CBFIRL's iterations with w = 0, so that
the effect of the derivative loss is told apart from that of the extra training. Every
method is evaluated on the same episodes (evaluation seed 0). The grid and its cache are those of
:mod:`studies.grid`: an interrupted study resumes where it stopped and a finished one
only re-renders.

    python -m studies.ablation                    # paper profile, every env, 10 seeds
    python -m studies.ablation --profile smoke    # 1 seed, tiny budgets (~40 s)
    python -m studies.ablation --envs racecar-8 --seeds 3 --jobs 2 --filter.alpha 10

Outputs (under ``--out``): ``results/ablation.csv``, ``.json`` and ``.md`` (beside the
paper's Table 1, with the command that reproduces each method's run), every episode's
outcome (``results/ablation.episodes.csv.gz``), the claims of :data:`CLAIMS`
(``results/ablation.claims.csv``, :mod:`studies.claims`),
``paper/tables/ablation.tex`` and ``ablation_ci.tex``, ``paper/figures/*.{pdf,png}``.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import replace

import torch

from cbfirl.cli import Parser, refuse_flags
from cbfirl.envs import ENV_NAMES, PAPER_ENVS
from cbfirl.stages import stages
from solvers.filters import FILTERS
from studies import figures, report
from studies.claims import Claim
from studies.command import (
    add_run_arguments,
    choose,
    default_out,
    register_study,
    run_target,
    unsolved_warnings,
)
from studies.grid import add_study_arguments, build_grid, reported_results, study_from_args
from studies.methods import METHODS, FilteredMethod, with_prerequisites
from studies.profiles import PROFILES, reported_episodes
from studies.runner import interruptible, run_study, study_cache


def _claims() -> list[Claim]:
    paper = report.PAPER_TABLE_1
    claims = []
    for env in ENV_NAMES:  # a study computes those of the envs it ran (evaluate_available)
        claims += [
            Claim(f"ablation.qp-fewer-collisions.{env}", "the QP filter cuts AIRL's collisions",
                  env, "airl+qp", "airl", "contacts", "less"),
            Claim(f"ablation.qp-costs-success.{env}", "the QP filter costs AIRL success",
                  env, "airl+qp", "airl", "success", "less"),
        ]  # fmt: skip
        if env in paper:
            claims.append(Claim(f"ablation.cbfirl-not-the-papers.{env}",
                                "CBFIRL's change of AIRL's collisions is not the paper's "
                                "reduction", env, "cbfirl", "airl", "contacts", "excludes",
                                paper[env]["cbfirl"][2] / paper[env]["airl"][2] - 1))  # fmt: skip
        claims += [
            Claim(f"ablation.cbfirl-fewer-collisions.{env}", "CBFIRL cuts AIRL's collisions",
                  env, "cbfirl", "airl", "contacts", "less"),
            Claim(f"ablation.cbfirl-fewer-than-control.{env}",
                  "the derivative loss cuts collisions against its w=0 control", env, "cbfirl",
                  "cbfirl-w0", "contacts", "less"),
            Claim(f"ablation.predictive-fewer-than-qp.{env}",
                  "the predictive filter collides less than the QP filter", env,
                  "airl+predictive", "airl+qp", "contacts", "less"),
        ]  # fmt: skip
        for name, stage in stages().items():  # each stage deployed behind the QP filter
            if stage.deployed == "qp":
                claims += [
                    Claim(f"ablation.{name}-fewer-than-qp.{env}",
                          f"{stage.deployed_label} collides less than AIRL+QP", env,
                          f"airl+{name}", "airl+qp", "contacts", "less"),
                    Claim(f"ablation.{name}-more-success-than-qp.{env}",
                          f"{stage.deployed_label} succeeds more than AIRL+QP", env,
                          f"airl+{name}", "airl+qp", "success", "greater"),
                ]  # fmt: skip
    return claims


CLAIMS = _claims()
"""The ablation's claims (:mod:`studies.claims`): its table of comparisons, Holm over all."""

def reachable(profile: str, envs: Sequence[str] | None = None) -> list:
    """Every node of the study on profile ``profile`` on ``envs`` (default: every setting).

    Each env, method and seed of it.
    """
    settings = PROFILES[profile]
    envs = list(ENV_NAMES if envs is None else envs)
    return build_grid(settings, envs, list(METHODS), list(range(1, settings.seeds + 1)))


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m studies.ablation",
        description="Train AIRL and CBFIRL and filter AIRL with the CBF-QP on every env and "
        "seed, evaluate all on the same episodes, and write the CSV/JSON results, the "
        "LaTeX tables of the paper's Table 1 and its figures. Finished runs are cached "
        "under $CBFIRL_CACHE/ablation (default .cache/cbfirl/ablation): a rerun resumes "
        "an interrupted study and only re-renders a finished one.",
    )
    add_study_arguments(parser)
    parser.add_argument(
        "--methods",
        default=None,
        help=f"comma-separated subset of {','.join(METHODS)} (default all; airl always runs, "
        "and the run a filtered method filters)",
    )
    add_run_arguments(parser, PROFILES["smoke"].out)
    parser.add_argument(
        "--no-figures", action="store_true", help="write the CSV, JSON and tables only"
    )
    args = parser.parse_args(argv)
    return interruptible(lambda: _run(args))


def _refuse_unread_filter_flags(args, methods: list[str]) -> None:
    """A filter's flags (``--predictive.*``) when no method run here reads them: an error."""
    readers: dict[str, list[str]] = {spec.slot: [] for spec in FILTERS.values()}
    for name, method in METHODS.items():
        if isinstance(method, FilteredMethod):
            readers[FILTERS[method.filter].slot].append(name)
    # and the stages trained with the QP filter (in their loop, as their policy's layer)
    readers["filter"] += [name for name, stage in stages().items() if stage.filter]
    for slot, names in readers.items():
        if not set(names) & set(methods):
            refuse_flags(
                args, [f"{slot}."], f"is read only by {', '.join(names)}, which --methods "
                "does not run"
            )  # fmt: skip


def _run(args) -> int:
    profile, envs, seeds = study_from_args(args)
    methods = with_prerequisites(choose(args.methods, tuple(METHODS), "method"))
    _refuse_unread_filter_flags(args, methods)
    out, client = run_target(
        args, profile, default=default_out("ablation", args.profile, profile, envs, PAPER_ENVS)
    )
    # the figures evaluate networks here: with several threads float32 products vary in
    # their last bits from run to run, and the figures' bytes with them
    torch.set_num_threads(1)
    cache = study_cache()
    nodes = build_grid(profile, envs, methods, seeds)
    t0 = time.perf_counter()
    results, ran = run_study(
        nodes, cache, jobs=args.jobs, client=client, progress=not args.quiet,
        workers_wait=args.workers_wait,
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    report.write_outputs(
        out,
        profile=args.profile,
        settings=profile,
        nodes=nodes,
        results=results,
        cache=cache,
        study_seconds=seconds,
        ran=len(ran),
        methods=methods,
        claims=tuple(CLAIMS),
    )
    if not args.no_figures:
        shown = replace(profile, episodes=reported_episodes(profile))  # the reported episodes'
        figures.write_figures(out / "paper" / "figures", nodes=nodes, cache=cache, settings=shown,
                              results=reported_results(nodes, results, profile))  # fmt: skip
    print(
        f"{len(nodes)} runs ({len(ran)} run now, {len(nodes) - len(ran)} from the cache) in "
        f"{seconds:.0f} s -> {out / 'results'}, {out / 'paper'}"
    )
    for warning in unsolved_warnings(nodes, results):  # the last lines, after the outputs
        print(warning)
    return 0


register_study("ablation", PROFILES, reachable)

if __name__ == "__main__":
    sys.exit(main())
