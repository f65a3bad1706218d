import json

import pytest
import torch

from cbfirl.barrier import Barrier, load_barrier, satisfaction, save_barrier
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import make_env
from solvers import inspect as inspect_cli

SMALL = DataConfig(env="racecar-8", episodes=8, heldout_episodes=4, num_states=128)


@pytest.fixture()
def small_data(tmp_path, monkeypatch):
    # a small dataset stands in for the default one, so the test stays fast
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(inspect_cli, "DataConfig", lambda env: SMALL)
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
    assert report["counterexample_search"]["starts"] == 3
    # the rates, recomputed here with torch autograd instead of CasADi
    data = load_or_generate(SMALL)
    barrier = load_barrier(small_data)[0].double()
    safe, danger = data.safe_heldout.double(), data.dangerous_heldout.double()
    rates = satisfaction(barrier, safe, danger)
    assert report["heldout"]["r1_safe"] == rates["r1_safe"]
    assert report["heldout"]["r2_dangerous"] == rates["r2_dangerous"]
    system, alpha = make_env("racecar-8").system, report["alpha"]
    x = safe.clone().requires_grad_(True)
    hk = barrier(x)
    nearest = hk.detach().argmin(1)
    h = hk.gather(1, nearest[:, None]).squeeze(1)
    (grad,) = torch.autograd.grad(h.sum(), x)
    with torch.no_grad():
        lfh = (grad * system.f(safe)).sum(-1)
        lgh = torch.einsum("bx,bxu->bu", grad, system.g(safe))
        u_max = torch.as_tensor(system.robot.u_max, dtype=torch.float64)
        margin = lfh + lgh.abs() @ u_max + alpha * h
    expected = (margin >= 0).double().mean().item()
    assert report["heldout"]["r3_admissible_rate"] == pytest.approx(expected, abs=1.5 / len(safe))


@pytest.mark.parametrize(
    "args,message",
    [
        (["--env", "boat"], "valid: racecar-8"),
        (["--env", "racecar-8", "--policy", "magic"], "unknown policy"),
        (["--env", "racecar-8", "--starts", "0"], "positive"),
        (["--env", "racecar-8", "--alpha", "-1"], "--alpha must be positive"),
        (["--env", "racecar-8", "--alpha", "nan"], "invalid finite float value"),
        (["--env", "racecar-8", "--episodes", "x"], "invalid int value"),
    ],
)
def test_bad_input(args, message, capsys, exit_code):
    assert exit_code(inspect_cli.main, args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_missing_barrier(small_data, tmp_path, capsys):
    assert inspect_cli.main(["--env", "racecar-8", "--barrier", str(tmp_path / "no.pt")]) == 2
    assert "cannot load barrier" in capsys.readouterr().err
