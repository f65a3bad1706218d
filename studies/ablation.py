r"""The ablation study of the paper's Table 1: AIRL, CBFIRL and AIRL + QP filter.

For every env and training seed: AIRL is trained, CBFIRL is trained from that AIRL run,
and the AIRL policy is wrapped in the QP safety filter on the same learned barrier (one
barrier per env, the one CBFIRL's derivative loss uses). A control, ``cbfirl-w0``, trains
the same AIRL run on for CBFIRL's iterations with w = 0, so that the effect of the
derivative loss is told apart from that of the extra training. Every method is evaluated
on the same episodes (evaluation seed 0). The grid is a small dependency graph::

    data(env) -> barrier(env) ---------------+--> cbfirl(env, seed), cbfirl-w0(env, seed)
         \--> airl(env, seed) ---------------+--> airl+qp(env, seed)

Every node is cached under ``$CBFIRL_CACHE/ablation/ENV/NAME-sSEED-HASH`` (HASH covers
the whole config the node depends on); a node is done when its ``result.json`` exists,
so an interrupted study resumes where it stopped and a finished one only re-renders.

    python -m studies.ablation                    # paper profile, every env, 10 seeds
    python -m studies.ablation --profile smoke    # 1 seed, tiny budgets (~40 s)
    python -m studies.ablation --envs racecar-8 --seeds 3 --jobs 2

Outputs (under ``--out``): ``results/ablation.csv``, ``.json`` and ``.md`` (beside the
paper's Table 1),
``paper/tables/ablation.tex`` and ``ablation_ci.tex``, ``paper/figures/*.{pdf,png}``.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import hashlib
import json
import multiprocessing
import os
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from tqdm import tqdm

from cbfirl.cli import UsageError, guarded
from cbfirl.envs import ENV_NAMES
from cbfirl.evaluate import Metrics

METHODS = ("airl", "cbfirl-w0", "cbfirl", "airl+qp")
ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class StudyProfile:
    """Budgets and settings of one study profile."""

    train_profile: str
    """Profile of ``cbfirl.train`` (AIRL, CBFIRL, barrier and data budgets)."""
    seeds: int
    """Training seeds 1..seeds."""
    episodes: int = 100
    """Evaluation episodes per run, shared by every method."""
    eval_seed: int = 0
    """Seed of the evaluation episodes (training episodes never use it)."""
    alpha: float = 5.0
    """alpha(h) = alpha h of the QP filter's CBF condition. Chosen on validation episodes
    (evaluation seed 1, AIRL seeds 1-3): on racecar-8 alpha = 1 / 2 / 5 / 10 cost 0.16 /
    0.09 / 0.05 / 0.03 of AIRL's success and left 0 / 0 / 0.04 / 0.10 collisions per
    episode (from 0.55); racecar-16 and drone-32 agree that 5 is where the success cost
    levels off. Rechecked with AIRL's behaviour-cloning weight at 0.5 (racecar-8, AIRL
    seeds 1-3, success 1.00): alpha = 2 / 5 / 10 / 20 cost 0.04 / 0.02 / 0.01 / 0.01 of
    success and left 0 / 0.03 / 0.06 / 0.06 collisions per episode (from 0.47)."""
    qp_backend: str = "qpsolvers:daqp"
    """QP backend of the filter (the fastest in BENCHMARKS.md)."""
    bootstrap: int = 2000
    """Bootstrap resamples of the confidence-interval table."""
    out: str = "."
    """Default output folder (relative to the repository root)."""


PROFILES = {
    "paper": StudyProfile(train_profile="paper", seeds=10),
    "smoke": StudyProfile(train_profile="smoke", seeds=1, out="runs/ablation-smoke"),
}

# Rough single-thread seconds of each node in the paper profile (measured), to weigh the
# progress bar so its ETA means something; only their ratios matter.
COST = {"data": 5, "barrier": 40, "airl": 110, "cbfirl": 85, "cbfirl-w0": 40, "airl+qp": 15}


@dataclass(frozen=True)
class Node:
    """One cached piece of work: data or barrier of an env, or one method on one seed."""

    kind: str
    env: str
    seed: int = 0
    config: dict = field(default_factory=dict, compare=False)
    deps: tuple[Node, ...] = field(default=(), compare=False)

    @property
    def key(self) -> str:
        """Hash of everything the node's result depends on (its deps by their keys)."""
        text = json.dumps(
            {
                "kind": self.kind,
                "env": self.env,
                "seed": self.seed,
                **self.config,
                "deps": [d.key for d in self.deps],
            },
            sort_keys=True,
        )
        return hashlib.sha256(text.encode()).hexdigest()[:10]

    @property
    def name(self) -> str:
        """``kind env seed``, for messages."""
        return f"{self.kind} {self.env}" + (f" s{self.seed}" if self.seed else "")

    def folder(self, cache: Path) -> Path:
        """Where the node's files and ``result.json`` live."""
        name = self.kind.replace("+", "-") + (f"-s{self.seed}" if self.seed else "")
        return cache / self.env / f"{name}-{self.key}"

    def dep_folders(self, cache: Path) -> dict[str, Path]:
        """The folders of the nodes this one needs, by their kind."""
        return {d.kind: d.folder(cache) for d in self.deps}


