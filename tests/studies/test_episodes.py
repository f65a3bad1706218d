"""The per-episode table: one row per episode, byte-reproducible, a crossed table per cell."""

import numpy as np
import pytest

from studies.episodes import (
    OUTCOMES,
    cell_interval,
    crossed,
    episode_frame,
    interval_columns,
    read_episodes,
    rows_frame,
    write_episodes,
)
from studies.stats import interval


def _cells():
    for seed in (1, 2):
        outcomes = {"success": [1, 0, 1], "collided": [0, 1, 0], "contacts": [0, seed, 0]}
        yield {"env": "racecar-8", "method": "airl", "seed": seed, "eval_seed": 0}, outcomes


def test_a_written_table_reads_back_and_rewrites_the_same_bytes(tmp_path):
    frame = episode_frame(_cells())
    assert list(frame.columns) == ["env", "method", "seed", "eval_seed", "scenario", "success",
                                   "collided", "contacts"]  # fmt: skip
    assert len(frame) == 6 and list(frame.scenario) == [0, 1, 2, 0, 1, 2]
    write_episodes(tmp_path / "a.csv.gz", frame)
    write_episodes(tmp_path / "b.csv.gz", read_episodes(tmp_path / "a.csv.gz"))
    assert (tmp_path / "a.csv.gz").read_bytes() == (tmp_path / "b.csv.gz").read_bytes()


def test_a_cell_is_a_seeds_by_scenarios_table():
    table = crossed(episode_frame(_cells()), "contacts")
    assert np.array_equal(table, [[0, 1, 0], [0, 2, 0]])
    ragged = episode_frame(_cells()).iloc[:-1]  # seed 2 lacks scenario 2
    with pytest.raises(ValueError, match="share the same scenarios"):
        crossed(ragged, "contacts")


def test_a_cells_interval_is_the_crossed_designs_the_scenarios_alone_or_none():
    rng = np.random.default_rng(2)
    frame = episode_frame([({"env": "e", "method": "m", "seed": s, "eval_seed": 0},
                            {k: list(rng.integers(0, 3, 30)) for k in OUTCOMES})
                           for s in (1, 2, 3)])  # fmt: skip
    mean, c = cell_interval(frame, "contacts")
    assert mean == pytest.approx(frame.contacts.mean())
    expected = interval(crossed(frame, "contacts"))
    assert (c.low, c.high) == pytest.approx((expected.low, expected.high))
    expert = frame[frame.seed == 1].assign(seed=0)  # one run without a training seed
    assert cell_interval(expert, "contacts")[1].df == 29  # the scenarios' t interval
    assert cell_interval(frame[frame.seed == 2], "contacts")[1] is None  # one training seed


def test_a_studys_rows_become_its_episodes_and_a_cell_its_interval_columns():
    results = {"n1": {"per_episode": {k: [1, 0] for k in OUTCOMES}},
               "n2": {"per_episode": {k: [0, 0] for k in OUTCOMES}}}  # fmt: skip
    frame = rows_frame(("env", "method", "seed"), [("e", "m", 1, "n1"), ("e", "m", 2, "n2")],
                       results, eval_seed=0)  # fmt: skip
    assert list(frame.columns) == ["env", "method", "seed", "eval_seed", "scenario", *OUTCOMES]
    assert frame.contacts.tolist() == [1, 0, 0, 0] and set(frame.eval_seed) == {0}
    columns = interval_columns(frame, "contacts", "collisions_per_episode", "collisions")
    _, c = cell_interval(frame, "contacts")
    assert columns == {"collisions_per_episode": 0.25, "collisions_lo": c.low,
                       "collisions_hi": c.high}  # fmt: skip
    one = interval_columns(frame[frame.seed == 1], "contacts", "m", "p")
    assert one["m"] == 0.5 and np.isnan(one["p_lo"]) and np.isnan(one["p_hi"])
