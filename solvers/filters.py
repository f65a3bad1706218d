"""The safety filters by name: a config type and the filter type built from it.

    >>> from solvers.filters import register_filter, make_filter
    >>> register_filter("slow", SlowConfig, SlowFilter)  # a researcher's own, in their module
    >>> flt = make_filter(env.system, barrier, SlowConfig())
    >>> u, info = flt(x, u_ref)

A filter type meets :class:`Filter`: built by ``from_config(system, barrier, config, *,
cache_dir)``, and called as ``u, info = flt(x, u_ref)`` with x [B, nx] and u_ref [B, nu]
(torch or NumPy), u [B, nu] out in the same kind and ``info`` a :class:`FilterInfo`. A
config may check itself against the env before any work, ``check_for(system, batch,
prefix=)`` (a :class:`solvers.config.ConfigError`), as the predictive filter's does.

Every command that takes a filter finds it here (``--filter NAME`` of the evaluation, the
policies behind a filter, the studies' filtered methods). Its config's fields are the
flags ``--SLOT.FIELD``; the slot is the name, but for the QP filter's, ``filter``
(``--filter.alpha``, the flags and study fields it has always had).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypedDict

import numpy as np

from solvers.config import UsageError
from solvers.predictive_filter import PredictiveConfig, PredictiveFilter
from solvers.protocols import PairBarrier, PairSystem
from solvers.qp_filter import FilterConfig, SafetyFilter


class FilterInfo(TypedDict, total=False):
    """What a filter reports of a batch of B states: arrays [B], then the batch's seconds."""

    feasible: np.ndarray
    """bool: the input meets every condition within the filter's tolerance."""
    solved: np.ndarray
    """bool: the solver returned an input (else the bounded u_ref was taken)."""
    slack: np.ndarray
    """How far the input falls short of the conditions (0 where feasible)."""
    intervention: np.ndarray
    """|u - u_ref|."""
    h: np.ndarray
    """The barrier's value now."""
    lie_s: float
    """Seconds evaluating the barrier and its derivatives."""
    build_s: float
    """Seconds building the problems."""
    solve_s: float
    """Seconds solving them (the policies sum the three). A filter may add entries of its
    own (the predictive filter's ``parts_s``)."""


class Filter(Protocol):
    """A safety filter: the input nearest u_ref that its conditions on the barrier admit."""

    @classmethod
    def from_config(
        cls, system: PairSystem, barrier: PairBarrier, config: Any, *, cache_dir: Path | None
    ) -> Filter:
        """The filter of ``config``; ``cache_dir`` is where it may keep what it compiles."""

    def __call__(self, x: Any, u_ref: Any) -> tuple[Any, FilterInfo]:
        """The filtered inputs [B, nu] of states x [B, nx] and references u_ref [B, nu]."""


@dataclass(frozen=True)
class FilterSpec:
    """A registered safety filter."""

    name: str
    """What commands call it (``--filter NAME``)."""
    config: type
    """Its config: a frozen dataclass whose fields are its settings."""
    filter: type[Filter]
    """Its filter: ``from_config(system, barrier, config, cache_dir=...)`` builds one."""
    slot: str
    """The prefix of its config's flags (``--SLOT.FIELD``) and its key in a node's config."""


FILTERS: dict[str, FilterSpec] = {}
"""Every registered filter, by name."""


def register_filter(name: str, config: type, filter_type: type, *, slot: str | None = None):
    """Register a safety filter under ``name``; returns its :class:`FilterSpec`.

    Its flags go under ``slot`` (default: the name). A config type belongs to one filter.
    """
    for spec in FILTERS.values():
        if spec.config is config and spec.name != name:
            raise ValueError(f"{config.__name__} is already the config of filter {spec.name!r}")
    FILTERS[name] = FilterSpec(name, config, filter_type, slot or name)
    return FILTERS[name]


def filter_named(name: str) -> FilterSpec:
    """The filter registered as ``name``; a UsageError naming the registered ones."""
    if name not in FILTERS:
        raise UsageError(f"unknown filter {name!r}; registered: {', '.join(FILTERS)}")
    return FILTERS[name]


def filter_of(config: object) -> FilterSpec:
    """The filter whose config ``config`` is."""
    for spec in FILTERS.values():
        if isinstance(config, spec.config):
            return spec
    raise TypeError(f"no filter is registered for a {type(config).__name__}")


def make_filter(
    system: PairSystem, barrier: PairBarrier, config: object, *, cache_dir: Path | None = None
) -> Filter:
    """The filter of ``config`` (its registered type) on ``barrier`` for ``system``."""
    return filter_of(config).filter.from_config(system, barrier, config, cache_dir=cache_dir)


register_filter("qp", FilterConfig, SafetyFilter, slot="filter")
register_filter("predictive", PredictiveConfig, PredictiveFilter)
