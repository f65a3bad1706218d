r"""The machinery of every study: profiles, the grid of cached nodes, their execution.

A study is a small dependency graph of :class:`Node` objects, one per piece of work (an
env's data or barrier, one method on one seed), each cached under
``$CBFIRL_CACHE/ablation/ENV/NAME-sSEED-HASH`` with HASH covering the whole config the
node depends on. A node is done when its ``result.json`` exists and still holds: its
artefact (dataset, barrier, checkpoint) passes its seal (:func:`cbfirl.io.check_seal`)
and the content digests of its inputs are the ones it was built on, so a regenerated
dataset or barrier invalidates every run built on it, while an interrupted study resumes
where it stopped and a finished one only re-renders. :func:`run_grid` runs what is
missing, on local processes (one torch thread each) or a dask.distributed cluster; a lock
per node folder makes two studies on one cache build each node once.
The ablation grid::

    data(env) -> barrier(env) ---------------+--> cbfirl(env, seed) --> cbfirl+qp(env, seed)
         \--> airl(env, seed) ---------------+--> cbfirl-w0(env, seed), airl+qp(env, seed)
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path

import torch

from cbfirl.airl import AIRLConfig
from cbfirl.barrier import (
    BarrierConfig,
    barrier_of_env,
    dangerous_set,
    load_barrier,
    satisfaction,
    save_barrier,
)
from cbfirl.cbf_loss import CBFIRLConfig
from cbfirl.cli import (
    MAX_SEED,
    ConfigError,
    Parser,
    UsageError,
    add_config_arguments,
    check_choice,
    config_from_args,
    guarded,
    progress_bar,
    require,
    writable_cache,
    writable_folder,
)
from cbfirl.data import DataConfig, cache_path, load_or_generate
from cbfirl.envs import ENV_NAMES, make_env
from cbfirl.io import (
    CheckpointError,
    check_seal,
    default_cache_dir,
    digest,
    from_key_content,
    key_content,
    locked,
    notice,
    seal_problem,
    write_text_atomic,
)
from cbfirl.policies import policy_factory
from cbfirl.rollout import (
    BATCH_SIZE,
    Metrics,
    check_episodes,
    evaluate_episodes,
    evaluate_scenarios,
)
from cbfirl.train import PROFILES as TRAIN_PROFILES
from cbfirl.train import Run, train
from solvers.filters import FILTERS, filter_named
from solvers.predictive_filter import PredictiveConfig
from solvers.qp_filter import FilterConfig

METHODS = [
    "airl", "cbfirl-w0", "cbfirl", "qp-loop", "airl+qp", "cbfirl+qp", "airl+qp-loop",
    "airl+predictive",
]  # fmt: skip
LABELS = {
    "airl": "AIRL",
    "cbfirl-w0": "CBFIRL w=0",
    "cbfirl": "CBFIRL",
    "qp-loop": "QP-loop policy",
    "airl+qp": "AIRL+QP",
    "cbfirl+qp": "CBFIRL+QP",
    "airl+qp-loop": "AIRL+QP-loop",
    "airl+predictive": "AIRL+predictive",
}
"""How tables and figures name each method. ``qp-loop``: AIRL trained on with the filter
in the loop (:mod:`cbfirl.train`), evaluated alone; ``airl+qp-loop``: that policy behind
the filter it learned with; ``airl+predictive``: AIRL behind the predictive safety filter
(:mod:`solvers.predictive_filter`)."""
FILTERED = {
    "airl+qp": "airl", "cbfirl+qp": "cbfirl", "airl+qp-loop": "qp-loop",
    "airl+predictive": "airl",
}  # fmt: skip
"""The filtered methods, and the method whose run's policy each puts behind the filter."""
FILTER_OF_METHOD = {
    "airl+qp": "qp", "cbfirl+qp": "qp", "airl+qp-loop": "qp", "airl+predictive": "predictive",
}  # fmt: skip
"""Each filtered method's safety filter, by its name in :mod:`solvers.filters`; the
profile field and node key of its config are the filter's slot (``StudyProfile.filter``
for the QP filter, ``.predictive`` for the predictive one)."""
ROOT = Path(__file__).resolve().parents[1]
"""The repository root: the default output folder of the paper profile."""


