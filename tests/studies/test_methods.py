"""A method, a training stage and a filter of a researcher's own, added from here, run
through the studies."""

import copy
import csv
import dataclasses

import pytest

from cbfirl.io import default_cache_dir
from cbfirl.stages import StageHooks, TrainingStage, register_stage, stages
from solvers.config import UsageError
from solvers.filters import FILTERS, make_filter
from studies import ablation, frontier, grid, methods, nodes, profiles
from studies.methods import FilteredMethod, TrainedMethod, register_method
from studies.runner import study_cache


def _slowed_hooks(context):
    """AIRL's iterations with the ``slow`` filter (its defaults) between policy and env."""
    config = dataclasses.replace(context.airl, bc_coef=0.0)  # a change of its own, as well
    slow = make_filter(context.env.system, context.barrier, FILTERS["slow"].config(),
                       cache_dir=default_cache_dir())  # fmt: skip
    return StageHooks(config, executed=lambda x, a: slow(x, a)[0])


SLOWED = TrainingStage("slowed", "AIRL trained on with the slow filter in its rollouts",
                       _slowed_hooks, label="slowed policy", deployed="slow",
                       deployed_label="AIRL+slowed", sweep=("scale", (0.25, 1.0)))  # fmt: skip
"""A training stage of one's own: registered with one call, run by every study."""


@pytest.fixture
def registered(slow_filter):
    """``airl+slow`` (AIRL behind the ``slow`` filter) in the studies, and its frontier
    curve; everything put back after the test."""
    kept = dict(methods.METHODS), copy.deepcopy(nodes.COST)
    curves = list(frontier._REGISTERED)
    register_method(FilteredMethod("airl+slow", "AIRL+slow", "airl", "slow", {"smoke": 0.3}))
    frontier.register_curve(frontier.Curve("airl+slow", "AIRL+slow", "airl+slow", "scale",
                                           (0.25, 1.0)))  # fmt: skip
    yield
    for registry, value in zip((methods.METHODS, nodes.COST), kept, strict=True):
        registry.clear()
        registry.update(value)
    frontier._REGISTERED[:] = curves
    stages().pop(SLOWED.name, None)


def test_registering_rejects_what_the_studies_cannot_run(slow_filter):
    with pytest.raises(UsageError, match="unknown filter 'mpc'"):
        register_method(FilteredMethod("airl+mpc", "AIRL+MPC", "airl", "mpc"))
    with pytest.raises(ValueError, match="no method 'ppo' to start from"):
        register_method(FilteredMethod("ppo+slow", "x", "ppo", "slow"))
    with pytest.raises(ValueError, match="'airl\\+qp' is not a trained method"):
        register_method(FilteredMethod("airl+qp+slow", "x", "airl+qp", "slow"))
    with pytest.raises(ValueError, match="already has a curve 'airl\\+qp'"):
        frontier.register_curve(frontier.curves()[2])


def test_the_grid_has_a_registered_method_and_its_filter(registered):
    built = grid.build_grid(profiles.PROFILES["smoke"], ["racecar-8"], ["airl+slow"], [1])
    (slow,) = [n for n in built if n.kind == "airl+slow"]
    assert slow.config["slow"] == {"margin": 0.5, "scale": 0.25}  # its config's defaults
    assert [d.kind for d in slow.deps] == ["airl", "barrier"]
    assert slow.cost == 0.3 and slow.artefact(study_cache()) is None


def test_a_trained_method_of_ones_own_builds_on_the_methods_it_needs(registered):
    """A method of its own kind of run: here, the CBFIRL stage at w = 3 on AIRL's run."""

    def stage(scope, runs):
        config = dataclasses.replace(scope.train.cbfirl, weight=3.0)
        return nodes.stage_node(scope.evaluation, config, runs["airl"], scope.barrier)

    register_method(TrainedMethod("cbfirl-w3", "CBFIRL w=3", build=stage))
    register_method(FilteredMethod("cbfirl-w3+slow", "CBFIRL w=3+slow", "cbfirl-w3", "slow"))
    built = grid.build_grid(profiles.PROFILES["smoke"], ["racecar-8"], ["cbfirl-w3+slow"], [1])
    kinds = ["data", "barrier", "airl", "cbfirl-w3", "cbfirl-w3+slow"]
    assert [n.kind for n in built] == kinds
    trained, filtered = built[-2:]
    assert trained.spec.cbfirl.weight == 3.0 and filtered.deps[0] is trained
    assert trained.cost == 1.0 and trained.artefact(study_cache()).name == "checkpoint.pt"
    # a run of its own: not the ablation's CBFIRL run at w = 3, which another study may hold
    ablation_run = nodes.stage_node(trained.spec.evaluation, trained.spec.cbfirl, *trained.deps)
    assert ablation_run.kind == "cbfirl" and ablation_run.key != trained.key


def test_a_stage_registered_in_one_call_is_a_method_and_its_filtered_one(registered):
    register_stage(SLOWED)
    assert [methods.METHODS[m].needs for m in ("slowed", "airl+slowed")] == [("airl",), ("slowed",)]
    built = grid.build_grid(profiles.PROFILES["smoke"], ["racecar-8"], ["airl+slowed"], [1])
    assert [n.kind for n in built] == ["data", "barrier", "airl", "slowed", "airl+slowed"]
    run, filtered = built[-2:]
    # at w = 0 (it has no derivative loss) and without the QP filter's config, which it
    # does not read: it differs from the w = 0 control by its name and hooks alone
    assert run.spec.method == "slowed" and run.spec.cbfirl.weight == 0 and run.spec.filter is None
    assert filtered.spec.filter == "slow" and filtered.deps[0] is run
    assert "airl+slowed" in {c.name for c in frontier.curves()}
    with pytest.raises(ValueError, match="exists already"):
        register_stage(SLOWED)


@pytest.mark.slow
def test_smoke_ablation_and_frontier_run_a_registered_method(registered, tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    register_stage(SLOWED)
    args = ["--profile", "smoke", "--jobs", "1", "--quiet"]
    out = tmp_path / "ablation"
    assert ablation.main([*args, "--envs", "racecar-8", "--methods", "airl+qp,airl+slow,"
                          "airl+slowed", "--no-figures", "--out", str(out)]) == 0  # fmt: skip
    rows = list(csv.DictReader((out / "results/ablation.csv").open()))
    slow = [r for r in rows if r["method"] == "airl+slow"]
    assert len(slow) == 1 and float(slow[0]["mean_intervention"]) >= 0
    assert {"slowed", "airl+slowed"} <= {r["method"] for r in rows}
    table = (out / "results/ablation.md").read_text()
    assert "AIRL+slow" in table and "slowed policy" in table and "AIRL+slowed" in table
    out = tmp_path / "frontier"
    assert frontier.main([*args, "--out", str(out)]) == 0
    points = list(csv.DictReader((out / "results/frontier.csv").open()))
    for curve in ("airl+slow", "airl+slowed"):
        assert {float(r["value"]) for r in points if r["curve"] == curve} == {0.25, 1.0}
    assert "AIRL+slowed" in (out / "results/frontier.md").read_text()
