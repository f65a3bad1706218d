import pytest
import torch

from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import make_env
from cbfirl.expert import Expert
from cbfirl.policies import policy_factory
from cbfirl.rollout import (
    Rollout,
    evaluate,
    evaluate_scenarios,
    initial_states,
    rollout,
    summarize,
)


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


def test_the_paper_counts_one_event_per_contiguous_contact_with_any_obstacle():
    env = make_env("racecar-16", num_envs=200)
    x0 = initial_states("racecar-16", 200, seed=3)
    r = rollout(env, env.system.nominal, x0, record=True)  # the nominal policy collides
    env.reset(state=x0)
    expected = torch.zeros(200, dtype=torch.long)
    before = torch.zeros(200, dtype=torch.bool)
    for u in r.actions:
        *_, info = env.step(u)
        expected += info["collision"] & ~before & ~info["success"]
        before = info["collision"]
    assert torch.equal(r.paper_contacts, expected)
    assert r.paper_contacts.sum() > 0
    # one event may span contacts with several obstacles: never more than ours
    assert (r.paper_contacts <= r.contacts).all() and (r.paper_contacts < r.contacts).any()


def test_the_paper_protocol_replays_the_demonstrations_obstacles(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    config = DataConfig(env="racecar-8", episodes=6, heldout_episodes=2, num_states=64)
    data = load_or_generate(config)
    scenarios = data.scenarios
    assert scenarios.shape == (6, make_env("racecar-8").system.nx)
    env = make_env("racecar-8", num_envs=6)
    r = rollout(env, Expert.for_env(env, config=config.shield), scenarios, record=True)
    demo = data.states.reshape(6, env.horizon, -1).transpose(0, 1)  # [T, E, nx]
    nb = env.system.body_dim
    assert torch.equal(r.states[:-1, :, nb:], demo[:, :, nb:])  # the obstacles, bit for bit
    torch.testing.assert_close(r.states[:-1], demo)  # and the expert itself


def test_the_paper_protocol_draws_scenarios_and_actions_from_its_seed(tmp_path):
    pool = initial_states("racecar-8", 12, seed=9)
    make = policy_factory("nominal")
    a, ra = evaluate_scenarios("racecar-8", make, pool, episodes=40, seed=1)
    b, rb = evaluate_scenarios("racecar-8", make, pool, episodes=40, seed=1)
    c, _ = evaluate_scenarios("racecar-8", make, pool, episodes=40, seed=2)
    assert a == b and torch.equal(ra.paper_contacts, rb.paper_contacts) and a.episodes == 40
    assert a != c