@dataclass(frozen=True)
class StudyProfile:
    """Budgets and settings of one study profile."""

    train_profile: str = "paper"
    """Profile of ``cbfirl.train`` (AIRL, CBFIRL, barrier and data budgets)."""
    seeds: int = 10
    """Training seeds 1..seeds."""
    episodes: int = 100
    """Evaluation episodes per run, shared by every method."""
    eval_seed: int = 0
    """Seed of the evaluation episodes (training episodes never use it)."""
    filter: FilterConfig = field(default_factory=FilterConfig)
    """The QP filter of AIRL + QP (and of CBFIRL + QP, and in AIRL + QP-loop's loop)."""
    predictive: PredictiveConfig = field(default_factory=PredictiveConfig)
    """The predictive safety filter of AIRL + predictive."""
    bootstrap: int = 2000
    """Bootstrap resamples of the confidence-interval table."""
    out: str = "."
    """Default output folder (relative to the repository root)."""

    def __post_init__(self) -> None:
        if self.train_profile not in TRAIN_PROFILES:
            raise ConfigError(
                "train_profile",
                f"must be one of {', '.join(TRAIN_PROFILES)}, got {self.train_profile!r}",
            )
        require(self, positive=("seeds", "episodes", "bootstrap"), seeds=("eval_seed",))
        if self.seeds > MAX_SEEDS:
            raise ConfigError("seeds", f"must be at most {MAX_SEEDS}, got {self.seeds}")


MAX_SEEDS = 10_000
"""The most seeds one study takes (each is a full set of training runs)."""

SMOKE_PREDICTIVE = PredictiveConfig(horizon=5)
"""The smoke profiles' predictive filter: half the horizon, about half the time of a
state, where the weak smoke policies keep it planning on most states."""

PROFILES = {
    "paper": StudyProfile(),
    "smoke": StudyProfile(
        train_profile="smoke", seeds=1, episodes=20, predictive=SMOKE_PREDICTIVE,
        bootstrap=200, out="runs/ablation-smoke",
    ),  # fmt: skip
}

METRICS = tuple(f.name for f in fields(Metrics) if f.name != "episodes")
"""The metrics a run's ``result.json`` holds."""

COST = {
    "paper": {
        "data": 5, "barrier": 16, "airl": 110, "cbfirl": 85, "cbfirl-w0": 45, "qp-loop": 60,
        "airl+qp": 2, "cbfirl+qp": 2, "airl+qp-loop": 2, "airl+predictive": 20, "evaluation": 2,
    },
    "smoke": {
        "data": 4, "barrier": 3, "airl": 1.8, "cbfirl": 1.0, "cbfirl-w0": 1.0, "qp-loop": 1.6,
        "airl+qp": 0.6, "cbfirl+qp": 0.6, "airl+qp-loop": 0.7, "airl+predictive": 7,
        "evaluation": 0.3,
    },
}  # fmt: skip
"""Single-thread seconds of a node on racecar-8, by training profile and kind (medians of
cold runs on the 2-core machine): the weights of a study's progress, so that its ETA is
the known remaining work at the rate seen so far, not the first node's rate."""
ENV_COST = {"racecar-8": 1.0, "racecar-16": 1.0, "drone-32": 1.4}
"""A node's cost on each env against racecar-8's (AIRL's seconds, paper profile)."""


@dataclass(frozen=True, eq=False)
class Node:
    """One cached piece of work: data or barrier of an env, or one method on one seed.

    Two nodes are the same node when their kind, env, seed and key agree (a study may
    hold several nodes of one kind, env and seed: runs of other configs).
    """

    kind: str
    env: str
    seed: int = 0
    config: dict = field(default_factory=dict)
    deps: tuple[Node, ...] = ()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Node):
            return NotImplemented
        return (self.kind, self.env, self.seed, self.key) == (
            other.kind,
            other.env,
            other.seed,
            other.key,
        )

    def __hash__(self) -> int:
        return hash((self.kind, self.env, self.seed, self.key))

    @cached_property
    def key(self) -> str:
        """Hash of everything the node's result depends on (its deps by their keys)."""
        content = {
            "kind": self.kind,
            "env": self.env,
            "seed": self.seed,
            **self.config,
            "deps": [d.key for d in self.deps],
        }
        return digest(content, length=10)

    @property
    def cost(self) -> float:
        """The node's expected seconds on one core (:data:`COST`), for progress and ETAs."""
        costs = COST.get(self.config.get("train_profile"), COST["paper"])
        return costs.get(self.kind, 1.0) * ENV_COST.get(self.env, 1.0)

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

    def artefact(self, cache: Path) -> Path | None:
        """The sealed file the node makes and its dependants use (None: only its result)."""
        if self.kind == "data":
            budgets = TRAIN_PROFILES[self.config["train_profile"]]
            return cache_path(DataConfig(env=self.env, episodes=budgets.data_episodes))
        if self.kind == "barrier":
            return self.folder(cache) / "barrier.pt"
        if self.kind in FILTERED or self.kind == "evaluation":
            return None
        return self.folder(cache) / "checkpoint.pt"


