import pytest
import torch

from cbfirl.envs import make_env
from cbfirl.expert import Expert
from cbfirl.policies import policy_factory
from cbfirl.rollout import evaluate


@pytest.mark.parametrize("name,episodes", [("racecar-8", 40), ("racecar-16", 40), ("drone-32", 10)])
def test_expert_is_safe_and_reaches_the_goal(name, episodes):
    m = evaluate(name, policy_factory("expert"), episodes=episodes, seed=123)
    assert m.collisions_per_episode == 0.0
    assert m.success_rate >= 0.9


@pytest.mark.parametrize("name", ["unicycle-8", "unicycle-16", "quadrotor-16"])
def test_expert_is_collision_free_on_the_nonlinear_robots(name):
    # it reaches fewer goals than on the linear robots (0.76-0.90 over 500 episodes, the
    # README's calibration): its held manoeuvres find fewer ways round parked obstacles
    expert = evaluate(name, policy_factory("expert"), episodes=100, seed=123)
    nominal = evaluate(name, policy_factory("nominal"), episodes=100, seed=123)
    assert expert.collisions_per_episode == 0.0 and expert.success_rate >= 0.7
    assert nominal.collision_rate >= 0.3


def test_nominal_collides_where_expert_does_not():
    nominal = evaluate("racecar-16", policy_factory("nominal"), episodes=40, seed=123)
    expert = evaluate("racecar-16", policy_factory("expert"), episodes=40, seed=123)
    assert nominal.collision_rate >= 0.3
    assert expert.collision_rate == 0.0


def test_expert_keeps_nominal_when_it_is_safe():
    env = make_env("racecar-8", num_envs=1)
    env.reset()
    z = env.system.bodies(env.state)
    z[0, 1:, :2] = 5.0  # every obstacle far away
    z[0, 1:, 4:] = 5.0
    expert = Expert.for_env(env)
    torch.testing.assert_close(expert(env.state), env.system.nominal(env.state))


def test_expert_inputs_within_bounds():
    env = make_env("racecar-16", num_envs=64, seed=5)
    env.reset()
    expert = Expert.for_env(env)
    for _ in range(20):
        u = expert(env.state)
        assert (u.abs() <= env.system.u_max + 1e-6).all()
        env.step(u)
