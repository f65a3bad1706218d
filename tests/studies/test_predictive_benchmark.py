import csv

import pytest

from solvers.predictive_filter import PARTS
from studies import predictive_benchmark


def test_small_run_times_both_filters_on_the_same_states(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "r.csv"
    args = ["--profile", "smoke", "--envs", "racecar-8", "--alphas", "2", "10", "--episodes",
            "4", "--steps", "6", "--repeats", "2", "--out", str(out), "--quiet"]  # fmt: skip
    assert predictive_benchmark.main(args) == 0
    rows = list(csv.DictReader(out.open()))
    assert [(r["env"], float(r["alpha"])) for r in rows] == [
        ("racecar-8", 2.0),
        ("racecar-8", 10.0),
    ]
    for r in rows:
        qp, predictive = float(r["qp_us"]), float(r["predictive_us"])
        assert float(r["ratio"]) == pytest.approx(predictive / qp)
        # the parts split the predictive filter's time (a median of two runs is their mean)
        assert sum(float(r[f"{p}_us"]) for p in PARTS) == pytest.approx(predictive, rel=1e-6)
        assert 0 <= float(r["refined"]) <= 1 and int(r["steps"]) == 6
    printed = capsys.readouterr().out
    assert "| env | alpha | QP | predictive | ratio | refined |" in printed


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
