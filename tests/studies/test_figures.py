from types import SimpleNamespace

import torch
from matplotlib.figure import Figure

from cbfirl.barrier import Barrier
from cbfirl.envs import make_env
from cbfirl.rollout import initial_states, rollout
from studies import figures


def test_contact_starts_are_the_contacts_the_env_counts():
    env = make_env("racecar-8", num_envs=32)
    r = rollout(env, env.system.nominal, initial_states("racecar-8", 32, 0), record=True)
    radius = env.setting.collision_radius
    assert r.contacts.sum() > 0  # the nominal controller collides in about half the episodes
    for i in range(32):
        starts = figures.contact_starts(env.system, r.states[:, i], radius)
        assert len(starts) == int(r.contacts[i])
        for t, k in starts:  # the agent and obstacle k are in contact at step t, not before
            pos = env.system.positions(r.states[t - 1 : t + 1, i])
            gap = (pos[:, 0] - pos[:, k]).norm(dim=-1)
            assert gap[1] < radius <= gap[0]


def test_the_legend_says_contacts_and_outcome_in_words():
    one = SimpleNamespace(contacts=torch.tensor([1]), success=torch.tensor([True]))
    two = SimpleNamespace(contacts=torch.tensor([2]), success=torch.tensor([False]))
    assert figures._outcome("AIRL", one) == "AIRL: 1 contact, goal reached"
    assert figures._outcome("AIRL+QP", two) == "AIRL+QP: 2 contacts, goal missed"


def test_a_map_names_its_axes_after_the_robots_position():
    env = make_env("quadrotor-16")
    env.reset()
    ax = Figure().subplots()
    figures.barrier_heatmap(ax, "quadrotor-16", Barrier(env.system), env.state[:1], resolution=4)
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x", "z")  # the planar quadrotor flies in x-z
