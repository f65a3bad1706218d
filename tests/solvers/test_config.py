from dataclasses import dataclass
from typing import Literal

import pytest

from solvers import config


@dataclass(frozen=True)
class Settings:
    """A config with a rate, a count and a named mode."""

    rate: float = 0.5
    """A rate in [0, 1]."""
    steps: int = 3
    """A count."""
    mode: Literal["fast", "exact"] = "fast"
    """A mode."""

    def __post_init__(self):
        config.require(self, fraction=("rate",), positive=("steps",))


def test_require_rejects_nan_and_infinity():
    for bad in (float("nan"), float("inf")):
        with pytest.raises(config.ConfigError, match="rate must be in"):
            Settings(rate=bad)


def test_require_checks_integers_and_named_values():
    with pytest.raises(config.ConfigError, match="steps must be an integer, got 2.5"):
        Settings(steps=2.5)
    with pytest.raises(config.ConfigError, match="mode must be one of fast, exact, got 'slow'"):
        Settings(mode="slow")
    assert Settings(rate=1, steps=1, mode="exact").mode == "exact"


def test_memory_problem_names_what_it_needs():
    assert config.memory_problem(1e6) is None
    assert "GB of memory; this machine has" in config.memory_problem(1e15)