def study_cache() -> Path:
    """Where the nodes of every study are cached: ``$CBFIRL_CACHE/ablation``."""
    return default_cache_dir() / "ablation"


def build_grid(
    profile: StudyProfile, envs: list[str], methods: list[str], seeds: list[int]
) -> list[Node]:
    """The nodes of the study; AIRL runs first (the longest), then what needs them.

    ``methods`` is completed by :func:`with_prerequisites`.
    """
    methods = with_prerequisites(methods)
    train = TRAIN_PROFILES[profile.train_profile]
    evaluation = run_evaluation(profile)
    roots, airls, after = [], [], []
    for env in envs:
        data = data_node(profile, env)
        barrier = barrier_node(data, train.barrier)
        roots += [data, barrier]
        for seed in seeds:
            airl = airl_node(evaluation, train.airl, data, seed)
            airls.append(airl)
            runs = {"airl": airl}
            stages = {"cbfirl-w0": replace(train.cbfirl, weight=0.0), "cbfirl": train.cbfirl}
            for kind, stage in stages.items():
                if kind in methods:
                    runs[kind] = stage_node(evaluation, stage, airl, barrier)
                    after.append(runs[kind])
            if "qp-loop" in methods:
                runs["qp-loop"] = loop_node(train, evaluation, profile.filter, airl, barrier)
                after.append(runs["qp-loop"])
            for kind, policy in FILTERED.items():
                if kind in methods:
                    config = filter_of(kind, profile)
                    after.append(filtered_node(kind, evaluation, config, runs[policy], barrier))
    return roots + airls + after


def run_evaluation(profile: StudyProfile, eval_seed: int | None = None) -> dict:
    """The start of a training run's node config: its training profile and final evaluation.

    The evaluation's episodes are the profile's, its seed ``eval_seed`` (default: the
    profile's).
    """
    seed = profile.eval_seed if eval_seed is None else eval_seed
    return {"train_profile": profile.train_profile, "episodes": profile.episodes, "eval_seed": seed}


def data_node(profile: StudyProfile, env: str) -> Node:
    """An env's demonstrations and state sets, on ``profile``'s training budgets."""
    episodes = TRAIN_PROFILES[profile.train_profile].data_episodes
    return Node("data", env, config={"train_profile": profile.train_profile,
                                     "data_episodes": episodes})  # fmt: skip


def barrier_node(data: Node, config: BarrierConfig) -> Node:
    """The barrier of ``config`` trained on ``data``'s state sets."""
    cfg = {"train_profile": data.config["train_profile"], "barrier": key_content(config)}
    return Node("barrier", data.env, config=cfg, deps=(data,))


def airl_node(evaluation: dict, airl: AIRLConfig, data: Node, seed: int) -> Node:
    """AIRL of ``airl`` on ``data``'s demonstrations, seed ``seed``.

    Evaluated as ``evaluation`` says (``train_profile``, ``episodes``, ``eval_seed``).
    """
    cfg = {**evaluation, "airl": key_content(airl)}
    return Node("airl", data.env, seed, config=cfg, deps=(data,))


def stage_node(
    evaluation: dict,
    stage: CBFIRLConfig,
    airl: Node,
    barrier: Node,
    *,
    seed: int | None = None,
    extra: dict | None = None,
) -> Node:
    """The CBFIRL stage ``stage`` on an AIRL run, evaluated as ``evaluation`` says.

    Its kind is the ablation's name for it, ``cbfirl-w0`` at w = 0 and ``cbfirl`` else, so
    that every study reuses the ablation's runs. ``seed``: the stage's own (default: its
    AIRL run's; the paper's design fine-tunes one AIRL run on several seeds); ``extra``
    joins its config (a barrier other than the profile's).
    """
    kind = "cbfirl-w0" if stage.weight == 0 else "cbfirl"
    cfg = {**evaluation, "cbfirl": key_content(stage), **(extra or {})}
    seed = airl.seed if seed is None else seed
    return Node(kind, airl.env, seed, config=cfg, deps=(airl, barrier))


def _filter_slot(kind: str) -> tuple[str, type]:
    """A filtered method's filter: its name and its config's type.

    The name is both the :class:`StudyProfile` field and the node config's key that hold it.
    """
    spec = FILTERS[FILTER_OF_METHOD[kind]]
    return spec.slot, spec.config


