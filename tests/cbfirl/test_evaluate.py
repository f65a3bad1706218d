import json

import pytest
import torch

from cbfirl.barrier import Barrier, save_barrier
from cbfirl.envs import make_env
from cbfirl.evaluate import main


@pytest.fixture
def barrier_path(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "b.pt"
    save_barrier(Barrier(make_env("racecar-8").system), path, env="racecar-8")
    return path


def test_cli_json(capsys):
    assert main(["--env", "racecar-8", "--policy", "nominal", "--episodes", "20", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 20
    assert set(out) >= {"success_rate", "collision_rate", "collisions_per_episode"}


BASE = ["--env", "racecar-8", "--policy", "nominal"]
QP = [*BASE, "--filter", "qp"]


def test_cli_barrier_of_other_layer_sizes(tmp_path, barrier_path, capsys):
    bad = torch.load(barrier_path, weights_only=True)
    torch.save({**bad, "hidden": [8, 8]}, tmp_path / "edited.pt")  # sizes its weights lack
    assert main([*BASE, "--filter", "qp", "--barrier", str(tmp_path / "edited.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert "do not fit the layer sizes it records" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("flt", ["qp", "predictive"])
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_cli_barrier_with_a_weight_that_is_not_finite(tmp_path, barrier_path, capsys, flt, value):
    ckpt = torch.load(barrier_path, weights_only=True)
    name = next(iter(ckpt["state_dict"]))
    ckpt["state_dict"][name].view(-1)[0] = value  # the filter would pass u_ref through
    torch.save(ckpt, tmp_path / "broken.pt")
    assert main([*BASE, "--filter", flt, "--barrier", str(tmp_path / "broken.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert f"its weight {name} is not finite" in err and len(err.splitlines()) == 1


def test_cli_paper_protocol(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    args = [*BASE, "--episodes", "30", "--protocol", "paper", "--data.episodes", "5"]
    assert main([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["protocol"] == "paper" and out["episodes"] == 30
    assert 0 <= out["paper_collisions_per_episode"] <= out["collisions_per_episode"]


@pytest.mark.parametrize(
    "args,message",
    [
        (["--env", "boat-3", "--policy", "nominal"], "valid: racecar-8, racecar-16, drone-32"),
        (["--env", "racecar-8", "--policy", "magic"], "unknown policy"),
        ([*BASE, "--seed", "-1"], "invalid seed"),
        ([*BASE, "--seed", str(2**64)], "invalid seed"),
        ([*BASE, "--episodes", "1000000000"], "GB of memory; this machine has"),
        ([*BASE, "--episodes", "0"], "positive"),
        ([*BASE, "--threads", "0"], "positive"),
        ([*BASE, "--episodes", "many"], "invalid int value"),
        ([*BASE, "--filter.alpha", "nan"], "invalid finite float value"),
        ([*QP, "--filter.alpha", "-1"], "--filter.alpha must be positive"),
        ([*QP, "--filter.qp-backend", "gurobi"], "installed: goldfarb-idnani, daqp, osqp, cvxpy"),
        ([*QP, "--filter.max-constraints", "0"], "--filter.max-constraints must be positive"),
        ([*BASE, "--filter.alpha", "2"], "--filter.alpha needs --filter qp"),
        ([*QP, "--predictive.horizon", "2"], "--predictive.horizon needs --filter predictive"),
        ([*BASE, "--filter", "mpc"], "invalid choice"),
        ([*BASE, "--no-such-flag"], "unrecognized arguments"),
        (
            [*BASE, "--filter", "predictive", "--predictive.alpha", "20"],
            "--predictive.alpha must be at most 1 / dt = 10, got 20",
        ),
        (
            [*BASE, "--filter", "predictive", "--predictive.horizon", "2000"],
            "--predictive.horizon 2000 (8 condition rows per step, 100 states at once) would "
            "need about",
        ),
        (
            [
                *BASE,
                "--filter",
                "predictive",
                "--predictive.max-constraints",
                "100000",
                "--predictive.horizon",
                "400",
                "--batch-size",
                "100000",
                "--episodes",
                "500",
            ],
            "GB of memory; this machine has",
        ),
        ([*BASE, "--filter", "predictive", "--predictive.horizon", "0"], "must be positive"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(args, message, capsys, exit_code):
    assert exit_code(main, args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_cli_filter_needs_a_valid_barrier(tmp_path, barrier_path, capsys):
    assert main([*BASE, "--filter", "qp"]) == 2
    assert "--filter qp needs --barrier" in capsys.readouterr().err
    assert main([*BASE, "--barrier", str(barrier_path)]) == 2
    assert "--barrier needs --filter (qp, predictive)" in capsys.readouterr().err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    args = [*BASE, "--filter", "qp", "--barrier", str(bad)]
    assert main(args) == 2
    assert "cannot load barrier" in capsys.readouterr().err
    assert main([*args, "--filter.slack-weight", "0"]) == 2
    assert "must be positive" in capsys.readouterr().err
    other = ["--env", "racecar-16", "--policy", "nominal", "--filter", "qp"]
    assert main([*other, "--barrier", str(barrier_path)]) == 2
    assert "trained on racecar-8, not racecar-16" in capsys.readouterr().err


def test_cli_filter_reports_filter_statistics(barrier_path, capsys):
    args = [*BASE, "--filter", "qp", "--barrier", str(barrier_path), "--episodes", "3", "--json"]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert 0.0 <= out["infeasible_fraction"] <= 1.0
    assert out["unsolved_fraction"] == 0.0
    assert out["filter_us_per_step"] > 0


def test_the_qp_filters_old_flags_still_work_with_a_notice(barrier_path, capsys):
    args = [*BASE, "--filter", "qp", "--barrier", str(barrier_path), "--episodes", "3", "--json"]
    assert main([*args, "--filter.alpha", "2", "--no-filter.compiled"]) == 0
    new = json.loads(capsys.readouterr().out)
    assert main([*args, "--alpha", "2", "--no-compiled"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out) == {**new, "filter_us_per_step": json.loads(out)["filter_us_per_step"]}
    assert "notice: --alpha is now --filter.alpha" in err
    assert "notice: --no-compiled is now --no-filter.compiled" in err
    assert main([*QP, "--alpha", "-1"]) == 2
    assert "error: --filter.alpha must be positive" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([*QP, "--filter.obstacle-model", "bounded", "--filter.obstacle-acceleration", "1e308"],
         "--filter.obstacle-acceleration must be a non-negative number up to 1e+06"),
        ([*QP, "--filter.obstacle-acceleration", "3"],
         "--filter.obstacle-acceleration is read only with --filter.obstacle-model bounded"),
        ([*BASE, "--filter", "predictive", "--predictive.obstacle-acceleration", "3"],
         "--predictive.obstacle-acceleration is read only with --predictive.obstacle-model"),
        ([*BASE, "--data.episodes", "3"], "--data.episodes is read only with --protocol paper"),
        ([*BASE, "--data.seed", "3"], "--data.seed is read only with --protocol paper"),
        ([*BASE, "--data.shield.margin", "3"], "is the expert's: for --policy expert or"),
        (["--env", "racecar-8", "--policy", "expert", "--data.shield.obstacle-acceleration", "3"],
         "--data.shield.obstacle-acceleration is read only with --data.shield.obstacle-model"),
    ],
)  # fmt: skip
def test_flags_that_would_be_ignored_are_refused(args, message, barrier_path, capsys, exit_code):
    if "--filter" in args:
        args = [*args, "--barrier", str(barrier_path)]
    assert exit_code(main, [*args, "--episodes", "2", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_the_experts_shield_flags_reach_the_expert(capsys):
    args = ["--env", "racecar-8", "--policy", "expert", "--episodes", "10", "--quiet", "--json"]
    runs = []
    for margin in ("0.5", "4.0"):
        assert main([*args, "--data.shield.margin", margin]) == 0
        runs.append(json.loads(capsys.readouterr().out))
    assert runs[0] != runs[1]  # a wider margin keeps the expert further away: other episodes


def test_a_filter_that_leaves_states_unsolved_says_so_last(barrier_path, capsys, monkeypatch):
    import dataclasses

    from cbfirl import evaluate as evaluate_cli

    real = evaluate_cli.evaluate_episodes

    def failing(*args, **kwargs):  # the filter's backend failing on half the states
        m, outcomes = real(*args, **kwargs)
        return dataclasses.replace(m, unsolved_fraction=0.5), outcomes

    monkeypatch.setattr(evaluate_cli, "evaluate_episodes", failing)
    args = [*QP, "--barrier", str(barrier_path), "--episodes", "2", "--quiet"]
    assert main(args) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("warning: racecar-8: the filter left 50.0% of states unsolved")
    assert main([*args, "--json"]) == 0
    out, err = capsys.readouterr()
    assert "unfiltered policy's results" in json.loads(out)["warning"]
    assert err.strip().splitlines()[-1].startswith("warning: racecar-8: the filter left 50.0%")
    monkeypatch.setattr(evaluate_cli, "evaluate_episodes", real)
    assert main([*args, "--json"]) == 0
    assert "warning" not in json.loads(capsys.readouterr().out)


def test_a_barrier_on_a_scene_of_another_collision_radius_is_refused(barrier_path, capsys):
    scene = "racecar-8:collision_radius=0.2"
    args = ["--env", scene, "--policy", "nominal", "--filter", "qp", "--barrier", str(barrier_path)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert f"at collision radius 0.07; {scene} has 0.2" in err and len(err.splitlines()) == 1
    args[1] = "racecar-8:behaviour=noisy"  # the radius its safe set is drawn about
    assert main([*args, "--episodes", "2", "--quiet"]) == 0
