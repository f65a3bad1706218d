r"""Study nodes: one cached piece of work each, a typed spec and its dependencies.

A node is what to do (its *spec*: the demonstrations of an env, a barrier, a training
run, a filtered evaluation, a protocol evaluation), on which env and seed, from which
nodes. The spec knows its artefact, its computation from its dependencies' folders and
its cache key's content; the node's key is the digest of that content with the env, the
seed and the dependencies' keys, so that a node of the same work is found in the cache
by every study that builds it::

    data(env) -> barrier(env) ---------------+--> cbfirl(env, seed) --> cbfirl+qp(env, seed)
         \--> airl(env, seed) ---------------+--> cbfirl-w0(env, seed), airl+qp(env, seed)

Nodes are built by the functions at the end (:func:`data_node`, ...), never by hand, and
run by :mod:`studies.runner`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, fields, replace
from functools import cached_property
from pathlib import Path
from typing import ClassVar, Literal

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
from cbfirl.data import DataConfig, cache_path, load_or_generate
from cbfirl.envs import env_key
from cbfirl.io import digest
from cbfirl.policies import policy_factory
from cbfirl.rollout import Metrics, evaluate_episodes, evaluate_scenarios
from cbfirl.stages import TrainingStage
from cbfirl.train import PROFILES as TRAIN_PROFILES
from cbfirl.train import Run, train
from solvers.filters import FILTERS
from studies.keys import GENERATOR_REVISIONS, key_content
from studies.profiles import StudyProfile, reported_episodes

METRICS = tuple(f.name for f in fields(Metrics) if f.name != "episodes")
"""The metrics a run's ``result.json`` holds."""

COST = {
    "paper": {"data": 5, "barrier": 16, "evaluation": 2},
    "smoke": {"data": 4, "barrier": 3, "evaluation": 0.3},
}
"""Single-thread seconds of a node on racecar-8, by training profile and kind (medians of
cold runs on the 2-core machine): the weights of a study's progress, so that its ETA is
the known remaining work at the rate seen so far, not the first node's rate. Each method
adds its own when it is registered (:func:`studies.methods.register_method`)."""
ENV_COST = {"racecar-8": 1.0, "racecar-16": 1.0, "drone-32": 1.4, "quadrotor-16": 1.5}
"""A node's cost on each env against racecar-8's (AIRL's seconds, paper profile)."""


@dataclass(frozen=True)
class Evaluation:
    """How a run is evaluated: on the training profile's env budgets, which episodes."""

    train_profile: str
    """The :mod:`cbfirl.train` profile of the runs (their budgets)."""
    episodes: int
    """Evaluation episodes."""
    eval_seed: int
    """Seed of the evaluation episodes."""


@dataclass(frozen=True)
class DataSpec:
    """An env's demonstrations and state sets (:mod:`cbfirl.data`)."""

    kind: ClassVar[str] = "data"
    train_profile: str
    """The :mod:`cbfirl.train` profile whose data budget it is."""
    data_episodes: int
    """Expert episodes of the demonstrations."""

    def content(self) -> dict:
        """The key content: the training profile and the episodes."""
        return {"train_profile": self.train_profile, "data_episodes": self.data_episodes}

    def artefact(self, node: Node, folder: Path) -> Path:
        """The dataset in the data cache (shared with ``cbfirl.data``)."""
        return cache_path(DataConfig(env=node.env, episodes=self.data_episodes))

    def compute(self, node: Node, folder: Path, deps: dict[str, Path]) -> dict:
        """Generate the dataset (or find it cached)."""
        data = load_or_generate(DataConfig(env=node.env, episodes=self.data_episodes))
        return {"demonstration_steps": int(data.obs.shape[0])}


@dataclass(frozen=True)
class BarrierSpec:
    """A barrier trained on its data node's state sets, with its held-out R1 and R2'."""

    kind: ClassVar[str] = "barrier"
    train_profile: str
    """The :mod:`cbfirl.train` profile of its data node."""
    barrier: BarrierConfig
    """How the barrier is trained."""

    def content(self) -> dict:
        """The key content: the training profile and the barrier config."""
        return {"train_profile": self.train_profile, "barrier": key_content(self.barrier)}

    def artefact(self, node: Node, folder: Path) -> Path:
        """The sealed barrier."""
        return folder / "barrier.pt"

    def compute(self, node: Node, folder: Path, deps: dict[str, Path]) -> dict:
        """Train the barrier and measure it on held-out states."""
        episodes = TRAIN_PROFILES[self.train_profile].data_episodes
        data = load_or_generate(DataConfig(env=node.env, episodes=episodes))
        barrier = barrier_of_env(node.env, data, config=self.barrier)
        heldout = {"heldout": satisfaction(barrier, data.safe_heldout, data.dangerous_heldout)}
        if self.barrier.dangerous_set == "contact":  # and on the held-out set of its own kind
            contact, _ = dangerous_set(node.env, data, self.barrier, heldout=True)
            heldout["heldout_contact"] = satisfaction(barrier, data.safe_heldout, contact)
        save_barrier(barrier, folder / "barrier.pt", env=node.env, extra=heldout)
        return heldout