def filter_of(kind: str, profile: StudyProfile):
    """The filter config of a filtered method in ``profile``.

    A filter the profile has no field for (a researcher's own) runs on its config's
    defaults.
    """
    slot, config = _filter_slot(kind)
    return getattr(profile, slot) if hasattr(profile, slot) else config()


@dataclass(frozen=True)
class FilteredMethod:
    """A filtered method of the studies: a method's run, its policy behind a safety filter."""

    name: str
    """How the studies name it (``--methods``, the results' rows): ``POLICY+FILTER``."""
    label: str
    """How tables and figures name it."""
    policy: str
    """The method whose run's policy it filters (``airl``, ``cbfirl``, ``qp-loop``)."""
    filter: str
    """The safety filter, by its name in :mod:`solvers.filters`."""
    cost: dict[str, float] = field(default_factory=lambda: {"paper": 20.0, "smoke": 7.0})
    """Its evaluation's seconds on one core, by training profile (progress and ETAs;
    default: the predictive filter's)."""


def register_filtered_method(method: FilteredMethod) -> None:
    """Add a filtered method to the studies, in one place.

    The ablation's grid then has it (``--methods``), the tables label it, its nodes put
    its policy behind its filter, and the progress weighs it. Its filter's config is the
    study profile's field of the filter's slot, or the config's defaults where the profile
    has none.
    """
    filter_named(method.filter)  # a UsageError unless registered
    if method.policy not in ("airl", "cbfirl", "qp-loop"):
        raise ValueError(f"{method.name}: no run of method {method.policy!r} to filter")
    if method.name not in METHODS:
        METHODS.append(method.name)
    LABELS[method.name] = method.label
    FILTERED[method.name] = method.policy
    FILTER_OF_METHOD[method.name] = method.filter
    for profile, seconds in method.cost.items():
        COST.setdefault(profile, {})[method.name] = seconds


def filtered_node(
    kind: str, evaluation: dict, config: FilterConfig | PredictiveConfig, run: Node, barrier: Node
) -> Node:
    """Method ``kind``: ``run``'s policy behind the filter of ``config`` (QP or predictive).

    An evaluation (seconds) is redone when the metrics it reports change.
    """
    cfg = {**evaluation, _filter_slot(kind)[0]: key_content(config), "metrics": METRICS}
    return Node(kind, run.env, run.seed, config=cfg, deps=(run, barrier))


def evaluation_node(run: Node, profile: StudyProfile, *, protocol: str, eval_seed: int) -> Node:
    """``run``'s policy evaluated by ``protocol``, ``ours`` or ``paper``.

    On ``profile``'s number of episodes, of evaluation seed ``eval_seed``.
    """
    cfg = {
        "train_profile": profile.train_profile, "protocol": protocol,
        "episodes": profile.episodes, "eval_seed": eval_seed,
    }  # fmt: skip
    return Node("evaluation", run.env, run.seed, config=cfg, deps=(run,))


def loop_node(train, evaluation: dict, loop: FilterConfig, airl: Node, barrier: Node) -> Node:
    """The ``qp-loop`` run on ``airl``: the CBFIRL stage at w = 0, the filter ``loop`` in the loop.

    Its stage config is the CBFIRL control's, so the two differ by the filter alone.
    """
    stage = key_content(replace(train.cbfirl, weight=0.0))
    cfg = {**evaluation, "cbfirl": stage, "filter": key_content(loop)}
    return Node("qp-loop", airl.env, airl.seed, config=cfg, deps=(airl, barrier))


def with_prerequisites(methods: list[str]) -> list[str]:
    """``methods`` with the runs they start from (AIRL always, a filtered method's run)."""
    needed = {"airl", *methods, *(FILTERED[m] for m in methods if m in FILTERED)}
    return [m for m in METHODS if m in needed]


REUSED = "_reused"
"""Marks a result :func:`execute` found finished by another process (never written)."""


def inputs_of(node: Node, results: dict[Node, dict]) -> dict[str, str]:
    """The content digests of the node's inputs, by kind, from its deps' results."""
    return {d.kind: results[d]["digest"] for d in node.deps}


