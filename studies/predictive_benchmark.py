"""Predictive safety filter benchmark: its time per state against the QP filter's, same states.

The states are a study evaluation's: the ablation's AIRL run (``--seed``, on ``--profile``)
behind the predictive filter, on ``--episodes`` episodes of evaluation seed
``--eval-seed``, for their first ``--steps`` steps. At every step both filters, at the same
alpha and otherwise the profile's configs, filter the same states and the AIRL policy's
own inputs there (u_ref); the predictive filter's inputs drive the episodes, so that its
warm start is its own last plan, as in a study. Per env and alpha: microseconds per
filtered state by each filter's own clock (its seconds over its states, the median of
``--repeats`` runs), their ratio, the share of states the predictive filter refined (u_ref
held failed its check along its own path) and where its time went, in microseconds per
state (:data:`solvers.predictive_filter.PARTS`). The AIRL run and the barrier are the
study cache's nodes, trained there first where no study has left them.

A second table gives the floor of what the filter computes: per state, the barrier's
agent-obstacle pairs it evaluates (with their gradient in the SQP's linearisations, the
value alone in its checks) and the QPs it solves, the pairs priced at the cheapest rate
torch gives them here (:func:`pair_seconds`, float32; the filter's own are float64) and
the QPs at DAQP's own solve time as it reports it (its set-up and the call from Python
aside; NaN where the filter's backend is not DAQP). The same plans cost less only with a
barrier evaluated faster than torch does here or QPs solved faster than DAQP, so a floor
ratio over 5 says that within 5 times of the QP filter takes fewer pairs or QPs, or those.

    python -m studies.predictive_benchmark                   # 3 envs, alpha 1 2 5 10, B = 100
    python -m studies.predictive_benchmark --episodes 1024 --steps 10 --repeats 1
    python -m studies.predictive_benchmark --profile smoke --envs racecar-8    # a first look

Writes ``--out`` (CSV) and prints both tables as markdown (``BENCHMARKS.md``'s form).
"""

from __future__ import annotations

import math
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from cbfirl.barrier import Barrier, load_barrier
from cbfirl.cli import (
    Parser,
    count_arg,
    guarded,
    progress_bar,
    seed_arg,
    writable_cache,
    writable_folder,
)
from cbfirl.envs import ENV_NAMES, PAPER_ENVS, make_env
from cbfirl.io import write_csv_atomic
from cbfirl.policies import policy_factory
from cbfirl.rollout import check_episodes, initial_states
from solvers.config import ConfigError, UsageError
from solvers.filters import make_filter
from solvers.predictive_filter import PARTS, PredictiveFilter
from studies.command import choose
from studies.grid import build_grid
from studies.profiles import PROFILES, StudyProfile
from studies.runner import run_study, study_cache

ALPHAS = (1.0, 2.0, 5.0, 10.0)
"""The frontier's alphas of the predictive filter (each at most 1 / dt on every env)."""


def trained_policy(profile: StudyProfile, env: str, seed: int, progress: bool):
    """The ablation's AIRL run of ``seed`` on ``env`` (its policy factory) and its barrier.

    Read from the study cache, or trained into it first (as ``studies.ablation`` would).
    """
    nodes = build_grid(profile, [env], ["airl"], [seed])
    cache = study_cache()
    run_study(nodes, cache, jobs=1, progress=progress, desc=f"AIRL run {env}")
    by_kind = {n.kind: n for n in nodes}
    barrier, _ = load_barrier(by_kind["barrier"].artefact(cache), env=env)
    return policy_factory(str(by_kind["airl"].folder(cache))), barrier


def time_filters(
    env_name: str, make_policy, barrier: Barrier, profile: StudyProfile, alpha: float, *,
    episodes: int, steps: int, eval_seed: int,
) -> dict:  # fmt: skip
    """One run: both filters at ``alpha`` on the same states; seconds and states of each.

    Returns the QP filter's and the predictive filter's seconds, the states filtered, the
    predictive filter's seconds per part and its refined states.
    """
    env = make_env(env_name, num_envs=episodes)
    policy = make_policy(env)
    qp = make_filter(env.system, barrier, replace(profile.filter, alpha=alpha))
    predictive = make_filter(env.system, barrier, replace(profile.predictive, alpha=alpha))
    seconds = {"qp": 0.0, "predictive": 0.0}
    parts = dict.fromkeys(PARTS, 0.0)
    counts = counted_work(predictive)
    refined = states = 0
    env.reset(state=initial_states(env_name, episodes, eval_seed))
    for _ in range(min(steps, env.horizon)):
        x = env.state
        u_ref = policy(x)
        _, info = qp(x, u_ref)
        seconds["qp"] += info["lie_s"] + info["build_s"] + info["solve_s"]
        u, info = predictive(x, u_ref)
        seconds["predictive"] += info["lie_s"] + info["build_s"] + info["solve_s"]
        for part, s in info["parts_s"].items():
            parts[part] += s
        refined += int(info["refined"].sum())
        states += len(x)
        env.step(env.check_action(u))
    daqp_s = getattr(predictive.sqp.backend, "reported_s", math.nan)
    return {**seconds, "parts": parts, "refined": refined, "states": states, **counts,
            "daqp_s": daqp_s}  # fmt: skip