def build_grid(
    profile: StudyProfile, envs: list[str], methods: list[str], seeds: list[int]
) -> list[Node]:
    """The nodes of the study; AIRL runs first (the longest), then what needs them."""
    from cbfirl.train import PROFILES as TRAIN_PROFILES

    train = TRAIN_PROFILES[profile.train_profile]
    base = {"train_profile": profile.train_profile}
    evaluation = {**base, "episodes": profile.episodes, "eval_seed": profile.eval_seed}
    roots, airls, after = [], [], []
    for env in envs:
        data = Node("data", env, config={**base, "data_episodes": train.data_episodes})
        barrier = Node(
            "barrier", env, config={**base, "barrier": asdict(train.barrier)}, deps=(data,)
        )
        roots += [data, barrier]
        for seed in seeds:
            cfg = {**evaluation, "airl": asdict(train.airl)}
            airl = Node("airl", env, seed, config=cfg, deps=(data,))
            airls.append(airl)
            stages = {"cbfirl-w0": replace(train.cbfirl, weight=0.0), "cbfirl": train.cbfirl}
            for kind, stage in stages.items():
                if kind in methods:
                    cfg = {**evaluation, "cbfirl": asdict(stage)}
                    after.append(Node(kind, env, seed, config=cfg, deps=(airl, barrier)))
            if "airl+qp" in methods:
                cfg = {**evaluation, "alpha": profile.alpha, "qp_backend": profile.qp_backend}
                after.append(Node("airl+qp", env, seed, config=cfg, deps=(airl, barrier)))
    return roots + airls + after


_METRICS = tuple(f.name for f in fields(Metrics) if f.name != "episodes")


def execute(node: Node, cache: Path) -> dict:
    """Run one node in this process (one torch thread) and write its ``result.json``."""
    import torch

    from cbfirl.barrier import barrier_of_env, satisfaction, save_barrier
    from cbfirl.cbfirl import CBFIRLConfig
    from cbfirl.data import DataConfig, load_or_generate, write_text_atomic
    from cbfirl.train import PROFILES as TRAIN_PROFILES
    from cbfirl.train import train

    torch.set_num_threads(1)
    folder = node.folder(cache)
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    profile = node.config["train_profile"]
    budgets = TRAIN_PROFILES[profile]
    deps = node.dep_folders(cache)
    if node.kind == "data":
        data = load_or_generate(DataConfig(env=node.env, episodes=budgets.data_episodes))
        result = {"demonstration_steps": int(data.obs.shape[0])}
    elif node.kind == "barrier":
        data = load_or_generate(DataConfig(env=node.env, episodes=budgets.data_episodes))
        barrier = barrier_of_env(node.env, data, config=budgets.barrier)
        heldout = satisfaction(barrier, data.safe_heldout, data.dangerous_heldout)
        save_barrier(barrier, folder / "barrier.pt", env=node.env, extra={"heldout": heldout})
        result = {"heldout": heldout}
    elif node.kind in ("airl", "cbfirl", "cbfirl-w0"):
        stage = node.config.get("cbfirl")
        r = train(
            "airl" if node.kind == "airl" else "cbfirl",
            node.env,
            node.seed,
            folder,
            profile=profile,
            resume=True,
            airl_run=deps.get("airl"),
            cbfirl_config=CBFIRLConfig(**stage) if stage else None,
            barrier_path=deps["barrier"] / "barrier.pt" if "barrier" in deps else None,
            eval_episodes=node.config["episodes"],
            eval_seed=node.config["eval_seed"],
        )
        result = {k: r[k] for k in (*_METRICS, "train_seconds", "per_episode")}
    else:
        result = _evaluate_filtered(node, deps)
    result["seconds"] = time.perf_counter() - t0
    write_text_atomic(folder / "result.json", json.dumps(result, indent=1) + "\n")
    return result