def execute(node: Node, cache: Path, inputs: dict[str, str]) -> dict:
    """Run one node in this process (one torch thread) and write its ``result.json``.

    ``inputs`` are the digests of its deps' artefacts (:func:`inputs_of`). Under the
    node's lock: a result another process finished meanwhile is returned as it is; a
    folder left by other inputs, or holding a stale result or a corrupted file, is
    emptied first, so only a clean interrupted run is resumed.
    """
    folder = node.folder(cache)
    folder.mkdir(parents=True, exist_ok=True)
    with locked(folder / ".lock"):
        if (result := load_result(node, cache, inputs)) is not None:
            return {**result, REUSED: True}  # another study finished it while we waited
        _clear_unless_resumable(folder, inputs)
        write_text_atomic(folder / "inputs.json", json.dumps(inputs, indent=1) + "\n")
        record = {"kind": node.kind, "env": node.env, "seed": node.seed, "config": node.config}
        write_text_atomic(folder / "node.json", json.dumps(record, indent=1) + "\n")
        result = _compute(node, cache)
        result["inputs"] = inputs
        artefact = node.artefact(cache)
        result["digest"] = check_seal(artefact) if artefact is not None else None
        write_text_atomic(folder / "result.json", json.dumps(result, indent=1) + "\n")
    return result


def _clear_unless_resumable(folder: Path, inputs: dict[str, str]) -> None:
    """Empty ``folder`` unless it is an interrupted run on these inputs with sound files."""
    files = [p for p in folder.iterdir() if p.name != ".lock"]
    try:
        same_inputs = json.loads((folder / "inputs.json").read_text()) == inputs
    except (OSError, ValueError):
        same_inputs = False
    sound = all(seal_problem(p) is None for p in files if p.suffix == ".pt")
    if files and not (same_inputs and sound and not (folder / "result.json").exists()):
        notice(f"cache: {folder} was left by other inputs or holds a damaged file; redoing it")
        for p in files:
            shutil.rmtree(p) if p.is_dir() else p.unlink()


def _compute(node: Node, cache: Path) -> dict:
    """The node's work, on one torch thread; returns its result (without inputs, digest)."""
    torch.set_num_threads(1)
    folder = node.folder(cache)
    t0 = time.perf_counter()
    profile = node.config["train_profile"]
    budgets = TRAIN_PROFILES[profile]
    deps = node.dep_folders(cache)
    if node.kind == "data":
        data = load_or_generate(DataConfig(env=node.env, episodes=budgets.data_episodes))
        result = {"demonstration_steps": int(data.obs.shape[0])}
    elif node.kind == "barrier":
        data = load_or_generate(DataConfig(env=node.env, episodes=budgets.data_episodes))
        config = from_key_content(BarrierConfig, node.config["barrier"])
        barrier = barrier_of_env(node.env, data, config=config)
        heldout = {"heldout": satisfaction(barrier, data.safe_heldout, data.dangerous_heldout)}
        if config.dangerous_set == "contact":  # and on the held-out set of its own kind
            contact, _ = dangerous_set(node.env, data, config, heldout=True)
            heldout["heldout_contact"] = satisfaction(barrier, data.safe_heldout, contact)
        save_barrier(barrier, folder / "barrier.pt", env=node.env, extra=heldout)
        result = heldout
    elif node.kind in ("airl", "cbfirl", "cbfirl-w0", "qp-loop"):
        stage = node.config.get("cbfirl")
        if "barrier" in node.config:  # a run on a barrier other than the profile's
            barrier = from_key_content(BarrierConfig, node.config["barrier"])
            budgets = replace(budgets, barrier=barrier)
        if node.kind == "qp-loop":
            budgets = replace(budgets, filter=from_key_content(FilterConfig, node.config["filter"]))
        run = Run(
            method={"airl": "airl", "qp-loop": "qp-loop"}.get(node.kind, "cbfirl"),
            env=node.env,
            seed=node.seed,
            out=folder,
            profile=profile,
            config=replace(budgets, cbfirl=from_key_content(CBFIRLConfig, stage))
            if stage
            else budgets,
            airl_run=deps.get("airl"),
            barrier_path=deps["barrier"] / "barrier.pt" if "barrier" in deps else None,
            eval_episodes=node.config["episodes"],
            eval_seed=node.config["eval_seed"],
        )
        r = train(run, resume=True)
        result = {k: r[k] for k in (*METRICS, "train_seconds", "per_episode")}
    elif node.kind == "evaluation":
        (run,) = deps.values()  # the run it evaluates
        result = _evaluate_protocol(node, run, budgets.data_episodes)
    else:
        result = _evaluate_filtered(node, deps)
    result["seconds"] = time.perf_counter() - t0
    return result


