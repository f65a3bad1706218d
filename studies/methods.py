"""The methods of the studies, each one registered definition: its label, its node, its cost.

A method is either trained (:class:`TrainedMethod`: AIRL, the CBFIRL stage, its w = 0
control, and every other stage of :mod:`cbfirl.stages`, registered here from its own
definition) or a trained method's policy behind a safety filter (:class:`FilteredMethod`;
a stage ``deployed`` behind a filter gives ``airl+NAME``). The ablation's grid builds, for
each env and seed, the node of every method it runs after the nodes of the methods it
needs; the tables label it, the captions describe it and the progress weighs it. A
researcher's own method is one :func:`register_method` call, or one
:func:`cbfirl.stages.register_stage` call for a stage of training::

    >>> from studies.methods import FilteredMethod, register_method
    >>> register_method(FilteredMethod("airl+slow", "AIRL+slow", "airl", "slow"))  # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

from cbfirl.stages import TrainingStage, stages, subscribe
from cbfirl.train import TrainProfile
from solvers.filters import FILTERS, filter_named
from studies.nodes import (
    COST,
    Evaluation,
    Node,
    airl_node,
    filtered_node,
    stage_node,
    stage_run_node,
)
from studies.profiles import StudyProfile


@dataclass(frozen=True)
class Scope:
    """What a method's node is built from on one env and seed."""

    profile: StudyProfile
    train: TrainProfile
    """The profile's training budgets."""
    evaluation: Evaluation
    """How its training runs are evaluated."""
    data: Node
    """The env's data node."""
    barrier: Node
    """The env's barrier node."""
    seed: int
    """The training seed."""
    filter: object = None
    """The QP filter a stage trains with, where not the profile's (the frontier's sweep)."""
    reported: Evaluation | None = None
    """How its filtered methods are evaluated where not as its training runs are (the
    profile's ``report_episodes``: :func:`studies.nodes.reported_evaluation`)."""


@dataclass(frozen=True)
class TrainedMethod:
    """A method whose node is a training run of its own."""

    name: str
    """How the studies name it (``--methods``, the results' rows, the node's kind)."""
    label: str
    """How tables and figures name it."""
    build: Callable[[Scope, dict[str, Node]], Node]
    """Its node, from the scope and the nodes of the methods it ``needs``, by name."""
    needs: tuple[str, ...] = ("airl",)
    """The methods whose nodes it starts from."""
    cost: dict[str, float] = field(default_factory=lambda: {"paper": 85.0, "smoke": 1.0})
    """Its run's seconds on one core, by training profile (progress and ETAs; default: the
    CBFIRL stage's)."""
    description: str = ""
    """A sentence for the captions of the tables that show it."""
    colour: str | None = None
    """Its colour in figures (None: matplotlib's cycle)."""

    def node(self, scope: Scope, runs: dict[str, Node]) -> Node:
        """Its node on one env and seed, a run of its own kind: the method's name."""
        node = self.build(scope, runs)
        if node.kind != self.name:  # a researcher's method: its runs are not the ablation's
            node = Node(replace(node.spec, name=self.name), node.env, node.seed, node.deps)
        return node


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
    description: str = ""
    """A sentence for the captions of the tables that show it."""
    colour: str | None = None
    """Its colour in figures (None: matplotlib's cycle)."""

    @property
    def needs(self) -> tuple[str, ...]:
        """The method whose run it filters."""
        return (self.policy,)

    def config(self, profile: StudyProfile):
        """Its filter's config in ``profile``: the profile's field of the filter's slot.

        A filter the profile has no field for (a researcher's own) runs on its config's
        defaults.
        """
        spec = FILTERS[self.filter]
        return getattr(profile, spec.slot) if hasattr(profile, spec.slot) else spec.config()

    def node_for(self, config, evaluation: Evaluation, run: Node, barrier: Node) -> Node:
        """Its node: ``run``'s policy behind its filter of ``config``."""
        return filtered_node(self.name, self.policy, self.filter, evaluation, config, run, barrier)

    def node(self, scope: Scope, runs: dict[str, Node]) -> Node:
        """Its node on one env and seed, on the profile's filter config."""
        config = self.config(scope.profile)
        evaluation = scope.evaluation if scope.reported is None else scope.reported
        return self.node_for(config, evaluation, runs[self.policy], scope.barrier)


Method = TrainedMethod | FilteredMethod
METHODS: dict[str, Method] = {}
"""Every method of the studies, by name, each after the methods it needs."""


