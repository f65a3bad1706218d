import dataclasses
import json
import os
import subprocess
import sys

import pytest
import torch

from cbfirl import airl, io
from cbfirl.train import PROFILES as TRAIN_PROFILES
from studies import runner
from studies.grid import build_grid
from studies.methods import METHODS
from studies.profiles import StudyProfile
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
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "corrupted or truncated" in err[0]  # said once, not per check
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


def test_a_command_leaves_the_signal_handler_and_thread_hook_as_it_found_them():
    import signal
    import threading

    before = signal.getsignal(signal.SIGTERM), threading.excepthook
    inside = []

    def body():
        inside.append((signal.getsignal(signal.SIGTERM), threading.excepthook))
        raise KeyboardInterrupt  # a stopped study, as Ctrl-C or kill stops one

    assert runner.interruptible(body) == 130
    assert inside[0][0] is not before[0] and inside[0][1] is not before[1]
    assert (signal.getsignal(signal.SIGTERM), threading.excepthook) == before
    assert runner.interruptible(lambda: 0) == 0
    assert (signal.getsignal(signal.SIGTERM), threading.excepthook) == before


def test_a_node_given_without_its_deps_runs_them_first_instead_of_waiting_for_ever(
    tmp_path, monkeypatch
):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    nodes = build_grid(TINY, ["racecar-8"], ["airl"], [1])
    (airl_run,) = [n for n in nodes if n.kind == "airl"]
    assert runner.with_deps([airl_run]) == [*airl_run.deps[0].deps, *airl_run.deps, airl_run]
    calls = []
    real = runner.execute

    def counting(node, cache, inputs):
        calls.append(node.kind)
        return real(node, cache, inputs)

    monkeypatch.setattr(runner, "execute", counting)
    results, _ = run_grid([airl_run], study_cache(), None, progress=False)
    assert calls == ["data", "airl"] and airl_run in results