def _evaluate_protocol(node: Node, run: Path, data_episodes: int) -> dict:
    """A run's policy evaluated by a protocol, ``ours`` or ``paper``.

    Ours: fresh episodes, mean actions; the paper's: the training demonstrations'
    scenarios, sampled actions (:func:`cbfirl.rollout.evaluate_scenarios`).
    """
    config = node.config
    if config["protocol"] == "paper":
        scenarios = load_or_generate(DataConfig(env=node.env, episodes=data_episodes)).scenarios
        make = policy_factory(str(run), stochastic=True)
        m, outcomes = evaluate_scenarios(
            node.env, make, scenarios, episodes=config["episodes"], seed=config["eval_seed"]
        )
    else:
        make = policy_factory(str(run))
        m, outcomes = evaluate_episodes(
            node.env, make, episodes=config["episodes"], seed=config["eval_seed"]
        )
    return {
        **{k: asdict(m)[k] for k in METRICS},
        "paper_collisions_per_episode": outcomes.paper_contacts.float().mean().item(),
        "per_episode": outcomes.per_episode(),
    }


def _evaluate_filtered(node: Node, deps: dict[str, Path]) -> dict:
    """A filtered method: its run's policy's inputs filtered on the env's barrier."""
    barrier, _ = load_barrier(deps["barrier"] / "barrier.pt", env=node.env)
    run = deps[FILTERED[node.kind]]
    name, config_type = _filter_slot(node.kind)
    config = from_key_content(config_type, node.config[name])
    make = policy_factory(str(run), barrier=barrier, filter_config=config)
    m, outcomes = evaluate_episodes(
        node.env, make, episodes=node.config["episodes"], seed=node.config["eval_seed"]
    )
    return {**{k: asdict(m)[k] for k in METRICS}, "per_episode": outcomes.per_episode()}


def load_result(node: Node, cache: Path, inputs: dict[str, str] | None = None) -> dict | None:
    """The node's cached result, or None when it has not finished or no longer holds.

    It holds while its artefact passes its seal with the digest the result recorded and,
    with ``inputs`` given, while it was built on those inputs.
    """
    try:
        result = json.loads((node.folder(cache) / "result.json").read_text())
    except (OSError, ValueError):
        return None
    if inputs is not None and result.get("inputs") != inputs:
        return None
    artefact = node.artefact(cache)
    if artefact is not None:
        try:
            sealed = check_seal(artefact)  # hashes the file once
        except CheckpointError as e:
            if artefact.exists():
                notice(f"cache: {e}; {node.name} will be redone")
            return None
        if sealed != result.get("digest"):
            return None
    return result


def run_grid(
    nodes: list[Node],
    cache: Path,
    executor: cf.Executor | None,
    *,
    progress: bool = True,
    desc: str = "ablation",
) -> tuple[dict[Node, dict], list[Node]]:
    """Every node's result: cached ones read, the rest run as their deps finish.

    Returns the results and the nodes that ran now. With ``executor`` None the nodes
    run one after the other in this process.
    """
    results: dict[Node, dict] = {}
    for n in nodes:  # deps come first, so each is checked against its inputs as they are
        if all(d in results for d in n.deps):
            if (r := load_result(n, cache, inputs_of(n, results))) is not None:
                results[n] = r
    todo = [n for n in nodes if n not in results]
    ran: list[Node] = []
    bar = progress_bar(
        total=sum(n.cost for n in nodes),
        initial=sum(n.cost for n in results),
        smoothing=0,  # the mean rate of the work done so far: one slow node moves it little
        enabled=progress,
        desc=desc,
        bar_format="{l_bar}{bar}| {postfix} [{elapsed}<{remaining}]",
        postfix=f"{len(results)}/{len(nodes)} runs",
    )

    def finished(node: Node, result: dict) -> None:
        if not result.pop(REUSED, False):
            ran.append(node)
        results[node] = result
        bar.set_postfix_str(f"{len(results)}/{len(nodes)} runs, last: {node.name}", refresh=False)
        bar.update(node.cost)

    running: dict[cf.Future, Node] = {}
    try:
        while todo or running:
            for n in [n for n in todo if all(d in results for d in n.deps)]:
                todo.remove(n)
                inputs = inputs_of(n, results)
                if executor is None:
                    finished(n, execute(n, cache, inputs))
                else:
                    running[executor.submit(execute, n, cache, inputs)] = n
            if running:
                done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
                for f in done:
                    finished(running.pop(f), f.result())
    finally:
        for f in running:
            f.cancel()
        bar.close()
    return results, ran


