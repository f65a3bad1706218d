"""The reference stack's glue: run by ``make reference`` in .venv-reference, where
imitation and SB3 are installed; in the toolkit's own venv only the message is checked."""

import importlib.util

import numpy as np
import pytest

from cbfirl import data
from cbfirl.data import DataConfig, load_or_generate
from studies import reference

HAS_STACK = all(importlib.util.find_spec(m) for m in ("imitation", "stable_baselines3"))
needs_stack = pytest.mark.skipif(not HAS_STACK, reason="the reference stack: make reference")


@pytest.mark.skipif(HAS_STACK, reason="the stack is installed here")
def test_without_the_stack_one_line_names_the_command(capsys):
    assert reference.main(["--profile", "smoke"]) == 2
    err = capsys.readouterr().err.strip()
    assert "make reference" in err and len(err.splitlines()) == 1


@pytest.fixture
def dataset(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    return load_or_generate(DataConfig(env="racecar-8", episodes=3, heldout_episodes=2))


@needs_stack
def test_demonstrations_round_trip_through_imitation_trajectories(dataset):
    from imitation.data import rollout

    trajectories = data.to_trajectories(dataset)
    mine = dataset.episodes()
    assert len(trajectories) == 3
    for i, t in enumerate(trajectories):  # bit for bit, final observation included
        np.testing.assert_array_equal(t.obs, mine["observations"][i])
        np.testing.assert_array_equal(t.acts, mine["actions"][i])
        np.testing.assert_array_equal(
            np.stack([x["state"] for x in t.infos]), mine["states"][i, :-1]
        )
        assert not t.terminal
    flat = rollout.flatten_trajectories(trajectories)  # as imitation's trainers read them
    np.testing.assert_array_equal(flat.obs, dataset.obs.numpy())
    np.testing.assert_array_equal(flat.next_obs, dataset.next_obs.numpy())
    np.testing.assert_array_equal(flat.acts, dataset.actions.numpy())


@needs_stack
def test_the_vector_env_resets_every_episode_at_the_horizon_as_sb3_expects():
    venv = reference.batched_vec_env("racecar-8", 4, seed=0)
    obs = venv.reset()
    horizon = venv.batched.horizon
    for t in range(horizon):
        venv.step_async(np.zeros((4, 2), np.float32))
        nxt, reward, done, infos = venv.step_wait()
        assert reward.shape == (4,) and nxt.shape == obs.shape
        if t < horizon - 1:
            assert not done.any() and "terminal_observation" not in infos[0]
        obs_before_reset = nxt
    assert done.all()
    assert all(i["TimeLimit.truncated"] for i in infos)
    final = np.stack([i["terminal_observation"] for i in infos])
    assert not np.array_equal(final, obs_before_reset)  # the returned ones start new episodes
    assert venv.batched.t == 0
