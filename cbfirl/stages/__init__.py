"""The training stages that go on from an AIRL run, each one registered definition.

A stage trains an AIRL run's policy on for ``CBFIRLConfig.iterations`` more AIRL iterations
(:func:`cbfirl.airl.iterate`) with a barrier loaded or trained beside it, and changes those
iterations only through the :class:`StageHooks` it returns: the generator's config, a term
in every policy-update loss, a filter between the policy and the env, a layer on the
policy's mean action, metrics of its own. ``python -m cbfirl.train --method NAME`` runs it;
the studies build its runs (:mod:`studies.methods`) and, with ``deployed``, the filtered
method of its policy behind the filter it trained with, and sweep its ``sweep`` in the
frontier. Every module of this package is one stage; a researcher's own is one
:func:`register_stage` call in a plugin (``$CBFIRL_PLUGINS``)::

    >>> from cbfirl.stages import StageHooks, TrainingStage, register_stage
    >>> register_stage(TrainingStage(
    ...     "longer", "AIRL trained on for the stage's iterations", lambda c: StageHooks(c.airl),
    ...     label="AIRL, longer"))  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from cbfirl.airl import Agent, AIRLConfig
from cbfirl.barrier import Barrier
from cbfirl.envs import BatchedEnv


@dataclass(frozen=True)
class StageContext:
    """What a stage's hooks are built from, once per run."""

    config: object
    """The run's :class:`cbfirl.train.TrainProfile` (``airl``, ``cbfirl``, ``filter``, ...)."""
    airl: AIRLConfig
    """AIRL's config as the stage runs it (:meth:`cbfirl.cbf_loss.CBFIRLConfig.stage_airl`)."""
    agent: Agent
    """The networks, restored from the AIRL run (or the stage's checkpoint)."""
    env: BatchedEnv
    """The batched env of the training rollouts."""
    barrier: Barrier
    """The run's barrier."""


@dataclass
class StageHooks:
    """How a stage changes AIRL's iterations; each ``None`` leaves them as AIRL runs them."""

    airl: AIRLConfig
    """AIRL's config for the stage's iterations (its generator, cloning, policy)."""
    term: Callable[[dict], torch.Tensor] | None = None
    """A term added to every policy-update loss, of the minibatch (CBFIRL's w L_derivative)."""
    executed: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None
    """(x, a) -> u: the input the env executes for the policy's action (a filter in the loop)."""
    mean_layer: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None
    """(mean, x) -> mean: a layer on the policy's mean action at the full state x
    (:attr:`cbfirl.nets.GaussianPolicy.mean_layer`), inside the policy's likelihood."""
    metrics: Callable[[], dict[str, float]] | None = None
    """The stage's own metrics, added to each iteration's row after the iteration."""


@dataclass(frozen=True)
class TrainingStage:
    """A stage of training after AIRL: its name, its hooks, what it reads and how it is shown."""

    name: str
    """``--method NAME`` of :mod:`cbfirl.train`, the studies' name of its runs."""
    summary: str
    """One line for ``--help``: what the stage trains."""
    hooks: Callable[[StageContext], StageHooks]
    """Its hooks into AIRL's iterations, for one run."""
    label: str
    """How tables and figures name its runs' policy, evaluated alone."""
    loss: bool = False
    """Whether it trains with the derivative loss, whose ``--cbfirl.*`` fields it then reads;
    a stage without refuses them, and the studies hold its stage at w = 0, so that it differs
    from the w = 0 control by its hooks alone."""
    filter: bool = False
    """Whether it reads the ``filter`` section (``--filter.*``): a QP filter in its training."""
    description: str = ""
    """A sentence for the captions of the tables that show it."""
    deployed: str | None = None
    """The safety filter its policy is deployed behind (a name in :mod:`solvers.filters`):
    the studies add the filtered method ``airl+NAME``, its policy behind that filter."""
    deployed_label: str = ""
    """How tables name the filtered method."""
    cost: dict[str, float] = field(default_factory=lambda: {"paper": 85.0, "smoke": 1.0})
    """Its run's seconds on one core, by training profile (the studies' progress and ETAs)."""
    sweep: tuple[str, tuple[float, ...]] | None = None
    """A field of the filter's config and its values: the frontier's curve of the filtered
    method (``deployed``)."""
    colour: str | None = None
    """Its colour in figures (None: matplotlib's cycle)."""

    @property
    def sections(self) -> tuple[str, ...]:
        """The sections of the training profile it reads, ``airl`` first."""
        return ("airl", "cbfirl", "barrier", *(("filter",) if self.filter else ()))


class Interventions:
    """A stage's filter's interventions |u - a|, averaged per iteration for its metrics row."""

    def __init__(self, name: str) -> None:
        self.name, self.values = name, []

    def add(self, value: float) -> None:
        """One step's mean intervention."""
        self.values.append(value)

    def metrics(self) -> dict[str, float]:
        """``{name: mean}`` over the steps since the last call (0 with none)."""
        mean = sum(self.values) / max(len(self.values), 1)
        self.values = []
        return {self.name: mean}


_STAGES: dict[str, TrainingStage] = {}
_SUBSCRIBERS: list[Callable[[TrainingStage], None]] = []
_loaded = False


def register_stage(stage: TrainingStage) -> None:
    """Add a training stage: ``cbfirl.train --method`` and the studies then have it."""
    stages()  # this package's first, so that they keep their order before a plugin's
    if stage.name == "airl" or stage.name in _STAGES:
        raise ValueError(f"a training stage {stage.name!r} exists already")
    if stage.sweep is not None and stage.deployed is None:
        raise ValueError(f"{stage.name}: a sweep is of the filter it is deployed behind; none")
    _STAGES[stage.name] = stage
    for callback in _SUBSCRIBERS:
        callback(stage)


def subscribe(callback: Callable[[TrainingStage], None]) -> None:
    """Call ``callback`` with every stage registered from now on (the studies' methods)."""
    _SUBSCRIBERS.append(callback)


def stages() -> dict[str, TrainingStage]:
    """Every registered stage by name: this package's modules first, in name order."""
    global _loaded
    if not _loaded:
        _loaded = True
        for module in sorted(m.name for m in pkgutil.iter_modules(__path__)):
            importlib.import_module(f"{__name__}.{module}")
    return _STAGES


def stage_named(name: str) -> TrainingStage:
    """The stage ``name``; a KeyError naming the registered ones otherwise."""
    found = stages().get(name)
    if found is None:
        raise KeyError(f"no training stage {name!r}; registered: {', '.join(stages())}")
    return found


__all__ = [
    "Interventions", "StageContext", "StageHooks", "TrainingStage", "register_stage",
    "stage_named", "stages", "subscribe",
]  # fmt: skip