def run_study(
    nodes: list[Node],
    cache: Path,
    *,
    jobs: int,
    client=None,
    progress: bool = True,
    desc: str = "ablation",
) -> tuple[dict[Node, dict], list[Node]]:
    """:func:`run_grid` on ``jobs`` local processes or a dask ``client``'s workers.

    The workers are stopped however the study ends, and the client closed.
    """
    try:
        if client is not None:
            executor = client.get_executor(pure=False)
        elif jobs > 1:
            context = multiprocessing.get_context("spawn")
            executor = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=context)
        else:
            executor = None
        try:
            results, ran = run_grid(nodes, cache, executor, progress=progress, desc=desc)
        except BaseException:
            stop(executor, now=True)
            raise
        stop(executor)
    finally:
        if client is not None:
            client.close()
    return results, ran


def interruptible(body) -> int:
    """Run a study's command body: ``kill`` stops it as Ctrl-C does, in one line, exit 130."""
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        return guarded(body)
    except KeyboardInterrupt:
        print("interrupted: finished runs are cached; rerun to resume", file=sys.stderr)
        return 130
    finally:  # the caller's handler back (a test process runs many commands)
        signal.signal(signal.SIGTERM, previous)


def parse_seeds(text: str) -> list[int]:
    """``--seeds``: a count N (seeds 1..N) or a comma-separated list of seeds."""
    try:
        count = None if "," in text else int(text)
        if count is not None and count > MAX_SEEDS:  # before building a list of them
            raise UsageError(f"--seeds takes at most {MAX_SEEDS} seeds, got {text!r}")
        seeds = [int(s) for s in text.split(",")] if count is None else list(range(1, count + 1))
    except ValueError:
        raise UsageError(f"--seeds must be a count or a list like 1,2,3, got {text!r}") from None
    if not seeds or any(s < 1 for s in seeds) or len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds must be a positive count or distinct seeds >= 1, got {text!r}")
    if len(seeds) > MAX_SEEDS or max(seeds) > MAX_SEED:
        raise UsageError(
            f"--seeds takes at most {MAX_SEEDS} seeds, each at most 2^32 - 1, got {text!r}"
        )
    return seeds


def choose(text: str | None, valid: tuple[str, ...], what: str) -> list[str]:
    """``--envs``/``--methods``: a comma-separated subset of ``valid``, in its order."""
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


def stop(executor: cf.Executor | None, *, now: bool = False) -> None:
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
    if getattr(previous, "ignores_cancelled_futures", False):
        return  # installed by an earlier stop: one hook, not a chain of them

    def hook(args: threading.ExceptHookArgs) -> None:
        if not issubclass(args.exc_type, cf.InvalidStateError):
            previous(args)

    hook.ignores_cancelled_futures = True
    threading.excepthook = hook


def add_study_arguments(parser: Parser) -> None:
    """The flags that pick a study's grid: profile, its settings, envs and seeds."""
    parser.add_argument(
        "--profile",
        default="paper",
        help="paper (default: full budgets, 10 seeds, about 65 minutes on 2 cores) or smoke "
        "(1 seed, tiny budgets, 70-90 s on one core); the settings below start from its values",
    )
    parser.add_argument(
        "--envs",
        default=None,
        help=f"comma-separated subset of {','.join(ENV_NAMES)} (default all)",
    )
    parser.add_argument(
        "--seeds",
        default=None,
        help="N for seeds 1..N, or a list like 1,4,7 (default: the profile's)",
    )
    add_config_arguments(parser, StudyProfile, defaults=PROFILES["paper"], exclude=("seeds", "out"))


def add_own_profile_arguments(
    parser: Parser, profiles: dict[str, StudyProfile], envs: dict[str, tuple[str, ...]]
) -> None:
    """The flags of a study with profiles of its own (``studies.fidelity``, ``.frontier``)."""
    parser.add_argument(
        "--profile", default="paper",
        help=f"paper (default, {profiles['paper'].seeds} seeds) or smoke "
        f"({profiles['smoke'].seeds} seed, tiny budgets)",
    )  # fmt: skip
    parser.add_argument(
        "--envs", default=None,
        help=f"comma-separated subset of {','.join(ENV_NAMES)} (default: "
        f"{','.join(envs['paper'])} for paper, {','.join(envs['smoke'])} for smoke)",
    )  # fmt: skip
    parser.add_argument(
        "--seeds", default=None, help="N for seeds 1..N, or a list (default: the profile's)"
    )
    add_run_arguments(parser, profiles["smoke"].out)


