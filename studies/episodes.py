"""Every episode's outcome of a study, as one compact table in the repository.

``results/<study>.episodes.csv.gz``: one row per cell, training seed and scenario, with the
cell's labels (env, method or cell, the knob's value, ...), the evaluation seed, the
scenario's index among the episodes that seed draws, and the outcomes the study's tables
are computed from (success, collided, contacts). Scenario ``j`` of an evaluation seed is
the same for every run, which is what makes the design crossed (:mod:`studies.stats`):
anyone can recompute an interval, or a comparison on the same scenarios, from this file.
The gzip stream carries no time stamp, so a rerun writes the same bytes.
"""

from __future__ import annotations

import gzip
import io
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from cbfirl.io import write_atomic
from studies.stats import Interval, interval, scenario_interval

OUTCOMES = ("success", "collided", "contacts")
"""The per-episode outcomes of an evaluation (:meth:`cbfirl.rollout.Rollout.per_episode`)."""


def episode_frame(cells: Iterable[tuple[dict, dict]]) -> pd.DataFrame:
    """One row per episode from (labels, per_episode) pairs, in their order.

    ``labels``: the cell's columns (``env``, ``method``, ``seed``, ``eval_seed``, ...),
    the same keys for every pair; ``per_episode``: a result's outcome lists, one entry per
    scenario.
    """
    parts = []
    for labels, episodes in cells:
        n = len(episodes["success"])
        part = {k: [v] * n for k, v in labels.items()}
        part["scenario"] = list(range(n))
        part |= {k: np.asarray(episodes[k], dtype=int) for k in OUTCOMES}
        parts.append(pd.DataFrame(part))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def rows_frame(columns: Sequence[str], rows, results: dict, **fixed) -> pd.DataFrame:
    """:func:`episode_frame` of a study's rows: tuples of the cell's labels, then its node.

    ``columns`` names the labels of each row; ``fixed``, labels every row shares (the
    evaluation seed, say); each row's episodes are its node's ``per_episode`` result.
    """
    labels = [dict(zip(columns, row[:-1], strict=True)) | fixed for row in rows]
    return episode_frame(zip(labels, (results[row[-1]]["per_episode"] for row in rows),
                             strict=True))  # fmt: skip


def write_episodes(path: Path, frame: pd.DataFrame) -> None:
    """``frame`` as gzip-compressed CSV at ``path``, atomically and byte-reproducibly."""
    text = frame.to_csv(index=False, float_format="%.6g").encode()
    buffer = io.BytesIO()
    with gzip.GzipFile(fileobj=buffer, mode="wb", mtime=0, filename="") as f:
        f.write(text)
    write_atomic(path, lambda f: f.write(buffer.getvalue()))


def read_episodes(path: Path) -> pd.DataFrame:
    """The table :func:`write_episodes` wrote."""
    return pd.read_csv(path, compression="gzip")


def crossed(frame: pd.DataFrame, outcome: str) -> np.ndarray:
    """One cell's outcome as a [seeds, scenarios] array, seeds and scenarios in order."""
    table = frame.pivot(index="seed", columns="scenario", values=outcome)
    if table.isna().any().any():
        raise ValueError("a cell's seeds must share the same scenarios")
    return table.sort_index().to_numpy(dtype=float)


def interval_columns(frame: pd.DataFrame, outcome: str, mean: str, prefix: str) -> dict:
    """A cell's mean of ``outcome`` and its interval as table columns.

    ``mean``, ``PREFIX_lo`` and ``PREFIX_hi`` (NaN where it has none: :func:`cell_interval`).
    """
    value, c = cell_interval(frame, outcome)
    lo, hi = (math.nan, math.nan) if c is None else (c.low, c.high)
    return {mean: value, f"{prefix}_lo": lo, f"{prefix}_hi": hi}


def cell_interval(frame: pd.DataFrame, outcome: str) -> tuple[float, Interval | None]:
    """One cell's mean of ``outcome`` and its 95% interval of a new run on new scenarios.

    Several training seeds: :func:`studies.stats.interval`; one run with no training seed
    (seed 0, the expert's): :func:`studies.stats.scenario_interval`; one training seed:
    none (None), since nothing then measures the spread between runs.
    """
    y = crossed(frame, outcome)
    if y.shape[0] > 1:
        return float(y.mean()), interval(y)
    if set(frame.seed) == {0}:
        return float(y.mean()), scenario_interval(y)
    return float(y.mean()), None
