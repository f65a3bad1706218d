"""The filter registry: the built-in filters, and a researcher's own registered from here."""

import json

import pytest
import torch

from cbfirl.barrier import Barrier, save_barrier
from cbfirl.envs import make_env
from cbfirl.evaluate import main as evaluate_main
from cbfirl.policies import policy_factory
from cbfirl.rollout import evaluate
from solvers import filters
from solvers.predictive_filter import PredictiveConfig, PredictiveFilter
from solvers.qp_filter import FilterConfig, SafetyFilter


def test_the_built_in_filters_are_registered():
    qp = filters.FilterSpec("qp", FilterConfig, SafetyFilter, "filter")
    assert filters.filter_named("qp") == qp
    spec = filters.filter_of(PredictiveConfig())
    assert (spec.name, spec.filter, spec.slot) == ("predictive", PredictiveFilter, "predictive")
    with pytest.raises(filters.UsageError, match="unknown filter 'mpc'; registered: qp, pred"):
        filters.filter_named("mpc")
    with pytest.raises(ValueError, match="already the config of filter 'qp'"):
        filters.register_filter("other-qp", FilterConfig, SafetyFilter)


def test_a_registered_filter_is_found_by_the_policies_and_the_command_line(
    slow_filter, tmp_path, capsys
):
    SlowConfig = slow_filter.config
    env = make_env("racecar-8")
    torch.manual_seed(0)
    barrier = Barrier(env.system)
    alone = evaluate("racecar-8", policy_factory("nominal"), episodes=4)
    make = policy_factory("nominal", barrier=barrier, filter_config=SlowConfig(margin=1e9))
    slowed = evaluate("racecar-8", make, episodes=4)
    # everywhere "near", so every input is scaled: slower to the goal, the filter intervening
    assert slowed.mean_intervention > 0
    assert slowed.mean_time_to_goal > alone.mean_time_to_goal or slowed.success_rate < 1
    path = tmp_path / "b.pt"
    save_barrier(barrier, path, env="racecar-8")
    args = ["--env", "racecar-8", "--policy", "nominal", "--episodes", "4", "--json"]
    args += ["--filter", "slow", "--barrier", str(path), "--slow.margin", "1e9"]
    assert evaluate_main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["filter"] == "slow" and out["mean_intervention"] == pytest.approx(
        slowed.mean_intervention
    )
    assert evaluate_main([*args, "--slow.scale", "-1"]) == 0  # its config checks nothing
    assert evaluate_main([*args[:-6], "--slow.margin", "1"]) == 2  # flags need the filter
    assert capsys.readouterr().err.strip().endswith("error: --slow.margin needs --filter slow")