def counted_work(predictive: PredictiveFilter) -> dict[str, int]:
    """Counters of the barrier's pairs and the QPs in ``predictive``'s calls from now on.

    Wraps this filter's prediction's ``barrier_along`` and its QPs' ``solve_batch``: pairs with
    the gradient (the SQP's linearisations), pairs of the value alone (the checks), QPs.
    """
    counts = {"gradient_pairs": 0, "value_pairs": 0, "qps": 0}
    prediction, backend = predictive.prediction, predictive.sqp.backend
    along, solve = prediction.barrier_along, backend.solve_batch

    def barrier_along(agent, obstacles, *, gradient=True, first=0):
        counts["gradient_pairs" if gradient else "value_pairs"] += math.prod(obstacles.shape[:3])
        return along(agent, obstacles, gradient=gradient, first=first)

    def solve_batch(problem):
        counts["qps"] += len(problem)
        return solve(problem)

    prediction.barrier_along, backend.solve_batch = barrier_along, solve_batch
    return counts


def pair_seconds(
    barrier: Barrier, *, sizes: tuple[int, ...] = (2048, 8192, 16384), repeats: int = 7
) -> tuple[float, float]:
    """Seconds per pair of the barrier's value, and of its value and gradient in the agent.

    In float32 torch on random pairs, at the cheaper of the batch ``sizes``, the least of
    ``repeats`` timed passes after an untimed one (a floor: a shared machine's noise only
    adds to it). The cheapest way torch computes them here; the filter's own double
    precision costs about twice as much (``BENCHMARKS.md``).
    """
    nb = barrier.system.body_dim
    generator = torch.Generator().manual_seed(0)
    best = math.inf, math.inf
    for pairs in sizes:
        agent, obstacle = (torch.randn(pairs, nb, generator=generator) for _ in range(2))
        value, both = [], []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            with torch.no_grad():
                barrier.pairs(agent, obstacle)
            t1 = time.perf_counter()
            z = agent.clone().requires_grad_(True)
            torch.autograd.grad(barrier.pairs(z, obstacle).sum(), z)
            t2 = time.perf_counter()
            value.append((t1 - t0) / pairs)
            both.append((t2 - t1) / pairs)
        best = min(best[0], *value[1:]), min(best[1], *both[1:])
    return best


def benchmark_row(
    env_name: str, alpha: float, runs: list[dict], *, episodes: int, steps: int,
    pair_s: tuple[float, float],
) -> dict:  # fmt: skip
    """One row of the tables: medians over ``runs`` of microseconds per state.

    ``pair_s``: :func:`pair_seconds` of the env's barrier, which prices the floor.
    """

    def us(values) -> float:
        return 1e6 * statistics.median(values)

    per = [r["states"] for r in runs]
    qp = us(r["qp"] / n for r, n in zip(runs, per, strict=True))
    predictive = us(r["predictive"] / n for r, n in zip(runs, per, strict=True))
    row = {
        "env": env_name, "alpha": alpha, "episodes": episodes, "steps": steps,
        "repeats": len(runs), "qp_us": qp, "predictive_us": predictive,
        "ratio": predictive / qp, "refined": runs[0]["refined"] / per[0],
    }  # fmt: skip
    for part in PARTS:
        row[f"{part}_us"] = us(r["parts"][part] / n for r, n in zip(runs, per, strict=True))
    # the work is the same in every run (the same states and plans); its time is not
    for work in ("gradient_pairs", "value_pairs", "qps"):
        row[work] = runs[0][work] / per[0]
    value_s, gradient_s = pair_s
    row["pair_value_us"], row["pair_gradient_us"] = 1e6 * value_s, 1e6 * gradient_s
    barrier_s = row["gradient_pairs"] * gradient_s + row["value_pairs"] * value_s
    row["barrier_floor_us"] = 1e6 * barrier_s
    row["daqp_own_us"] = us(r["daqp_s"] / n for r, n in zip(runs, per, strict=True))
    row["floor_us"] = row["barrier_floor_us"] + row["daqp_own_us"]
    row["floor_ratio"] = row["floor_us"] / qp
    return row


def _table(head: list[str], rows: list[dict], cells) -> str:
    """A markdown table: env, alpha, QP, predictive, then ``head``, a line per row.

    ``cells(row)`` gives a row's cells under ``head``.
    """
    lines = ["| " + " | ".join(["env", "alpha", "QP", "predictive", *head]) + " |",
             "|" + " --- |" * (4 + len(head))]  # fmt: skip
    for r in rows:
        first = [r["env"], f"{r['alpha']:g}", f"{r['qp_us']:,.0f}", f"{r['predictive_us']:,.0f}"]
        lines.append("| " + " | ".join([*first, *cells(r)]) + " |")
    return "\n".join(lines) + "\n"


