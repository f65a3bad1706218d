import pytest
import torch

from cbfirl.barrier import Barrier
from cbfirl.envs import make_env
from cbfirl.expert import Expert
from cbfirl.nets import GaussianPolicy
from cbfirl.policies import FilteredPolicy, check_policy, observing, policy_factory
from cbfirl.rollout import evaluate
from solvers.config import UsageError
from solvers.qp.goldfarb_idnani import GoldfarbIdnaniBackend
from solvers.qp_filter import FilterConfig


def test_named_policies():
    env = make_env("racecar-8", num_envs=6)
    env.reset(seed=1)
    x = env.state
    torch.testing.assert_close(policy_factory("nominal")(env)(x), env.system.nominal(x))
    torch.testing.assert_close(policy_factory("expert")(env)(x), Expert.for_env(env)(x))


def test_with_a_barrier_the_policy_is_filtered_with_the_config():
    env = make_env("racecar-8", num_envs=5)
    env.reset(seed=2)
    torch.manual_seed(0)
    barrier = Barrier(env.system)
    config = FilterConfig(alpha=2.0, slack_weight=10.0)
    policy = policy_factory("nominal", barrier=barrier, filter_config=config)(env)
    assert isinstance(policy, FilteredPolicy)
    assert (policy.filter.alpha, policy.filter.slack_weight) == (2.0, 10.0)
    u = policy(env.state)
    assert u.shape == (5, env.system.nu)
    stats = policy.stats()
    assert stats["states"] == 5 and stats["seconds"] > 0
    default = policy_factory("nominal", barrier=barrier)(env)
    assert default.filter.alpha == FilterConfig.alpha  # the one default


def test_check_policy(tmp_path):
    check_policy("expert", "racecar-8")
    with pytest.raises(UsageError, match="unknown policy 'magic'"):
        check_policy("magic", "racecar-8")


def test_a_backend_failure_is_counted_and_warned(monkeypatch):
    real = GoldfarbIdnaniBackend.solve_batch

    def failing(self, batch):
        sol = real(self, batch)
        sol.found[::2] = False  # every other state: the backend gives up
        return sol

    monkeypatch.setattr(GoldfarbIdnaniBackend, "solve_batch", failing)
    torch.manual_seed(0)
    barrier = Barrier(make_env("racecar-8").system)
    make = policy_factory("nominal", barrier=barrier)
    with pytest.warns(RuntimeWarning, match="failed on 50.00% of the filtered states"):
        m = evaluate("racecar-8", make, episodes=4, seed=0)
    assert m.unsolved_fraction == pytest.approx(0.5)


def test_a_stochastic_learned_policy_samples_its_actions():
    env = make_env("racecar-8", num_envs=64)
    env.reset(seed=3)
    policy = GaussianPolicy(env.obs_dim, 2, u_max=env.system.u_max, hidden=(8,))
    mean = observing(policy, env)(env.state)
    torch.manual_seed(0)
    sampled = observing(policy, env, stochastic=True)(env.state)
    torch.manual_seed(0)
    again = observing(policy, env, stochastic=True)(env.state)
    assert torch.equal(sampled, again) and not torch.allclose(sampled, mean)
    torch.testing.assert_close(mean, policy.act(env.observe(env.state)))


def test_a_run_on_a_scene_of_other_num_observed_is_refused_before_work(tmp_path, capsys):
    from cbfirl import evaluate, train

    run = tmp_path / "run"
    args = ["--method", "airl", "--env", "racecar-8", "--profile", "smoke", "--quiet"]
    assert train.main([*args, "--airl.iterations", "1", "--out", str(run)]) == 0
    capsys.readouterr()
    for k in (4, 24):
        scene = f"racecar-8:num_obstacles=32:num_observed={k}"
        assert evaluate.main(["--env", scene, "--policy", str(run), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert f"observes num_observed=12 obstacles, as racecar-8 does; {scene} has {k}" in err
        assert len(err.splitlines()) == 1
        env = make_env(scene)
        policy = GaussianPolicy(make_env("racecar-8").obs_dim, 2, u_max=env.system.u_max)
        with pytest.raises(UsageError, match="cannot act on"):
            observing(policy, env)  # the library's own check, for any caller