@dataclass(frozen=True)
class TrainingSpec:
    """A training run of :mod:`cbfirl.train`, evaluated at its end.

    ``airl`` from the data node; a stage of :mod:`cbfirl.stages` (``cbfirl``, ``qp-loop``,
    ...) from an AIRL node and a barrier node.
    """

    method: str
    """``airl`` or the stage's name (``cbfirl.train --method``)."""
    evaluation: Evaluation
    airl: AIRLConfig | None = None
    """AIRL's config (``airl`` runs)."""
    cbfirl: CBFIRLConfig | None = None
    """The stage's config (``cbfirl`` and ``qp-loop`` runs)."""
    barrier: BarrierConfig | None = None
    """The barrier node's config where it is not the profile's (its key names it)."""
    filter: object = None
    """The QP filter of a stage that trains with one (``qp-loop`` runs)."""
    name: str | None = None
    """The name of the method of the studies it is a run of, where that is not the stage's
    (``cbfirl-w0``, a researcher's own method)."""

    @property
    def kind(self) -> str:
        """The method of the studies it is a run of: its name, else ``method``."""
        return self.method if self.name is None else self.name

    @property
    def train_profile(self) -> str:
        """The training profile of the run."""
        return self.evaluation.train_profile

    def content(self) -> dict:
        """The key content: the evaluation and the configs the run was given."""
        content = asdict(self.evaluation)
        if self.airl is not None:
            content["airl"] = key_content(self.airl)
        if self.cbfirl is not None:
            content["cbfirl"] = key_content(self.cbfirl)
        if self.barrier is not None:
            content["barrier"] = key_content(self.barrier)
        if self.filter is not None:
            content["filter"] = key_content(self.filter)
        if (revision := GENERATOR_REVISIONS.get(self.generator())) is not None:
            content["generator_revision"] = revision
        return content

    def generator(self) -> str:
        """The generator of the run's policy updates (the stage's, for a stage)."""
        airl = self.airl or TRAIN_PROFILES[self.train_profile].airl
        return (self.cbfirl.stage_airl(airl) if self.method != "airl" else airl).generator

    def artefact(self, node: Node, folder: Path) -> Path:
        """The run's sealed checkpoint."""
        return folder / "checkpoint.pt"

    def compute(self, node: Node, folder: Path, deps: dict[str, Path]) -> dict:
        """Train the run (resuming an interrupted one) and evaluate it."""
        config = TRAIN_PROFILES[self.train_profile]
        overrides = {"airl": self.airl, "cbfirl": self.cbfirl, "barrier": self.barrier,
                     "filter": self.filter}  # fmt: skip
        config = replace(config, **{k: v for k, v in overrides.items() if v is not None})
        run = Run(
            method=self.method,
            env=node.env,
            seed=node.seed,
            out=folder,
            profile=self.train_profile,
            config=config,
            airl_run=deps.get("airl"),
            barrier_path=deps["barrier"] / "barrier.pt" if "barrier" in deps else None,
            eval_episodes=self.evaluation.episodes,
            eval_seed=self.evaluation.eval_seed,
        )
        r = train(run, resume=True)
        return {k: r[k] for k in (*METRICS, "train_seconds", "per_episode")}