def markdown(rows: list[dict]) -> str:
    """The rows as ``BENCHMARKS.md``'s table: times in microseconds per filtered state."""
    return _table(["ratio", "refined", *PARTS], rows, lambda r: [
        f"{r['ratio']:.1f}x", f"{r['refined']:.0%}", *(f"{r[f'{p}_us']:,.0f}" for p in PARTS)
    ])  # fmt: skip


def floor_markdown(rows: list[dict]) -> str:
    """The floor of the rows' work (module docstring), per filtered state."""
    head = ["pairs with gradient", "pairs, value", "QPs", "barrier floor", "DAQP own", "floor",
            "floor ratio"]  # fmt: skip
    return _table(head, rows, lambda r: [
        f"{r['gradient_pairs']:,.0f}", f"{r['value_pairs']:,.0f}", f"{r['qps']:.2f}",
        f"{r['barrier_floor_us']:,.0f}", f"{r['daqp_own_us']:,.0f}", f"{r['floor_us']:,.0f}",
        f"{r['floor_ratio']:.1f}x",
    ])  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m studies.predictive_benchmark",
        description="Time the predictive safety filter against the QP filter on the same "
        "states of a study evaluation (the ablation's AIRL run behind the predictive "
        "filter), per env and alpha, with the predictive filter's time split by part.",
    )
    parser.add_argument(
        "--envs", default=None,
        help=f"comma-separated subset of {','.join(ENV_NAMES)} (default: the paper's)",
    )  # fmt: skip
    parser.add_argument(
        "--alphas", type=float, nargs="+", default=list(ALPHAS),
        help="class-K gains of both filters, 1/s (default 1 2 5 10: the frontier's)",
    )  # fmt: skip
    parser.add_argument(
        "--episodes", type=count_arg, default=100,
        help="B, the episodes filtered at once (default 100: a study evaluation's)",
    )  # fmt: skip
    parser.add_argument(
        "--steps", type=count_arg, default=50,
        help="time steps timed from each episode's start (default 50: half a racecar "
        "episode, where most of its obstacles are met; at most the horizon)",
    )  # fmt: skip
    parser.add_argument(
        "--repeats", type=count_arg, default=3,
        help="timed runs on the same states; the table gives their medians (default 3)",
    )  # fmt: skip
    parser.add_argument(
        "--profile", choices=list(PROFILES), default="paper",
        help="the ablation profile of the AIRL run, the barrier and both filters' other "
        "settings (default paper)",
    )  # fmt: skip
    parser.add_argument(
        "--seed", type=seed_arg, default=1, help="training seed of the AIRL run (default 1)"
    )
    parser.add_argument(
        "--eval-seed", type=seed_arg, default=0,
        help="evaluation seed of the episodes (default 0: the studies' reported episodes)",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=Path("results/predictive_benchmark.csv"),
        help="CSV output (default results/predictive_benchmark.csv)",
    )  # fmt: skip
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    envs = choose(args.envs, ENV_NAMES, "env", default=PAPER_ENVS)
    profile = PROFILES[args.profile]
    for env_name in envs:
        check_episodes(env_name, args.episodes)
        system = make_env(env_name).system
        for alpha in args.alphas:
            try:  # the predictive config's own checks: its gain's bound, the batch's memory
                replace(profile.predictive, alpha=alpha).check_for(system, args.episodes)
            except ConfigError as e:
                raise UsageError(
                    f"--alphas {alpha:g} on {env_name} (B = {args.episodes}): {e.field} {e.message}"
                ) from None
    writable_folder(args.out.parent, "--out's folder")
    writable_cache()
    torch.set_num_threads(1)
    progress = not args.quiet
    runs = {env_name: trained_policy(profile, env_name, args.seed, progress) for env_name in envs}
    pair_s = {env_name: pair_seconds(runs[env_name][1]) for env_name in envs}
    jobs = [(e, a) for e in envs for a in args.alphas]
    bar = progress_bar(total=len(jobs) * args.repeats, desc="predictive benchmark",
                       enabled=progress, unit="run")  # fmt: skip
    rows = []
    for env_name, alpha in jobs:
        timed = []
        for _ in range(args.repeats):
            timed.append(time_filters(
                env_name, *runs[env_name], profile, alpha, episodes=args.episodes,
                steps=args.steps, eval_seed=args.eval_seed,
            ))  # fmt: skip
            bar.update()
        steps = timed[0]["states"] // args.episodes
        rows.append(benchmark_row(
            env_name, alpha, timed, episodes=args.episodes, steps=steps, pair_s=pair_s[env_name]
        ))  # fmt: skip
    bar.close()
    write_csv_atomic(args.out, rows)
    print(f"us per filtered state, B = {args.episodes}, one thread; refined: states the "
          "predictive filter planned for")  # fmt: skip
    print(markdown(rows), end="")
    print("\nThe floor of the same work, us per filtered state: the barrier's pairs at torch's "
          "float32 rate, the QPs at DAQP's own solve time")  # fmt: skip
    print(floor_markdown(rows), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