def _evaluate_filtered(node: Node, deps: dict[str, Path]) -> dict:
    """AIRL + QP filter: the AIRL policy's inputs filtered on the env's barrier."""
    from cbfirl.cli import barrier_for
    from cbfirl.evaluate import evaluate_episodes, policy_factory

    barrier = barrier_for(node.env, deps["barrier"] / "barrier.pt")
    make = policy_factory(
        str(deps["airl"]),
        barrier=barrier,
        qp_backend=node.config["qp_backend"],
        alpha=node.config["alpha"],
    )
    m, outcomes = evaluate_episodes(
        node.env, make, episodes=node.config["episodes"], seed=node.config["eval_seed"]
    )
    return {**{k: asdict(m)[k] for k in _METRICS}, "per_episode": outcomes.per_episode()}


def load_result(node: Node, cache: Path) -> dict | None:
    """The node's cached result, or None when it has not finished."""
    path = node.folder(cache) / "result.json"
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def run_grid(
    nodes: list[Node], cache: Path, executor: cf.Executor | None, *, progress: bool = True
) -> tuple[dict[Node, dict], list[Node]]:
    """Every node's result: cached ones read, the rest run as their deps finish.

    Returns the results and the nodes that ran now. With ``executor`` None the nodes
    run one after the other in this process.
    """
    results = {n: r for n in nodes if (r := load_result(n, cache)) is not None}
    todo = [n for n in nodes if n not in results]
    ran: list[Node] = []
    bar = tqdm(
        total=sum(COST[n.kind] for n in nodes),
        initial=sum(COST[n.kind] for n in results),
        disable=not progress,
        desc="ablation",
        bar_format="{l_bar}{bar}| {postfix} [{elapsed}<{remaining}]",
        postfix=f"{len(results)}/{len(nodes)} runs",
    )

    def finished(node: Node, result: dict) -> None:
        results[node] = result
        ran.append(node)
        bar.set_postfix_str(f"{len(results)}/{len(nodes)} runs, last: {node.name}", refresh=False)
        bar.update(COST[node.kind])

    running: dict[cf.Future, Node] = {}
    try:
        while todo or running:
            for n in [n for n in todo if all(d in results for d in n.deps)]:
                todo.remove(n)
                if executor is None:
                    finished(n, execute(n, cache))
                else:
                    running[executor.submit(execute, n, cache)] = n
            if running:
                done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    finished(running.pop(f), f.result())
    finally:
        for f in running:
            f.cancel()
        bar.close()
    return results, ran


def parse_seeds(text: str) -> list[int]:
    """``--seeds``: a count N (seeds 1..N) or a comma-separated list of seeds."""
    try:
        seeds = [int(s) for s in text.split(",")] if "," in text else list(range(1, int(text) + 1))
    except ValueError:
        raise UsageError(f"--seeds must be a count or a list like 1,2,3, got {text!r}") from None
    if not seeds or any(s < 1 for s in seeds) or len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds must be a positive count or distinct seeds >= 1, got {text!r}")
    return seeds


def _choose(text: str | None, valid: tuple[str, ...], what: str) -> list[str]:
    if text is None:
        return list(valid)
    chosen = [t.strip() for t in text.split(",") if t.strip()]
    for c in chosen:
        if c not in valid:
            raise UsageError(f"unknown {what} {c!r}; valid: {', '.join(valid)}")
    if not chosen:
        raise UsageError(f"--{what}s names none")
    return [v for v in valid if v in chosen]


def connect(address: str):
    """A dask.distributed client on ``address``; UsageError when none answers."""
    try:
        from distributed import Client
    except ImportError as e:  # pragma: no cover - distributed is a dependency
        raise UsageError("--scheduler needs dask.distributed (pip install distributed)") from e
    try:
        return Client(address, timeout="5s")
    except (OSError, TimeoutError, ValueError) as e:
        raise UsageError(f"cannot reach dask scheduler {address!r}: {e}") from e


