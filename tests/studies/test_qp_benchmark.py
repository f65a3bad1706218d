import csv

import pytest
import torch

from cbfirl.barrier import Barrier, save_barrier
from cbfirl.envs import make_env
from studies import qp_benchmark


@pytest.fixture()
def barrier_path(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "b.pt"
    save_barrier(Barrier(make_env("racecar-8").system), path, env="racecar-8")
    return path


def test_small_run_writes_csv_and_table(barrier_path, tmp_path, capsys):
    out, table = tmp_path / "r.csv", tmp_path / "t.tex"
    args = [
        "--env",
        "racecar-8",
        "--barrier",
        str(barrier_path),
        "--episodes",
        "2",
        "--backends",
        "osqp",
        "qpsolvers:daqp",
        "goldfarb-idnani",
        "--steps",
        "30",
        "--out",
        str(out),
        "--table",
        str(table),
    ]
    assert qp_benchmark.main(args) == 0
    rows = list(csv.DictReader(out.open()))
    configurations = {"osqp", "qpsolvers:daqp", "cvxpy", "goldfarb-idnani"}
    assert {r["backend"] for r in rows} == configurations | {"goldfarb-idnani + torch"}
    reference = next(float(r["total_us"]) for r in rows if r["backend"] == "cvxpy")
    for r in rows:
        assert float(r["max_dev"]) <= 1e-5  # every configuration agrees with the reference
        parts = sum(float(r[k]) for k in ("lie_us", "build_us", "solve_us"))
        assert float(r["total_us"]) == pytest.approx(parts, rel=1e-6)  # the time's split
        # the speedup is the reference's time over the row's, as its header says
        assert float(r["speedup"]) == pytest.approx(reference / float(r["total_us"]), rel=1e-6)
    totals = [float(r["total_us"]) for r in rows]
    assert totals == sorted(totals)  # fastest first
    text = table.read_text()
    assert "\\toprule" in text and "\\textbf{" in text and "daqp" in text


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--backends", "gurobi"], "installed: goldfarb-idnani, daqp, osqp"),
        (["--env", "boat"], "valid: racecar-8"),
        (["--episodes", "0"], "--episodes and --steps must be positive"),
        (["--max-constraints", "x"], "invalid positive integer value"),
        (["--max-constraints", "-1"], "invalid positive integer value: '-1'"),
        (["--seed", str(2**70)], "invalid seed"),
    ],
)
def test_bad_input(barrier_path, extra, message, capsys, exit_code):
    assert exit_code(qp_benchmark.main, ["--barrier", str(barrier_path), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_barrier_of_another_env(barrier_path, capsys):
    assert qp_benchmark.main(["--env", "racecar-16", "--barrier", str(barrier_path)]) == 2
    assert "trained on racecar-8" in capsys.readouterr().err


def test_states_of_a_filtered_evaluation(barrier_path, tmp_path):
    out, table = tmp_path / "r.csv", tmp_path / "t.tex"
    args = ["--env", "racecar-8", "--barrier", str(barrier_path), "--episodes", "3"]
    args += ["--policy", "expert", "--filtered", "--steps", "20", "--backends", "goldfarb-idnani"]
    assert qp_benchmark.main([*args, "--out", str(out), "--table", str(table)]) == 0
    rows = {r["backend"]: r for r in csv.DictReader(out.open())}
    assert set(rows) == {"cvxpy", "goldfarb-idnani", "goldfarb-idnani + torch"}
    assert all(float(r["max_dev"]) <= 1e-5 for r in rows.values())
