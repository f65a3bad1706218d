import dataclasses
import json
import os
import subprocess
import sys

import pytest
import torch

from cbfirl import airl, io
from cbfirl.cli import Parser
from cbfirl.config import UsageError
from cbfirl.train import PROFILES as TRAIN_PROFILES
from solvers.predictive_filter import PredictiveConfig
from solvers.qp_filter import FilterConfig
from studies import runner
from studies.command import parse_seeds
from studies.grid import add_study_arguments, build_grid, study_from_args
from studies.methods import METHODS, filtered_methods, with_prerequisites
from studies.nodes import COST, ENV_COST, airl_node, data_node, run_evaluation
from studies.profiles import PROFILES, StudyProfile
from studies.runner import run_grid, study_cache

TINY = StudyProfile(train_profile="smoke", seeds=1, episodes=10, bootstrap=200)


def test_interrupted_study_loses_and_repeats_no_finished_run(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    nodes = build_grid(TINY, ["racecar-8"], list(METHODS), [1])
    real, calls = runner.execute, []

    def killed_after_four(node, cache, inputs):
        if len(calls) == 4:
            raise KeyboardInterrupt  # the study is killed during its fifth run
        calls.append(node)
        return real(node, cache, inputs)

    monkeypatch.setattr(runner, "execute", killed_after_four)
    with pytest.raises(KeyboardInterrupt):
        run_grid(nodes, tmp_path / "cache", None, progress=False)
    first = list(calls)
    assert len(first) == 4

    def counting(node, cache, inputs):
        calls.append(node)
        return real(node, cache, inputs)

    monkeypatch.setattr(runner, "execute", counting)
    results, ran = run_grid(nodes, tmp_path / "cache", None, progress=False)
    assert set(results) == set(nodes)
    assert set(ran).isdisjoint(first)  # nothing finished before the kill ran again
    assert len(calls) == len(nodes)  # every node ran exactly once over both attempts


def test_config_change_gets_a_new_cache_key():
    a = build_grid(TINY, ["racecar-8"], ["airl"], [1])
    b = build_grid(
        StudyProfile(train_profile="smoke", seeds=1, episodes=11), ["racecar-8"], ["airl"], [1]
    )
    keys = {n.kind: n.key for n in a}
    assert {n.kind: n.key for n in b}["airl"] != keys["airl"]  # evaluation changed
    assert {n.kind: n.key for n in b}["barrier"] == keys["barrier"]  # the barrier did not
    assert len({n.key for n in a}) == len(a)


def test_filter_settings_change_only_the_filtered_runs_keys():
    a = build_grid(TINY, ["racecar-8"], list(METHODS), [1])
    softer = StudyProfile(
        train_profile="smoke", seeds=1, episodes=10, filter=FilterConfig(slack_weight=10.0)
    )
    b = build_grid(softer, ["racecar-8"], list(METHODS), [1])
    # the runs behind the QP filter, and the run that trains with it in its loop
    filtered = {m: METHODS[m].filter for m in filtered_methods()}
    predictive = {m for m, name in filtered.items() if name == "predictive"}
    reached = {*filtered, "qp-loop"} - predictive
    for x, y in zip(a, b, strict=True):
        assert (x.key == y.key) == (x.kind not in reached), x.kind
    # the predictive filter's settings reach its runs alone
    c = build_grid(dataclasses.replace(TINY, predictive=PredictiveConfig(horizon=5)), ["racecar-8"],
                   list(METHODS), [1])  # fmt: skip
    for x, y in zip(a, c, strict=True):
        assert (x.key == y.key) == (x.kind not in predictive), x.kind


def test_study_flags_set_the_profile():
    parser = Parser(prog="study")
    add_study_arguments(parser)
    args = parser.parse_args(
        ["--profile", "smoke", "--filter.alpha", "10", "--episodes", "7", "--seeds", "2,5"]
    )
    profile, envs, seeds = study_from_args(args)
    assert profile.filter.alpha == 10.0 and profile.episodes == 7
    assert profile.train_profile == "smoke"  # the rest is the smoke profile's
    assert envs == ["racecar-8", "racecar-16", "drone-32"] and seeds == [2, 5]


@pytest.mark.parametrize(("text", "seeds"), [("3", [1, 2, 3]), ("2,7", [2, 7]), ("1", [1])])
def test_parse_seeds(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["0", "-2", "1,1", "x", "1,,2"])
def test_parse_seeds_rejects(text):
    with pytest.raises(UsageError, match="--seeds"):
        parse_seeds(text)


def test_a_filtered_method_brings_the_run_it_filters():
    assert with_prerequisites(["cbfirl+qp"]) == ["airl", "cbfirl", "cbfirl+qp"]
    nodes = build_grid(TINY, ["racecar-8"], ["cbfirl+qp"], [1])
    kinds = {n.kind: n for n in nodes}
    assert set(kinds) == {"data", "barrier", "airl", "cbfirl", "cbfirl+qp"}
    assert {d.kind for d in kinds["cbfirl+qp"].deps} == {"cbfirl", "barrier"}
    assert kinds["cbfirl"] in kinds["cbfirl+qp"].deps


def _grid_once(tmp_path, monkeypatch, methods):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    nodes = build_grid(TINY, ["racecar-8"], methods, [1])
    results, ran = run_grid(nodes, study_cache(), None, progress=False)
    assert set(ran) == set(nodes)
    return {n.kind: n for n in nodes}, results


@pytest.mark.slow
def test_a_damaged_barrier_is_rebuilt_and_what_is_built_on_it_kept(tmp_path, monkeypatch, capsys):
    nodes, first = _grid_once(tmp_path, monkeypatch, ["airl+qp"])
    path = nodes["barrier"].artefact(study_cache())
    path.write_bytes(path.read_bytes()[:-64])  # truncated
    capsys.readouterr()
    results, ran = run_grid(list(nodes.values()), study_cache(), None, progress=False)
    assert ran == [nodes["barrier"]]
    assert "corrupted or truncated" in capsys.readouterr().err
    # retraining is deterministic: the same bytes, so the filtered run built on them holds
    assert results[nodes["barrier"]]["digest"] == first[nodes["barrier"]]["digest"]


@pytest.mark.slow
def test_an_input_with_other_content_invalidates_every_run_built_on_it(tmp_path, monkeypatch):
    nodes, first = _grid_once(tmp_path, monkeypatch, ["cbfirl", "airl+qp"])
    # the dataset replaced by another, soundly sealed one (as a changed generator would)
    path = nodes["data"].artefact(study_cache())
    data = torch.load(path, weights_only=True)
    data["actions"] = data["actions"].flip(0)
    io.save_atomic(data, path, seal=True)
    results, ran = run_grid(list(nodes.values()), study_cache(), None, progress=False)
    assert set(ran) == set(nodes.values())  # the data node records the new digest; all redone
    assert results[nodes["data"]]["digest"] == io.check_seal(path) != first[nodes["data"]]["digest"]
    for kind in ("barrier", "airl", "cbfirl", "airl+qp"):
        assert results[nodes[kind]]["inputs"] != first[nodes[kind]]["inputs"], kind
    metrics = nodes["airl"].folder(study_cache()) / "metrics.jsonl"
    rows = [json.loads(r)["stage_iteration"] for r in metrics.read_text().splitlines()]
    assert rows == list(range(1, len(rows) + 1))  # redone from scratch, not resumed


@pytest.mark.slow
def test_two_studies_on_one_cache_do_each_run_once(tmp_path):
    env = {**os.environ, "CBFIRL_CACHE": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    args = ["--profile", "smoke", "--envs", "racecar-8", "--methods", "airl,cbfirl,airl+qp"]
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "studies.ablation",
                *args,
                "--out",
                str(tmp_path / f"o{i}"),
                "--quiet",
                "--no-figures",
                "--jobs",
                "1",
            ],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    ran = [
        json.loads((tmp_path / f"o{i}/results/ablation.json").read_text())["runs_executed_now"]
        for i in range(2)
    ]
    assert sum(ran) == 5  # data, barrier, airl, cbfirl, airl+qp: each built once
    for metrics in (tmp_path / "cache/ablation/racecar-8").glob("*/metrics.jsonl"):
        rows = [json.loads(r)["stage_iteration"] for r in metrics.read_text().splitlines()]
        assert rows == list(range(1, len(rows) + 1)), metrics  # no doubled rows
    tables = [(tmp_path / f"o{i}/results/ablation.csv").read_bytes() for i in range(2)]
    assert tables[0] == tables[1]


@pytest.mark.slow
def test_a_study_killed_in_a_cbfirl_run_resumes_it_exactly(tmp_path, monkeypatch, same_checkpoint):

    smoke = TRAIN_PROFILES["smoke"]
    # 12 CBFIRL iterations: a checkpoint at 10, the kill at 11
    longer = dataclasses.replace(smoke, cbfirl=dataclasses.replace(smoke.cbfirl, iterations=12))
    monkeypatch.setitem(TRAIN_PROFILES, "longer", longer)
    profile = dataclasses.replace(TINY, train_profile="longer")
    nodes = build_grid(profile, ["racecar-8"], ["cbfirl"], [1])
    cbfirl = next(n for n in nodes if n.kind == "cbfirl")
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    monkeypatch.setenv("CBFIRL_CACHE", str(whole))
    run_grid(nodes, study_cache(), None, progress=False)

    monkeypatch.setenv("CBFIRL_CACHE", str(killed))
    real, calls = airl.iterate, []

    def killed_at_eleven(*args, **kwargs):
        if args[5] is not None:  # a CBFIRL iteration (it has a derivative-loss term)
            calls.append(1)
            if len(calls) == 11:
                raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(airl, "iterate", killed_at_eleven)
    with pytest.raises(KeyboardInterrupt):
        run_grid(nodes, study_cache(), None, progress=False)
    folder = cbfirl.folder(study_cache())
    assert io.load_checkpoint(folder / "checkpoint.pt", "policy")["stage_iteration"] == 10
    monkeypatch.setattr(airl, "iterate", real)
    run_grid(nodes, study_cache(), None, progress=False)
    a, b = (cbfirl.folder(root / "ablation") for root in (whole, killed))
    rows = [
        [
            {k: v for k, v in json.loads(r).items() if not k.endswith("_seconds")}
            for r in (f / "metrics.jsonl").read_text().splitlines()
        ]
        for f in (a, b)
    ]
    assert rows[0] == rows[1] and len(rows[0]) == 12
    same_checkpoint(
        io.load_checkpoint(a / "checkpoint.pt", "policy"),
        io.load_checkpoint(b / "checkpoint.pt", "policy"),
    )
    ra, rb = (json.loads((f / "result.json").read_text()) for f in (a, b))
    # the same values, though not the same bytes: a resumed run's tensors were loaded
    # from its checkpoint, and torch.save lays out loaded storages otherwise
    timing = {"digest", "seconds", "train_seconds"}
    assert {k: v for k, v in ra.items() if k not in timing} == {
        k: v for k, v in rb.items() if k not in timing
    }


def test_a_nodes_cost_is_its_profiles_and_envs():
    def airl_on(name):
        profile = PROFILES[name]
        budgets = TRAIN_PROFILES[profile.train_profile]
        data = data_node(profile, "drone-32")
        return airl_node(run_evaluation(profile), budgets.airl, data, 1)

    assert airl_on("paper").cost == COST["paper"]["airl"] * ENV_COST["drone-32"]
    assert airl_on("smoke").cost == COST["smoke"]["airl"] * ENV_COST["drone-32"]
    # every kind the ablation's grid makes has a cost of its own, on every profile
    for name, prof in PROFILES.items():
        kinds = {n.kind for n in build_grid(prof, ["racecar-8"], list(METHODS), [1])}
        assert kinds <= set(COST[prof.train_profile]), name
