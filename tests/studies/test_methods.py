"""A method and a filter of a researcher's own, added from here, run through the studies."""

import copy
import csv

import pytest

from studies import ablation, frontier, grid


@pytest.fixture
def registered(slow_filter):
    """``airl+slow`` (AIRL behind the ``slow`` filter) in the studies, and its frontier
    curve; everything put back after the test."""
    kept = {name: copy.deepcopy(getattr(grid, name))
            for name in ("METHODS", "LABELS", "FILTERED", "FILTER_OF_METHOD", "COST")}  # fmt: skip
    curves = list(frontier.CURVES)
    grid.register_filtered_method(
        grid.FilteredMethod("airl+slow", "AIRL+slow", "airl", "slow", {"smoke": 0.3})
    )
    frontier.register_curve(frontier.Curve("airl+slow", "AIRL+slow", "airl+slow", "scale",
                                           (0.25, 1.0)))  # fmt: skip
    yield
    for name, value in kept.items():
        container = getattr(grid, name)
        container.clear()
        container.extend(value) if isinstance(container, list) else container.update(value)
    frontier.CURVES[:] = curves


def test_registering_rejects_what_the_studies_cannot_run(slow_filter):
    with pytest.raises(grid.UsageError, match="unknown filter 'mpc'"):
        grid.register_filtered_method(grid.FilteredMethod("airl+mpc", "AIRL+MPC", "airl", "mpc"))
    with pytest.raises(ValueError, match="no run of method 'ppo' to filter"):
        grid.register_filtered_method(grid.FilteredMethod("ppo+slow", "x", "ppo", "slow"))
    with pytest.raises(ValueError, match="already has a curve 'airl\\+qp'"):
        frontier.register_curve(frontier.CURVES[2])


def test_the_grid_has_a_registered_method_and_its_filter(registered):
    nodes = grid.build_grid(grid.PROFILES["smoke"], ["racecar-8"], ["airl+slow"], [1])
    (slow,) = [n for n in nodes if n.kind == "airl+slow"]
    assert slow.config["slow"] == {"margin": 0.5, "scale": 0.25}  # its config's defaults
    assert [d.kind for d in slow.deps] == ["airl", "barrier"]
    assert slow.cost == 0.3 and slow.artefact(grid.study_cache()) is None


@pytest.mark.slow
def test_smoke_ablation_and_frontier_run_a_registered_method(registered, tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    args = ["--profile", "smoke", "--jobs", "1", "--quiet"]
    out = tmp_path / "ablation"
    assert ablation.main([*args, "--envs", "racecar-8", "--methods", "airl+qp,airl+slow",
                          "--no-figures", "--out", str(out)]) == 0  # fmt: skip
    rows = list(csv.DictReader((out / "results/ablation.csv").open()))
    slow = [r for r in rows if r["method"] == "airl+slow"]
    assert len(slow) == 1 and float(slow[0]["mean_intervention"]) >= 0
    assert "AIRL+slow" in (out / "results/ablation.md").read_text()
    out = tmp_path / "frontier"
    assert frontier.main([*args, "--out", str(out)]) == 0
    points = [r for r in csv.DictReader((out / "results/frontier.csv").open())
              if r["curve"] == "airl+slow"]  # fmt: skip
    assert {float(r["value"]) for r in points} == {0.25, 1.0}
    assert "AIRL+slow" in (out / "results/frontier.md").read_text()
