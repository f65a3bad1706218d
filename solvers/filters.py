"""The safety filters by name: a config type and the filter type built from it.

    >>> from solvers.filters import register_filter, make_filter
    >>> register_filter("slow", SlowConfig, SlowFilter)  # a researcher's own, in their module
    >>> flt = make_filter(env.system, barrier, SlowConfig())
    >>> u, info = flt(x, u_ref)

A filter type is built by ``from_config(system, barrier, config)`` and called as the QP
filter is, ``u, info = flt(x, u_ref)``: x [B, nx] and u_ref [B, nu] in (torch or NumPy),
u [B, nu] out in the same kind, and in ``info`` per state ``feasible``, ``solved`` (bool)
and ``slack``, ``intervention`` (|u - u_ref|), and the batch's seconds ``lie_s``,
``build_s``, ``solve_s`` (:class:`cbfirl.policies.FilteredPolicy` sums them). A config
may check itself against the env before any work, ``check_for(system, batch, prefix=)``
(a :class:`cbfirl.cli.ConfigError`), as the predictive filter's does.

Every command that takes a filter finds it here: ``cbfirl.evaluate --filter NAME``, the
policies behind a filter, and the studies' filtered methods. Its config's fields are the
flags ``--SLOT.FIELD``; the slot is the name, but for the QP filter's, ``filter``
(``--filter.alpha``, the flags and study fields it has always had).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from cbfirl.barrier import Barrier
from cbfirl.cli import add_config_arguments, config_from_args, refuse_flags
from cbfirl.config import UsageError
from cbfirl.systems import FullSystem
from solvers.predictive_filter import PredictiveConfig, PredictiveFilter
from solvers.qp_filter import FilterConfig, SafetyFilter


@dataclass(frozen=True)
class FilterSpec:
    """A registered safety filter."""

    name: str
    """What commands call it (``--filter NAME``)."""
    config: type
    """Its config: a frozen dataclass whose fields are its settings."""
    filter: type
    """Its filter: ``from_config(system, barrier, config)`` builds one."""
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


def make_filter(system: FullSystem, barrier: Barrier, config: object):
    """The filter of ``config`` (its registered type) on ``barrier`` for ``system``."""
    return filter_of(config).filter.from_config(system, barrier, config)


def add_filter_arguments(parser) -> None:
    """``--filter NAME``, ``--barrier PATH`` and every registered filter's ``--SLOT.FIELD``.

    The QP filter's fields also take their old unprefixed flags (``--alpha``), for one
    release, with a notice.
    """
    parser.add_argument(
        "--filter",
        choices=list(FILTERS),
        default=None,
        help="wrap the policy in a safety filter on --barrier: qp (the CBF-QP), predictive "
        "(the predictive safety filter, N steps ahead), or another of solvers.filters",
    )
    parser.add_argument(
        "--barrier",
        type=Path,
        default=None,
        help="barrier checkpoint for --filter (python -m cbfirl.barrier)",
    )
    old = {f"filter.{f.name}": "--" + f.name.replace("_", "-") for f in fields(FilterConfig)}
    for spec in FILTERS.values():
        add_config_arguments(
            parser, spec.config, prefix=f"{spec.slot}.",
            deprecated=old if spec.config is FilterConfig else None,
            title=f"--{spec.slot}.*: the {spec.name} filter (with --filter {spec.name})",
        )  # fmt: skip


def filter_config_from_args(args, system: FullSystem, batch: int):
    """The config of ``--filter`` (default: the QP filter's) from :func:`add_filter_arguments`.

    A flag of a filter not chosen is a UsageError, not ignored; a config that can check
    itself against the env (``check_for``) is checked for ``batch`` states at once.
    """
    for other in FILTERS.values():
        if other.name != args.filter:
            refuse_flags(args, [f"{other.slot}."], f"needs --filter {other.name}")
    spec = filter_named(args.filter or "qp")
    config = config_from_args(args, spec.config, spec.config(), prefix=f"{spec.slot}.")
    if hasattr(config, "check_for"):
        config.check_for(system, batch, prefix=f"{spec.slot}.")
    return config


register_filter("qp", FilterConfig, SafetyFilter, slot="filter")
register_filter("predictive", PredictiveConfig, PredictiveFilter)
