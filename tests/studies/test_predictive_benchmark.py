import csv

import pytest

from cbfirl.envs import make_env
from solvers.predictive_filter import PARTS
from studies import predictive_benchmark
from studies.profiles import PROFILES


def test_small_run_times_both_filters_on_the_same_states(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "r.csv"
    args = ["--profile", "smoke", "--envs", "racecar-8", "--alphas", "1", "10", "--episodes",
            "8", "--steps", "12", "--repeats", "2", "--out", str(out), "--quiet"]  # fmt: skip
    assert predictive_benchmark.main(args) == 0
    rows = list(csv.DictReader(out.open()))
    config = PROFILES["smoke"].predictive
    m = min(config.max_constraints, make_env("racecar-8").system.num_obstacles)
    assert [(r["env"], float(r["alpha"])) for r in rows] == [
        ("racecar-8", 1.0),
        ("racecar-8", 10.0),
    ]
    for r in rows:
        qp, predictive = float(r["qp_us"]), float(r["predictive_us"])
        assert float(r["ratio"]) == pytest.approx(predictive / qp)
        # the parts split the predictive filter's time (a median of two runs is their mean)
        assert sum(float(r[f"{p}_us"]) for p in PARTS) == pytest.approx(predictive, rel=1e-6)
        assert 0 <= float(r["refined"]) <= 1 and int(r["steps"]) == 12
        # the floor counts the SQP's work: every QP linearises one plan's N steps x M pairs
        qps, pairs = float(r["qps"]), float(r["gradient_pairs"])
        assert pairs == pytest.approx(qps * config.horizon * m)
        # DAQP's own time is inside the filter's solve, and the floor adds its two parts
        own = float(r["daqp_own_us"])
        assert 0 < own < float(r["solve_us"]) if qps else own == 0
        value, gradient = float(r["pair_value_us"]), float(r["pair_gradient_us"])
        pairs_us = pairs * gradient + float(r["value_pairs"]) * value
        assert 0 < value < gradient and float(r["barrier_floor_us"]) == pytest.approx(pairs_us)
        floor = float(r["barrier_floor_us"]) + float(r["daqp_own_us"])
        assert float(r["floor_us"]) == pytest.approx(floor)
        assert float(r["floor_ratio"]) == pytest.approx(floor / qp)
    assert float(rows[0]["qps"]) > 0  # alpha 1 plans on these states
    printed = capsys.readouterr().out
    assert "| env | alpha | QP | predictive | ratio | refined |" in printed
    assert "| barrier floor | DAQP own | floor | floor ratio |" in printed


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--envs", "boat"], "valid: racecar-8"),
        (["--envs", "racecar-8", "--alphas", "20"], "1 / dt = 10"),
        (["--envs", "racecar-8", "--alphas", "0"], "alpha must be positive"),
        (["--episodes", "0"], "positive integer"),
    ],
)
def test_bad_input(extra, message, tmp_path, capsys, exit_code):
    assert exit_code(predictive_benchmark.main, [*extra, "--out", str(tmp_path / "r.csv")]) == 2
    assert message in capsys.readouterr().err