def own_study_main(argv, *, prog: str, description: str, profiles, envs, run) -> int:
    """The command line of a study with profiles of its own: its flags, then ``run(args)``.

    A kill stops it as Ctrl-C does (:func:`interruptible`).
    """
    parser = Parser(prog=prog, description=description)
    add_own_profile_arguments(parser, profiles, envs)
    args = parser.parse_args(argv)
    return interruptible(lambda: run(args))


def every_node(profiles: dict[str, StudyProfile], build_nodes, profile: str) -> list:
    """Every node of a study on profile ``profile``: each env and seed of it."""
    settings = profiles[profile]
    return build_nodes(settings, list(ENV_NAMES), list(range(1, settings.seeds + 1)))[0]


def add_run_arguments(parser: Parser, smoke_out: str) -> None:
    """The flags of how a study runs and where it writes: --jobs, --scheduler, --out, --quiet."""
    parser.add_argument(
        "--jobs", type=int, default=multiprocessing.cpu_count(),
        help="parallel worker processes, one torch thread each (default: the CPU count)",
    )  # fmt: skip
    parser.add_argument(
        "--scheduler", default=None,
        help="address of a dask.distributed scheduler (e.g. tcp://host:8786) to run the nodes "
        "on instead of local processes; workers need this package and a shared cache folder",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=None,
        help=f"folder for results/ and paper/ (default: the repository root for paper, "
        f"{smoke_out} for smoke)",
    )  # fmt: skip
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")


def run_target(args, profile: StudyProfile) -> tuple[Path, object]:
    """The output folder and dask client (or None) of :func:`add_run_arguments`' flags.

    Checked before any work: ``--jobs``, the scheduler reached, the outputs and the cache
    probed writable.
    """
    if args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    out = args.out if args.out is not None else ROOT / profile.out
    client = connect(args.scheduler) if args.scheduler else None  # before anything is written
    writable_folder(out, "--out")
    writable_cache()
    return out, client


@dataclass(frozen=True)
class StudyRun:
    """A study with profiles of its own, run: what its flags chose and what came back."""

    profile: StudyProfile
    envs: list[str]
    seeds: list[int]
    out: Path
    nodes: list
    rows: list
    results: dict
    ran: list
    seconds: float

    def summary(self) -> str:
        """The command's last line: how many nodes, how many run now, where the outputs went."""
        return (
            f"{len(self.nodes)} nodes ({len(self.ran)} run now) -> {self.out / 'results'}, "
            f"{self.out / 'paper'}"
        )


def run_own_study(args, profiles, envs, build_nodes, desc: str) -> StudyRun:
    """Run a study with profiles of its own, from :func:`add_own_profile_arguments`' flags.

    The flags are checked before any work; ``build_nodes(profile, envs, seeds)`` gives the
    nodes and rows, which run cached and resumable.
    """
    check_choice(args.profile, tuple(profiles), "profile")
    profile = profiles[args.profile]
    chosen = choose(args.envs, ENV_NAMES, "env") if args.envs else list(envs[args.profile])
    seeds = parse_seeds(args.seeds) if args.seeds else list(range(1, profile.seeds + 1))
    out, client = run_target(args, profile)
    nodes, rows = build_nodes(profile, chosen, seeds)
    t0 = time.perf_counter()
    results, ran = run_study(
        nodes, study_cache(), jobs=args.jobs, client=client, progress=not args.quiet, desc=desc
    )
    seconds = time.perf_counter() - t0
    return StudyRun(profile, chosen, seeds, out, nodes, rows, results, ran, seconds)


def study_from_args(args) -> tuple[StudyProfile, list[str], list[int]]:
    """The study profile, envs and seeds that :func:`add_study_arguments`'s flags chose."""
    check_choice(args.profile, tuple(PROFILES), "profile")
    profile = config_from_args(args, StudyProfile, PROFILES[args.profile])
    envs = choose(args.envs, ENV_NAMES, "env")
    seeds = parse_seeds(args.seeds) if args.seeds is not None else list(range(1, profile.seeds + 1))
    for env in envs:
        check_episodes(env, profile.episodes)
        batch, system = min(profile.episodes, BATCH_SIZE), make_env(env).system
        for spec in FILTERS.values():  # the profile's filters that can check themselves
            config = getattr(profile, spec.slot, None)
            if hasattr(config, "check_for"):
                config.check_for(system, batch, prefix=f"{spec.slot}.")
    return profile, envs, seeds
