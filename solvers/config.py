"""What a config may hold: the checks every config runs on itself, and their errors.

Configs are frozen dataclasses that check their values in ``__post_init__`` with
:func:`require`; a field whose values are named ones is annotated ``Literal[...]`` (or
``Literal[...] | None``), and :func:`require` checks it against them, so the annotation is
the one place its choices are listed (the command lines offer them as the flags' values).
The algorithms import this module, not the command line's.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
import os
import types
import typing
from collections.abc import Iterable


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2, never a traceback."""


def first_line(err: BaseException) -> str:
    """The first line of an exception's message, or its type's name where it has none.

    How a researcher's own code that fails is reported, in the one line of an error.
    """
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


class ConfigError(ValueError):
    """A config field with a value it cannot take."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field} {message}")
        self.field, self.message = field, message


MAX_SEED = 2**32 - 1
"""The largest seed: every random stream of the toolkit takes seeds in [0, 2^32 - 1]."""


def check_seed(seed: int) -> int:
    """``seed`` if it is an integer in [0, :data:`MAX_SEED`], else a ValueError."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed must be an integer in [0, 2^32 - 1], got {seed!r}")
    return seed


def memory_problem(nbytes: float) -> str | None:
    """Why tensors of ``nbytes`` cannot be held (over half this machine's memory), or None."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if nbytes <= total / 2:
        return None
    return (
        f"would need about {nbytes / 1e9:.3g} GB of memory; this machine has {total / 1e9:.3g} GB"
    )


def literal_values(kind: object) -> tuple | None:
    """The values of a ``Literal[...]`` annotation (``None`` among them for ``| None``).

    None when ``kind`` is no such annotation.
    """
    if typing.get_origin(kind) is typing.Literal:
        return typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        args = typing.get_args(kind)
        literals = [literal_values(a) for a in args if a is not type(None)]
        if len(literals) == 1 and literals[0] is not None and type(None) in args:
            return (*literals[0], None)
    return None


@functools.cache
def choices_of(cls: type) -> dict[str, tuple]:
    """The named values of each ``Literal``-annotated field of the dataclass ``cls``."""
    hints = typing.get_type_hints(cls)
    found = {}
    for f in dataclasses.fields(cls):
        values = literal_values(hints[f.name])
        if values is not None:
            found[f.name] = values
    return found


@functools.cache
def integer_fields(cls: type) -> frozenset[str]:
    """The fields of the dataclass ``cls`` annotated ``int`` (or ``int | None``)."""
    hints = typing.get_type_hints(cls)
    return frozenset(f.name for f in dataclasses.fields(cls) if hints[f.name] in (int, int | None))


def require(
    config: object,
    *,
    positive: Iterable[str] = (),
    nonnegative: Iterable[str] = (),
    fraction: Iterable[str] = (),
    finite: Iterable[str] = (),
    seeds: Iterable[str] = (),
) -> None:
    """Raise :class:`ConfigError` unless the fields of ``config`` hold values they may.

    Every ``Literal`` field holds one of its values; of the named fields, a tuple field
    must hold such values throughout, every number must be finite, one annotated ``int``
    an integer (2.5 would fail later, as an index), and a seed is an integer in
    [0, :data:`MAX_SEED`].
    """
    integers = integer_fields(type(config))
    for name in (*positive, *nonnegative, *fraction, *finite):
        value = getattr(config, name)
        whole = isinstance(value, numbers.Integral) and not isinstance(value, bool)
        if name in integers and value is not None and not whole:
            raise ConfigError(name, f"must be an integer, got {value!r}")
    for name, allowed in choices_of(type(config)).items():
        if (value := getattr(config, name)) not in allowed:
            names = ", ".join(str(a) for a in allowed if a is not None)
            raise ConfigError(name, f"must be one of {names}, got {value!r}")
    for name in seeds:
        try:
            check_seed(getattr(config, name))
        except ValueError:
            raise ConfigError(
                name, f"must be an integer in [0, 2^32 - 1], got {getattr(config, name)!r}"
            ) from None
    rules = (
        (positive, lambda v: v > 0, "positive"),
        (nonnegative, lambda v: v >= 0, "non-negative"),
        (fraction, lambda v: 0 <= v <= 1, "in [0, 1]"),
        (finite, lambda v: True, "a finite number"),
    )
    for names, ok, what in rules:
        for name in names:
            value = getattr(config, name)
            values = value if isinstance(value, tuple) else (value,)
            if not values or not all(math.isfinite(v) and ok(v) for v in values):
                raise ConfigError(name, f"must be {what}, got {value!r}")
