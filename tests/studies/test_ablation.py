import json

import numpy as np
import pandas as pd
import pytest

from studies import ablation
from studies.episodes import read_episodes
from studies.methods import METHODS, FilteredMethod
from studies.profiles import PROFILES, StudyProfile

TINY = StudyProfile(train_profile="smoke", seeds=1, episodes=10, bootstrap=200)
OUTPUTS = ("results/ablation.csv", "results/ablation.episodes.csv.gz", "paper/tables/ablation.tex",
           "paper/tables/ablation_ci.tex")  # fmt: skip


@pytest.fixture()
def tiny(monkeypatch, tmp_path):
    monkeypatch.setitem(PROFILES, "tiny", TINY)

    def study(name, *extra):
        monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / f"cache-{name}"))
        out = tmp_path / f"out-{name}"
        args = ["--profile", "tiny", "--envs", "racecar-8", "--out", str(out), "--quiet"]
        assert ablation.main([*args, *extra]) == 0
        return out

    return study


@pytest.mark.slow
def test_study_writes_every_output_and_reruns_from_cache(tiny, capsys, nothing_runs):
    out = tiny("a", "--jobs", "1")
    for name in (*OUTPUTS, "results/ablation.json"):
        assert (out / name).stat().st_size > 0
    for name in ("barrier_heatmap", "environments"):
        assert (out / "paper/figures" / f"{name}.pdf").exists()
        assert (out / "paper/figures" / f"{name}.png").exists()
    rows = (out / "results/ablation.csv").read_text().splitlines()
    assert rows[0].startswith("env,method,seed,success_rate")
    methods = list(METHODS)
    assert [r.split(",")[1] for r in rows[1:]] == methods
    # Table 1 is the paper's (and the filter's); the w = 0 control is in the others
    assert "w=0" not in (out / "paper/tables/ablation.tex").read_text()
    assert "CBFIRL w=0" in (out / "paper/tables/ablation_ci.tex").read_text()
    meta = json.loads((out / "results/ablation.json").read_text())
    assert meta["profile"] == "tiny" and len(meta["git_commit"]) in (40, 7)
    assert {"torch", "casadi", "qpsolvers"} <= set(meta["versions"])
    assert meta["runs_executed_now"] == 2 + len(METHODS)  # data, barrier, the methods
    assert "AIRL+QP" in capsys.readouterr().out  # the terminal table
    # every run's rates are its episodes' means, from the committed per-episode table
    episodes = read_episodes(out / "results/ablation.episodes.csv.gz")
    runs = pd.read_csv(out / "results/ablation.csv")
    means = episodes.groupby(["env", "method", "seed"], sort=False)[["success", "contacts"]].mean()
    assert list(means.index) == list(zip(runs.env, runs.method, runs.seed, strict=True))
    assert np.allclose(means.success, runs.success_rate, atol=1e-6)
    assert np.allclose(means.contacts, runs.collisions_per_episode, atol=1e-6)

    nothing_runs()  # a finished study only re-renders
    again = tiny("a", "--jobs", "1", "--no-figures")
    for name in OUTPUTS:
        assert (again / name).read_bytes() == (out / name).read_bytes()


@pytest.mark.slow
def test_same_seeds_give_identical_outputs_serial_parallel_and_dask(tiny):
    from distributed import LocalCluster

    serial = tiny("serial", "--jobs", "1", "--no-figures")
    parallel = tiny("parallel", "--jobs", "2", "--no-figures")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False) as cluster:
        dask = tiny("dask", "--scheduler", cluster.scheduler_address, "--no-figures")
    for name in OUTPUTS:
        reference = (serial / name).read_bytes()
        assert (parallel / name).read_bytes() == reference, name
        assert (dask / name).read_bytes() == reference, name


