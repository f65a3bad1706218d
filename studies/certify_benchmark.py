"""The verifier's speed: boxes per second and the share certified, per env and condition.

    python -m studies.certify_benchmark                       # every built-in robot's env
    python -m studies.certify_benchmark --envs racecar-8 --boxes 1000000

For each env, the ablation's barrier of the profile (read from the study cache, or trained
into it first, as ``studies.ablation`` would) is verified as ``python -m cbfirl.inspect
--certify`` verifies it (:func:`cbfirl.barrier.certified.certificate`: R1 and R3 over the
box of the demonstrations' pairs w = (q, r) widened by 0.1 per side), ``--runs`` times on
one thread; a row gives w's dimensions, the median boxes per second with every run's, the
seconds and the shares certified and refuted at that budget. A second table asks how
complete the verifier is: R1 and R3 of a valid barrier of the racecar's pair and of a tanh
network fitted to it (:mod:`solvers.certify_reference`), at the same budget.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

import torch

from cbfirl.barrier import load_barrier
from cbfirl.barrier.certified import CertifyConfig, certificate
from cbfirl.cli import Parser, count_arg, guarded, progress_bar, writable_cache, writable_folder
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import ENV_NAMES, make_env
from cbfirl.io import write_csv_atomic
from solvers.certify import CONDITIONS, Search, certify, racecar_pair
from solvers.certify_reference import DOMAIN, braking_barrier, fitted_network
from studies.command import choose
from studies.nodes import barrier_node, data_node
from studies.profiles import PROFILES, TRAIN_PROFILES
from studies.runner import run_study, study_cache

ENVS = ("racecar-8", "racecar-16", "unicycle-8", "drone-32")
"""One env per built-in robot the verifier takes, the racecar at both densities."""


def study_barrier(profile: str, env: str, progress: bool):
    """The ablation's barrier of ``env`` under ``profile`` and its dataset (trained if missing)."""
    study = PROFILES[profile]
    data = data_node(study, env)
    node = barrier_node(data, TRAIN_PROFILES[study.train_profile].barrier)
    cache = study_cache()
    run_study([data, node], cache, jobs=1, progress=progress, desc=f"barrier {env}")
    barrier, _ = load_barrier(node.artefact(cache), env=env)
    return barrier, load_or_generate(DataConfig(env=env, episodes=data.spec.data_episodes))


def benchmark_rows(env: str, barrier, data, config: CertifyConfig, runs: int, bar) -> list[dict]:
    """One row per condition: w's dimensions, boxes per second, seconds and shares."""
    system = make_env(env).system
    results = []
    for _ in range(runs):
        results.append(certificate(system, data, barrier.double(), config))
        bar.update()
    rows = []
    for condition in results[0]:
        per = [r[condition] for r in results]
        rates = [p["boxes_explored"] / p["seconds"] for p in per]
        rows.append({
            "env": env, "condition": condition, "dims": len(per[0]["domain"][0]),
            "boxes": per[0]["boxes_explored"],
            "boxes_per_s_median": round(statistics.median(rates)),
            "boxes_per_s_runs": " ".join(str(round(r)) for r in rates),
            "seconds_median": round(statistics.median(p["seconds"] for p in per), 2),
            "certified_share": per[0]["certified_share"],
            "refuted_share": per[0]["refuted_share"], "verdict": per[0]["verdict"],
        })  # fmt: skip
    return rows


