"""What every command line shares: one-line errors with exit code 2, and their checks."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

from cbfirl.envs import ENV_NAMES


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2, never a traceback."""


def guarded(main: Callable[[], int]) -> int:
    """Run a command's body; a :class:`UsageError` becomes ``error: ...`` and status 2."""
    try:
        return main()
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def check_env(name: str) -> str:
    """``name`` if it is a known env, else a UsageError naming the valid ones."""
    if name not in ENV_NAMES:
        raise UsageError(f"unknown env {name!r}; valid: {', '.join(ENV_NAMES)}")
    return name


def barrier_for(env: str, path: Path | None):
    """The barrier of ``path``, checked to belong to ``env``.

    Without a path: one trained with the default config on the env's cached state sets.
    """
    from cbfirl.barrier import barrier_of_env, load_barrier

    if path is None:
        from cbfirl.data import DataConfig, load_or_generate

        return barrier_of_env(env, load_or_generate(DataConfig(env=env)))
    try:
        barrier, trained_on = load_barrier(path)
    except (OSError, ValueError, KeyError) as e:
        raise UsageError(f"cannot load barrier {path}: {str(e).splitlines()[0]}") from e
    if trained_on != env:
        raise UsageError(f"barrier {path} was trained on {trained_on}, not {env}")
    return barrier
