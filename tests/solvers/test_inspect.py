import json

import pytest
import torch

from cbfirl.barrier import Barrier, save_barrier
from cbfirl.data import DataConfig
from cbfirl.envs import make_env
from solvers import inspect as inspect_cli


@pytest.fixture()
def small_data(tmp_path, monkeypatch):
    # a small dataset stands in for the default one, so the test stays fast
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    small = DataConfig(env="racecar-8", episodes=8, heldout_episodes=4, num_states=128)
    monkeypatch.setattr("cbfirl.data.DataConfig", lambda env: small)
    torch.manual_seed(0)
    env = make_env("racecar-8")
    path = tmp_path / "b.pt"
    save_barrier(Barrier(env.system), path, env="racecar-8")
    return path


def test_report(small_data, capsys):
    args = [
        "--env",
        "racecar-8",
        "--barrier",
        str(small_data),
        "--episodes",
        "4",
        "--starts",
        "3",
        "--json",
    ]
    assert inspect_cli.main(args) == 0
    report = json.loads(capsys.readouterr().out)
    assert "a.vx" in report["dynamics"]["agent_f"]
    # velocities reach L_g h; the goals move obstacles, so they reach L_f h only
    assert "agent.vx" in report["depends_on"]["Lgh"]
    assert "obstacle.goal_x" in report["depends_on"]["Lfh"]
    assert "obstacle.goal_x" not in report["depends_on"]["Lgh"]
    assert "agent.goal_x" not in report["depends_on"]["Lfh"]
    for key in ("r1_safe", "r2_dangerous", "r3_admissible_rate"):
        assert 0.0 <= report["heldout"][key] <= 1.0
    assert report["counterexample_search"]["starts"] == 3


@pytest.mark.parametrize(
    "args,message",
    [
        (["--env", "boat"], "valid: racecar-8"),
        (["--env", "racecar-8", "--policy", "magic"], "unknown policy"),
        (["--env", "racecar-8", "--starts", "0"], "positive"),
    ],
)
def test_bad_input(args, message, capsys):
    assert inspect_cli.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_missing_barrier(small_data, tmp_path, capsys):
    assert inspect_cli.main(["--env", "racecar-8", "--barrier", str(tmp_path / "no.pt")]) == 2
    assert "cannot load barrier" in capsys.readouterr().err