def completeness_rows(config: CertifyConfig) -> list[dict]:
    """R1 and R3 of a valid barrier and of a network fitted to it, on the racecar's pair.

    The braking-distance barrier (valid on :data:`solvers.certify_reference.DOMAIN`) and a
    32x32 tanh network of the learned barrier's form fitted to it: what the verifier proves
    of a network that is (nearly) valid, at the same budget.
    """
    robot = make_env("racecar-8").system.robot
    radius = 0.07
    dyn = racecar_pair(robot.A, robot.B, robot.u_max, radius)
    braking = braking_barrier(radius)
    fitted = fitted_network(braking[1], DOMAIN, radius)
    barriers = {"braking (valid)": braking, "network fitted to it": fitted}
    search = Search(depth=config.depth, max_boxes=config.boxes)
    rows = []
    for name, (bounds, h) in barriers.items():
        for condition in CONDITIONS:
            r = certify(condition, bounds, h, dyn, DOMAIN, alpha=config.alpha, search=search)
            rows.append({"barrier": name, "condition": condition, "boxes": r["boxes_explored"],
                         "seconds": round(r["seconds"], 2), "verdict": r["verdict"],
                         "certified_share": r["certified_share"],
                         "refuted_share": r["refuted_share"]})  # fmt: skip
    return rows


def markdown(rows: list[dict]) -> str:
    """The rows as the table of ``BENCHMARKS.md``."""
    head = ("| env | w's dimensions | condition | boxes per second, median (runs) | seconds | "
            "certified | refuted |\n| --- | --- | --- | --- | --- | --- | --- |\n")  # fmt: skip
    body = "".join(
        f"| {r['env']} | {r['dims']} | {r['condition']} | {r['boxes_per_s_median']:,} "
        f"({r['boxes_per_s_runs'].replace(' ', ', ')}) | {r['seconds_median']} | "
        f"{r['certified_share']:.1%} | {r['refuted_share']:.1%} |\n"
        for r in rows
    )
    return head + body


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m studies.certify_benchmark",
        description="Time the sound verifier of the CBF conditions (cbfirl.inspect --certify) "
        "on the ablation's barrier of each env: boxes per second, seconds and the share "
        "of the domain certified, per condition, one thread.",
    )
    parser.add_argument(
        "--envs", default=None,
        help=f"comma-separated subset of {','.join(ENV_NAMES)} (default: {','.join(ENVS)})",
    )  # fmt: skip
    parser.add_argument("--boxes", type=count_arg, default=200_000,
                        help="boxes explored per condition at most (default 200 000)")  # fmt: skip
    parser.add_argument("--depth", type=count_arg, default=40,
                        help="splits of a box at most (default 40)")  # fmt: skip
    parser.add_argument("--runs", type=count_arg, default=3,
                        help="timed runs per env; the table gives medians (default 3)")  # fmt: skip
    parser.add_argument(
        "--profile", choices=list(PROFILES), default="paper",
        help="the ablation profile whose barrier is verified (default paper)",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=Path("results/certify_benchmark.csv"),
        help="CSV output (default results/certify_benchmark.csv)",
    )  # fmt: skip
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    envs = choose(args.envs, ENV_NAMES, "env", default=list(ENVS))
    config = CertifyConfig(depth=args.depth, boxes=args.boxes)
    writable_folder(args.out.parent, "--out's folder")
    writable_cache()
    torch.set_num_threads(1)
    progress = not args.quiet
    barriers = {env: study_barrier(args.profile, env, progress) for env in envs}
    bar = progress_bar(total=len(envs) * args.runs, desc="certify benchmark", enabled=progress,
                       unit="run")  # fmt: skip
    rows = [row for env in envs
            for row in benchmark_rows(env, *barriers[env], config, args.runs, bar)]  # fmt: skip
    bar.close()
    write_csv_atomic(args.out, rows)
    print(f"the verifier at {args.boxes:,} boxes per condition, depth {args.depth}, one thread")
    print(markdown(rows), end="")
    print("\ncompleteness on the racecar's pair: a valid barrier and a network fitted to it")
    print("| barrier | condition | verdict | certified | refuted | boxes | seconds |\n"
          "| --- | --- | --- | --- | --- | --- | --- |")  # fmt: skip
    for r in completeness_rows(config):
        print(f"| {r['barrier']} | {r['condition']} | {r['verdict']} | "
              f"{r['certified_share']:.1%} | {r['refuted_share']:.1%} | {r['boxes']:,} | "
              f"{r['seconds']} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
