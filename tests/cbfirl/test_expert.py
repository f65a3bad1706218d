import pytest
import torch

from cbfirl.envs import make_env
from cbfirl.expert import Expert, ShieldConfig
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


@pytest.mark.parametrize("name", ["racecar-8", "unicycle-8", "drone-32"])
def test_the_oracle_free_shields_use_no_obstacle_goal(name):
    env = make_env(name, num_envs=64, seed=3)
    env.reset()
    for _ in range(10):
        env.step(env.system.nominal(env.state))
    x = env.state
    z = env.system.bodies(x).clone()
    n = env.system.robot.n
    z[:, 1:, n:] += torch.rand(z[:, 1:, n:].shape, generator=torch.Generator().manual_seed(0))
    moved = z.reshape(x.shape)
    for model in ("constant-velocity", "bounded"):
        expert = Expert.for_env(env, config=ShieldConfig(obstacle_model=model))
        u = expert(x)
        assert (u - env.system.nominal(x)).abs().max() > 1e-3  # the shield acts somewhere
        torch.testing.assert_close(expert(moved), u, rtol=0, atol=0)
    known = Expert.for_env(env)
    assert (known(x) - known(moved)).abs().max() > 1e-3


def test_the_bounded_shield_keeps_clear_of_the_tube():
    env = make_env("racecar-8", num_envs=1)
    expert = Expert.for_env(env, config=ShieldConfig(obstacle_model="bounded"))
    dt = env.system.dt
    # radius a t^2 / 2 after each predicted step, a the agent's own input bound
    torch.testing.assert_close(expert.tube[:3], torch.tensor([1.0, 4.0, 9.0]) * dt**2)
    assert ShieldConfig().obstacle_model == "known"
    assert (Expert.for_env(env).tube == 0).all()