@dataclass(frozen=True)
class FilteredSpec:
    """A method of the studies: a run's policy behind a safety filter, evaluated.

    An evaluation (seconds) is redone when the metrics it reports change.
    """

    method: str
    """The method's name (``airl+qp``, ...): the node's kind."""
    policy: str
    """The kind of the dependency whose policy is filtered (``airl``, ``cbfirl``, ...)."""
    filter: str
    """The safety filter, by its name in :mod:`solvers.filters`."""
    config: object
    """The filter's config."""
    evaluation: Evaluation

    @property
    def kind(self) -> str:
        """The method's name."""
        return self.method

    @property
    def train_profile(self) -> str:
        """The training profile of the filtered run."""
        return self.evaluation.train_profile

    def content(self) -> dict:
        """The key content: the evaluation, the filter's config, the metrics."""
        slot = FILTERS[self.filter].slot
        return {**asdict(self.evaluation), slot: key_content(self.config), "metrics": METRICS}

    def artefact(self, node: Node, folder: Path) -> None:
        """None: an evaluation leaves only its result."""
        return None

    def compute(self, node: Node, folder: Path, deps: dict[str, Path]) -> dict:
        """Evaluate the policy behind the filter."""
        barrier, _ = load_barrier(deps["barrier"] / "barrier.pt", env=node.env)
        make = policy_factory(str(deps[self.policy]), barrier=barrier, filter_config=self.config)
        m, outcomes = evaluate_episodes(
            node.env, make, episodes=self.evaluation.episodes, seed=self.evaluation.eval_seed
        )
        return {**{k: asdict(m)[k] for k in METRICS}, "per_episode": outcomes.per_episode()}


@dataclass(frozen=True)
class EvaluationSpec:
    """A run's policy evaluated again, by a protocol, on other episodes.

    ``ours``: fresh episodes, mean actions. ``paper``: the training demonstrations'
    scenarios, sampled actions (:func:`cbfirl.rollout.evaluate_scenarios`).
    """

    kind: ClassVar[str] = "evaluation"
    protocol: Literal["ours", "paper"]
    """How the episodes are drawn and the actions taken (the class docstring)."""
    evaluation: Evaluation
    """Which episodes."""

    @property
    def train_profile(self) -> str:
        """The training profile of the evaluated run."""
        return self.evaluation.train_profile

    def content(self) -> dict:
        """The key content: the protocol and the episodes.

        The paper's protocol also marks that its result holds that protocol's count per
        episode, so that a result cached before it had one is computed again.
        """
        e = self.evaluation
        content = {"train_profile": e.train_profile, "protocol": self.protocol,
                   "episodes": e.episodes, "eval_seed": e.eval_seed}  # fmt: skip
        if self.protocol == "paper":
            content["per_episode"] = "paper_contacts"
        return content

    def artefact(self, node: Node, folder: Path) -> None:
        """None: an evaluation leaves only its result."""
        return None

    def compute(self, node: Node, folder: Path, deps: dict[str, Path]) -> dict:
        """Evaluate the run's policy by the protocol."""
        (run,) = deps.values()  # the run it evaluates
        episodes, seed = self.evaluation.episodes, self.evaluation.eval_seed
        if self.protocol == "paper":
            data_episodes = TRAIN_PROFILES[self.train_profile].data_episodes
            scenarios = load_or_generate(DataConfig(env=node.env, episodes=data_episodes))
            make = policy_factory(str(run), stochastic=True)
            m, outcomes = evaluate_scenarios(
                node.env, make, scenarios.scenarios, episodes=episodes, seed=seed
            )
        else:
            make = policy_factory(str(run))
            m, outcomes = evaluate_episodes(node.env, make, episodes=episodes, seed=seed)
        per_episode = outcomes.per_episode()
        if self.protocol == "paper":  # the paper's count, episode by episode, for its tables
            per_episode["paper_contacts"] = outcomes.paper_contacts.tolist()
        return {
            **{k: asdict(m)[k] for k in METRICS},
            "paper_collisions_per_episode": outcomes.paper_contacts.float().mean().item(),
            "per_episode": per_episode,
        }


