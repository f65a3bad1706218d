import pytest
import torch

from cbfirl.envs import make_env
from cbfirl.policies import policy_factory
from cbfirl.rollout import Rollout, evaluate, initial_states, rollout, summarize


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


def test_rollout_counts_what_the_env_reports():
    env = make_env("racecar-8", num_envs=20)
    x0 = initial_states("racecar-8", 20, seed=2)
    r = rollout(env, env.system.nominal, x0, record=True)
    assert r.states.shape == (env.horizon + 1, 20, env.system.nx)
    assert r.actions.shape == (env.horizon, 20, env.system.nu)
    torch.testing.assert_close(r.states[0], x0)
    # replay the recorded actions and count contacts and successes step by step
    env.reset(state=x0)
    contacts, success = torch.zeros(20, dtype=torch.long), torch.zeros(20, dtype=torch.bool)
    for u in r.actions:
        *_, info = env.step(u)
        contacts += info["contacts"]
        success |= info["success"]
    assert torch.equal(contacts, r.contacts)
    assert torch.equal(success, r.success)
    assert torch.equal(r.collided, contacts > 0)