def register_method(method: Method) -> None:
    """Add a method to the studies, in one place.

    The ablation's grid then has it (``--methods``), the tables label it, the progress
    weighs it, and a frontier curve can sweep it (:func:`studies.frontier.register_curve`).
    """
    for need in method.needs:
        if need not in METHODS:
            raise ValueError(f"{method.name}: no method {need!r} to start from")
    if isinstance(method, FilteredMethod):
        filter_named(method.filter)  # a UsageError unless registered
        if not isinstance(METHODS[method.policy], TrainedMethod):
            raise ValueError(f"{method.name}: {method.policy!r} is not a trained method")
    for profile, seconds in method.cost.items():
        COST.setdefault(profile, {})[method.name] = seconds
    METHODS[method.name] = method


def filtered_methods() -> tuple[str, ...]:
    """The names of the filtered methods."""
    return tuple(m for m, method in METHODS.items() if isinstance(method, FilteredMethod))


def with_prerequisites(methods: list[str]) -> list[str]:
    """``methods`` with every method they start from (AIRL always), in registry order."""
    needed: set[str] = set()

    def need(name: str) -> None:
        if name not in needed:
            needed.add(name)
            for n in METHODS[name].needs:
                need(n)

    for name in ("airl", *methods):
        need(name)
    return [m for m in METHODS if m in needed]


def _airl(scope: Scope, runs: dict[str, Node]) -> Node:
    return airl_node(scope.evaluation, scope.train.airl, scope.data, scope.seed)


def _stage(weight_zero: bool) -> Callable[[Scope, dict[str, Node]], Node]:
    def build(scope: Scope, runs: dict[str, Node]) -> Node:
        stage = replace(scope.train.cbfirl, weight=0.0) if weight_zero else scope.train.cbfirl
        return stage_node(scope.evaluation, stage, runs["airl"], scope.barrier)

    return build


def _stage_run(stage: TrainingStage) -> Callable[[Scope, dict[str, Node]], Node]:
    def build(scope: Scope, runs: dict[str, Node]) -> Node:
        loop = scope.profile.filter if scope.filter is None else scope.filter
        return stage_run_node(stage, scope.train, scope.evaluation, loop, runs["airl"],
                              scope.barrier)  # fmt: skip

    return build


def stage_methods(stage: TrainingStage) -> tuple[TrainedMethod, FilteredMethod | None]:
    """The methods of a stage: its run, and ``airl+NAME``.

    The second, where the stage is ``deployed`` behind a filter: its policy behind that
    filter (the filter's config the one it trained with), else None.
    """
    trained = TrainedMethod(stage.name, stage.label, build=_stage_run(stage), cost=stage.cost,
                            description=stage.description, colour=stage.colour)  # fmt: skip
    if stage.deployed is None:
        return trained, None
    filtered = FilteredMethod(f"airl+{stage.name}", stage.deployed_label, stage.name,
                              stage.deployed, cost={"paper": 2, "smoke": 0.7})  # fmt: skip
    return trained, filtered


_RUNS = [stage_methods(s) for s in stages().values() if s.name != "cbfirl"]
for _method in (
    TrainedMethod(
        "airl", "AIRL", build=_airl, needs=(), cost={"paper": 110, "smoke": 1.8}, colour="tab:red"
    ),  # fmt: skip
    TrainedMethod(
        "cbfirl-w0",
        "CBFIRL w=0",
        build=_stage(weight_zero=True),
        cost={"paper": 45, "smoke": 1.0},
        description="CBFIRL w=0: the control that trains AIRL on for CBFIRL's "
        "iterations without the derivative loss.",
    ),  # fmt: skip
    TrainedMethod(
        "cbfirl",
        "CBFIRL",
        build=_stage(weight_zero=False),
        cost={"paper": 85, "smoke": 1.0},
        colour="tab:blue",
    ),  # fmt: skip
    *(trained for trained, _ in _RUNS),
    FilteredMethod(
        "airl+qp", "AIRL+QP", "airl", "qp", cost={"paper": 2, "smoke": 0.6}, colour="tab:green"
    ),  # fmt: skip
    FilteredMethod(
        "cbfirl+qp",
        "CBFIRL+QP",
        "cbfirl",
        "qp",
        cost={"paper": 2, "smoke": 0.6},
        description="CBFIRL+QP: the CBFIRL policy behind the same QP filter.",
    ),
    # each stage's policy behind the filter it learned with
    *(filtered for _, filtered in _RUNS if filtered is not None),
    # AIRL behind the predictive safety filter (solvers.predictive_filter)
    FilteredMethod(
        "airl+predictive",
        "AIRL+predictive",
        "airl",
        "predictive",
        cost={"paper": 20, "smoke": 7},
        description="AIRL+predictive: the AIRL policy behind the predictive safety "
        "filter (the CBF condition along a planned path).",
    ),  # fmt: skip
):
    register_method(_method)


def _register_stage_methods(stage: TrainingStage) -> None:
    for method in stage_methods(stage):
        if method is not None:
            register_method(method)


subscribe(_register_stage_methods)  # a stage registered from now on: its methods too