@dataclass(frozen=True)
class SceneSpec:
    """A policy evaluated on a *scene* of its env: a variant it was not trained on.

    Another behaviour of the obstacles or more of them (:mod:`cbfirl.envs`). The policy is
    a run's, alone or behind a safety filter of ``config`` (an obstacle model among its
    fields), or the expert with a shield of ``config``. The barrier of the run's env holds
    on the scene's obstacles (:meth:`cbfirl.barrier.PairBarrier.on`).
    """

    kind: ClassVar[str] = "scene"
    scene: str
    """The scene: a variant's canonical name (:func:`cbfirl.envs.variant`)."""
    method: str
    """The method evaluated (``airl``, ``airl+qp``, ``expert``, ...): its cost."""
    policy: str
    """The kind of the dependency whose policy is evaluated, or ``expert``."""
    filter: str | None
    """The safety filter, by its name in :mod:`solvers.filters`, or None."""
    config: object
    """The filter's config, or the expert's :class:`cbfirl.expert.ShieldConfig` (or None)."""
    evaluation: Evaluation

    @property
    def train_profile(self) -> str:
        """The training profile of the evaluated run."""
        return self.evaluation.train_profile

    @property
    def cost_kind(self) -> str:
        """The method whose evaluation's cost it has (:data:`COST`)."""
        return self.method if self.filter is not None else "evaluation"

    def content(self) -> dict:
        """The key content: the scene by its definition, the policy, its filter, the metrics."""
        config = None if self.config is None else key_content(self.config)
        return {**asdict(self.evaluation), "scene": env_key(self.scene), "method": self.method,
                "policy": self.policy, "filter": self.filter, "config": config,
                "metrics": METRICS}  # fmt: skip

    def artefact(self, node: Node, folder: Path) -> None:
        """None: an evaluation leaves only its result."""
        return None

    def compute(self, node: Node, folder: Path, deps: dict[str, Path]) -> dict:
        """Evaluate the policy on the scene."""
        barrier, expert = None, self.policy == "expert"
        if self.filter is not None:
            barrier, _ = load_barrier(deps["barrier"] / "barrier.pt", env=node.env)
        make = policy_factory(
            self.policy if expert else str(deps[self.policy]),
            barrier=barrier,
            filter_config=self.config if self.filter is not None else None,
            shield=self.config if expert else None,
        )
        e = self.evaluation
        m, outcomes = evaluate_episodes(self.scene, make, episodes=e.episodes, seed=e.eval_seed)
        return {**{k: asdict(m)[k] for k in METRICS}, "per_episode": outcomes.per_episode()}


Spec = DataSpec | BarrierSpec | TrainingSpec | FilteredSpec | EvaluationSpec | SceneSpec
"""What a node does. Each spec type has a ``kind``, its key ``content()``, its
``artefact(node, folder)`` (the sealed file its dependants use, or None) and its
``compute(node, folder, deps)``; a new kind of work is a new spec type."""


@dataclass(frozen=True, eq=False)
class Node:
    """One cached piece of work: a spec on one env and seed, after its dependencies.

    Two nodes are the same node when their kind, env, seed and key agree (a study may
    hold several nodes of one kind, env and seed: runs of other configs).
    """

    spec: Spec
    env: str
    seed: int = 0
    deps: tuple[Node, ...] = ()

    @property
    def kind(self) -> str:
        """The spec's kind: how folders, messages and the cache name the node."""
        return self.spec.kind

    @cached_property
    def config(self) -> dict:
        """The spec's key content (recorded in the node's ``node.json``)."""
        return self.spec.content()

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
            "env": env_key(self.env),
            "seed": self.seed,
            **self.config,
            "deps": [d.key for d in self.deps],
        }
        return digest(content, length=10)

    @property
    def cost(self) -> float:
        """The node's expected seconds on one core (:data:`COST`), for progress and ETAs."""
        costs = COST.get(self.spec.train_profile, COST["paper"])
        kind = getattr(self.spec, "cost_kind", self.kind)
        return costs.get(kind, 1.0) * ENV_COST.get(self.env, 1.0)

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
        return self.spec.artefact(self, self.folder(cache))

    def compute(self, cache: Path) -> dict:
        """The node's work, on one torch thread; its result (without inputs, digest)."""
        torch.set_num_threads(1)
        t0 = time.perf_counter()
        result = self.spec.compute(self, self.folder(cache), self.dep_folders(cache))
        result["seconds"] = time.perf_counter() - t0
        return result


def run_evaluation(profile: StudyProfile, eval_seed: int | None = None) -> Evaluation:
    """How a study's training runs are evaluated: the profile's episodes, of ``eval_seed``.

    The seed defaults to the profile's.
    """
    seed = profile.eval_seed if eval_seed is None else eval_seed
    return Evaluation(profile.train_profile, profile.episodes, seed)


def reported_evaluation(profile: StudyProfile, eval_seed: int | None = None) -> Evaluation:
    """How a study's reported numbers are evaluated: on its reported episodes.

    :func:`run_evaluation` with :func:`studies.profiles.reported_episodes`.
    """
    return replace(run_evaluation(profile, eval_seed), episodes=reported_episodes(profile))


def report_node(run: Node, profile: StudyProfile) -> Node:
    """The node whose result is ``run``'s reported numbers on ``profile``.

    ``run`` itself where its own evaluation is on the reported episodes (a filtered
    method's is, a training run's is unless the profile sets ``report_episodes``); else
    its evaluation by our protocol on the reported episodes of its own evaluation seed.
    """
    if not isinstance(run.spec, TrainingSpec):
        return run
    own = run.spec.evaluation
    if own.episodes == reported_episodes(profile):
        return run
    spec = EvaluationSpec("ours", replace(own, episodes=reported_episodes(profile)))
    return Node(spec, run.env, run.seed, deps=(run,))