def _stop(executor: cf.Executor | None, *, now: bool = False) -> None:
    """Shut the executor down; ``now``: also stop the local workers' unfinished runs."""
    if isinstance(executor, cf.ProcessPoolExecutor):
        if now:
            _ignore_cancelled_future_race()
        executor.shutdown(wait=not now, cancel_futures=True)
        if now:  # a worker left running would write into a run a restarted study resumes
            for child in multiprocessing.active_children():
                child.terminate()
    elif executor is not None:  # dask's executor: cancels what has not finished
        executor.shutdown(wait=False)


def _ignore_cancelled_future_race() -> None:
    """Silence the pool's manager thread when it fails futures we have just cancelled.

    CPython before 3.12 raises InvalidStateError there (gh-107219) and prints a
    traceback over the one-line message of a stopped study; nothing is lost by it.
    """
    previous = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        if not issubclass(args.exc_type, cf.InvalidStateError):
            previous(args)

    threading.excepthook = hook


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(
        prog="python -m studies.ablation",
        description="Train AIRL and CBFIRL and filter AIRL with the CBF-QP on every env and "
        "seed, evaluate all on the same episodes, and write the CSV/JSON results, the "
        "LaTeX tables of the paper's Table 1 and its figures. Finished runs are cached "
        "under $CBFIRL_CACHE/ablation (default .cache/cbfirl/ablation): a rerun resumes "
        "an interrupted study and only re-renders a finished one.",
    )
    parser.add_argument(
        "--profile",
        default="paper",
        help="paper (default: full budgets, 10 seeds, about 65 minutes on 2 cores) or smoke "
        "(1 seed, tiny budgets, about 40 s)",
    )
    parser.add_argument(
        "--envs",
        default=None,
        help=f"comma-separated subset of {','.join(ENV_NAMES)} (default all)",
    )
    parser.add_argument(
        "--methods",
        default=None,
        help=f"comma-separated subset of {','.join(METHODS)} (default all; airl always runs)",
    )
    parser.add_argument(
        "--seeds",
        default=None,
        help="N for seeds 1..N, or a list like 1,4,7 (default: the profile's)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="parallel worker processes, one torch thread each (default: the CPU count)",
    )
    parser.add_argument(
        "--scheduler",
        default=None,
        help="address of a dask.distributed scheduler (e.g. tcp://host:8786) to run the grid "
        "on instead of local processes; workers need this package and a shared cache folder",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for results/ and paper/ (default: the repository root for paper, "
        "runs/ablation-smoke for smoke)",
    )
    parser.add_argument(
        "--no-figures", action="store_true", help="write the CSV, JSON and tables only"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    # `kill` stops the study like Ctrl-C: workers stopped, finished runs kept
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        return guarded(lambda: _run(args))
    except KeyboardInterrupt:
        print("interrupted: finished runs are cached; rerun to resume", file=sys.stderr)
        return 130


def _run(args: argparse.Namespace) -> int:
    from cbfirl.data import default_cache_dir

    if args.profile not in PROFILES:
        raise UsageError(f"unknown profile {args.profile!r}; valid: {', '.join(PROFILES)}")
    profile = PROFILES[args.profile]
    envs = _choose(args.envs, ENV_NAMES, "env")
    chosen = _choose(args.methods, METHODS, "method")
    methods = [m for m in METHODS if m == "airl" or m in chosen]  # the others start from AIRL
    seeds = parse_seeds(args.seeds) if args.seeds is not None else list(range(1, profile.seeds + 1))
    if args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    out = args.out if args.out is not None else ROOT / profile.out
    client = connect(args.scheduler) if args.scheduler else None  # before anything is written
    cache = default_cache_dir() / "ablation"
    nodes = build_grid(profile, envs, methods, seeds)
    t0 = time.perf_counter()
    try:
        if client is not None:
            executor = client.get_executor(pure=False)
        elif args.jobs > 1:
            executor = cf.ProcessPoolExecutor(
                max_workers=args.jobs, mp_context=multiprocessing.get_context("spawn")
            )
        else:
            executor = None
        try:
            results, ran = run_grid(nodes, cache, executor, progress=not args.quiet)
        except BaseException:
            _stop(executor, now=True)
            raise
        _stop(executor)
    finally:
        if client is not None:
            client.close()
    from studies import report

    report.write_outputs(
        out,
        profile=args.profile,
        settings=profile,
        nodes=nodes,
        results=results,
        cache=cache,
        study_seconds=time.perf_counter() - t0,
        ran=len(ran),
        methods=methods,
        figures=not args.no_figures,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
