import json

import pytest
import torch

from cbfirl.envs import make_env
from cbfirl.evaluate import Rollout, evaluate, main, policy_factory, summarize


def test_summarize_counts():
    r = Rollout(
        success=torch.tensor([True, False, True, True]),
        collided=torch.tensor([False, True, True, False]),
        contacts=torch.tensor([0, 3, 1, 0]),
        steps_to_goal=torch.tensor([10, -1, 30, 20]),
        dt=0.1,
    )
    m = summarize(r)
    assert m.success_rate == 0.75
    assert m.collision_rate == 0.5
    assert m.collisions_per_episode == 1.0
    assert m.mean_time_to_goal == pytest.approx(2.0)


def test_episodes_do_not_depend_on_batch_size():
    a = evaluate("racecar-8", policy_factory("nominal"), episodes=30, seed=4, batch_size=30)
    b = evaluate("racecar-8", policy_factory("nominal"), episodes=30, seed=4, batch_size=7)
    assert a == b


def test_cli_json(capsys):
    assert main(["--env", "racecar-8", "--policy", "nominal", "--episodes", "20", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 20
    assert set(out) >= {"success_rate", "collision_rate", "collisions_per_episode"}


@pytest.mark.parametrize(
    "args,message",
    [
        (["--env", "boat-3", "--policy", "nominal"], "valid: racecar-8, racecar-16, drone-32"),
        (["--env", "racecar-8", "--policy", "magic"], "unknown policy"),
        (["--env", "racecar-8", "--policy", "nominal", "--seed", "-1"], "non-negative"),
        (["--env", "racecar-8", "--policy", "nominal", "--episodes", "0"], "positive"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(args, message, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_obstacles_still_move_while_the_agent_crosses():
    env = make_env("racecar-8", num_envs=100, seed=0)
    env.reset()
    sys = env.system
    speeds = []
    for _ in range(30):  # the first 3 s; the agent needs ~2.7 s to reach its goal
        env.step(sys.nominal(env.state))
        speeds.append(sys.bodies(env.state)[:, 1:, 2:4].norm(dim=-1).mean())
    assert min(speeds[10:]) > 0.05


def test_cli_filter_needs_a_valid_barrier(tmp_path, capsys):
    assert main(["--env", "racecar-8", "--policy", "nominal", "--filter", "qp"]) == 2
    assert "--barrier" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    args = ["--env", "racecar-8", "--policy", "nominal", "--filter", "qp", "--barrier", str(bad)]
    assert main(args) == 2
    assert "cannot load barrier" in capsys.readouterr().err
    assert main([*args, "--slack-weight", "0"]) == 2
    assert "must be positive" in capsys.readouterr().err


def test_cli_filter_reports_filter_statistics(tmp_path, capsys):
    from cbfirl.barrier import Barrier, save_barrier

    torch.manual_seed(0)
    path = tmp_path / "b.pt"
    save_barrier(Barrier(make_env("racecar-8").system), path, env="racecar-8")
    args = [
        "--env",
        "racecar-8",
        "--policy",
        "nominal",
        "--filter",
        "qp",
        "--barrier",
        str(path),
        "--episodes",
        "3",
        "--json",
    ]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert 0.0 <= out["infeasible_fraction"] <= 1.0
    assert out["filter_us_per_step"] > 0