@pytest.mark.slow
def test_reported_episodes_evaluate_every_run_again_without_training_it_again(tiny, nothing_runs):
    tiny("plain", "--jobs", "1", "--no-figures")
    filtered = [m for m in METHODS if isinstance(METHODS[m], FilteredMethod)]
    nothing_runs(allow=("evaluation", *filtered))  # evaluations only: no training again
    out = tiny("plain", "--jobs", "1", "--no-figures", "--report-episodes", "16")
    episodes = read_episodes(out / "results/ablation.episodes.csv.gz")
    assert set(episodes.groupby(["method", "seed"]).scenario.nunique()) == {16}
    assert "16 evaluation scenarios" in (out / "paper/tables/ablation_ci.tex").read_text()
    assert "--episodes 16" in (out / "results/ablation.md").read_text()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--envs", "mars"], "unknown env 'mars'"),
        (["--methods", "ppo"], "unknown method 'ppo'"),
        (["--seeds", "0"], "--seeds"),
        (["--seeds", "a,b"], "--seeds"),
        (["--profile", "huge"], "unknown profile"),
        (["--jobs", "0"], "--jobs"),
        (["--episodes", "0"], "--episodes must be positive"),
        (["--filter.alpha", "nan"], "invalid finite float value"),
        (["--filter.qp-backend", "gurobi"], "--filter.qp-backend 'gurobi' unknown"),
        (["--train-profile", "huge"], "--train-profile must be one of paper, smoke"),
        (["--no-such-flag"], "unrecognized arguments"),
        (["--scheduler", "tcp://127.0.0.1:9"], "cannot reach dask scheduler"),
        (["--methods", "airl,cbfirl", "--predictive.horizon", "3"],
         "--predictive.horizon is read only by airl+predictive, which --methods does not run"),
        (["--methods", "airl+predictive", "--filter.alpha", "3"],
         "--filter.alpha is read only by airl+qp, cbfirl+qp, airl+qp-loop"),
        (["--seeds", "1000000000"], "--seeds takes at most 10000 seeds"),
        (["--seeds", f"1,{2**70}"], "each at most 2^32 - 1"),
        (["--episodes", "1000000000"], "GB of memory; this machine has"),
        (["--report-episodes", "1000000000"], "GB of memory; this machine has"),
        (["--report-episodes", "0"], "--report-episodes must be positive"),
        (["--eval-seed", str(2**70)], "--eval-seed must be an integer in [0, 2^32 - 1]"),
        (["--predictive.alpha", "20"], "--predictive.alpha must be at most 1 / dt = 10, got 20"),
        (["--predictive.horizon", "2000"], "GB of memory; this machine has"),
        (["--predictive.horizon", "0"], "--predictive.horizon must be positive"),
        (
            ["--envs", "drone-32", "--predictive.max-constraints", "100000",
             "--predictive.horizon", "200"],
            "(32 condition rows per step, 100 states at once) would need about",
        ),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(
    args, message, tmp_path, monkeypatch, capsys, exit_code
):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    assert exit_code(ablation.main, [*args, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and message in err and "\n" not in err
    assert not out.exists() and not (tmp_path / "cache").exists()


@pytest.mark.slow
def test_killed_study_restarts_without_losing_or_repeating_runs(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    env = {**os.environ, "CBFIRL_CACHE": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "studies.ablation", "--profile", "smoke", "--envs", "racecar-8"]
    cmd += ["--methods", "airl", "--seeds", "4", "--jobs", "2", "--no-figures", "--quiet"]
    cmd += ["--out", str(tmp_path)]  # 5 runs ready after data, 2 workers: some wait queued
    study = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    results = tmp_path / "cache" / "ablation" / "racecar-8"
    deadline = time.time() + 120
    while not list(results.glob("data-*/result.json")) and time.time() < deadline:
        time.sleep(0.05)
    study.send_signal(signal.SIGTERM)
    assert study.wait(timeout=60) == 128 + signal.SIGTERM
    assert b"Traceback" not in study.stderr.read()  # the queued runs are cancelled quietly
    finished = {p: p.stat().st_mtime_ns for p in results.glob("*/result.json")}
    assert finished  # the data run had finished before the kill
    assert not (tmp_path / "results").exists()  # no half-written outputs
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    for path, mtime in finished.items():
        assert path.stat().st_mtime_ns == mtime  # not run again
    assert len(list(results.glob("*/result.json"))) == 6  # data, barrier, 4 airl
    rows = (tmp_path / "results/ablation.csv").read_text().splitlines()
    assert len(rows) == 5