def data_node(profile: StudyProfile, env: str) -> Node:
    """An env's demonstrations and state sets, on ``profile``'s training budgets."""
    episodes = TRAIN_PROFILES[profile.train_profile].data_episodes
    return Node(DataSpec(profile.train_profile, episodes), env)


def barrier_node(data: Node, config: BarrierConfig) -> Node:
    """The barrier of ``config`` trained on ``data``'s state sets."""
    return Node(BarrierSpec(data.spec.train_profile, config), data.env, deps=(data,))


def airl_node(evaluation: Evaluation, airl: AIRLConfig, data: Node, seed: int) -> Node:
    """AIRL of ``airl`` on ``data``'s demonstrations, seed ``seed``, evaluated as told."""
    spec = TrainingSpec("airl", evaluation, airl=airl)
    return Node(spec, data.env, seed, deps=(data,))


def stage_node(
    evaluation: Evaluation,
    stage: CBFIRLConfig,
    airl: Node,
    barrier: Node,
    *,
    seed: int | None = None,
    barrier_config: BarrierConfig | None = None,
    airl_config: AIRLConfig | None = None,
) -> Node:
    """The CBFIRL stage ``stage`` on an AIRL run, evaluated as ``evaluation`` says.

    Its kind is the ablation's name for it, ``cbfirl-w0`` at w = 0 and ``cbfirl`` else, so
    that every study reuses the ablation's runs. ``seed``: the stage's own (default: its
    AIRL run's; the paper's design fine-tunes one AIRL run on several seeds);
    ``barrier_config``: the config of ``barrier`` where it is not the profile's;
    ``airl_config``: the AIRL run's where it is not the profile's (its networks' sizes).
    """
    name = "cbfirl-w0" if stage.weight == 0 else None  # the control, a method of its own
    spec = TrainingSpec("cbfirl", evaluation, airl=airl_config, cbfirl=stage,
                        barrier=barrier_config, name=name)  # fmt: skip
    seed = airl.seed if seed is None else seed
    return Node(spec, airl.env, seed, deps=(airl, barrier))


def stage_run_node(
    stage: TrainingStage, train, evaluation: Evaluation, filter, airl: Node, barrier: Node
) -> Node:
    """The run of ``stage`` on ``airl``, with ``filter`` where the stage reads one.

    A stage without the derivative loss runs at w = 0, the CBFIRL control's config, so
    that the two differ by the stage's hooks alone.
    """
    config = train.cbfirl if stage.loss else replace(train.cbfirl, weight=0.0)
    spec = TrainingSpec(stage.name, evaluation, cbfirl=config,
                        filter=filter if stage.filter else None)  # fmt: skip
    return Node(spec, airl.env, airl.seed, deps=(airl, barrier))


def evaluation_node(run: Node, profile: StudyProfile, *, protocol: str, eval_seed: int) -> Node:
    """``run``'s policy evaluated by ``protocol``, ``ours`` or ``paper``.

    On ``profile``'s number of episodes, of evaluation seed ``eval_seed``.
    """
    spec = EvaluationSpec(protocol, run_evaluation(profile, eval_seed))
    return Node(spec, run.env, run.seed, deps=(run,))


def filtered_node(
    method: str, policy: str, filter: str, evaluation: Evaluation, config, run: Node, barrier: Node
) -> Node:
    """Method ``method``: ``run``'s policy (of kind ``policy``) behind ``filter`` of ``config``."""
    spec = FilteredSpec(method, policy, filter, config, evaluation)
    return Node(spec, run.env, run.seed, deps=(run, barrier))


def scene_node(
    scene: str,
    method: str,
    evaluation: Evaluation,
    *,
    env: str,
    run: Node | None = None,
    barrier: Node | None = None,
    filter: str | None = None,
    config=None,
) -> Node:
    """``method`` on scene ``scene`` of ``env``.

    ``run``'s policy, behind ``filter`` of ``config`` with ``barrier``, or (no run) the
    expert with a shield of ``config``.
    """
    policy = "expert" if run is None else run.kind
    spec = SceneSpec(scene, method, policy, filter, config, evaluation)
    deps = tuple(d for d in (run, barrier if filter is not None else None) if d is not None)
    return Node(spec, env, 0 if run is None else run.seed, deps=deps)
