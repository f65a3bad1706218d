import dataclasses
import json

import numpy as np
import pytest
import torch

from cbfirl import data, io
from cbfirl.data import DataConfig, cache_path, exports, generate, load_or_generate, sets
from cbfirl.envs import make_env, obstacle_distances

SMALL = DataConfig(env="racecar-8", episodes=6, heldout_episodes=3, num_states=128, seed=3)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return load_or_generate(SMALL, tmp_path_factory.mktemp("cache"))


def test_shapes_and_boundaries(dataset):
    env = make_env("racecar-8")
    m = 6 * env.horizon
    assert dataset.obs.shape == (m, env.obs_dim)
    assert dataset.actions.shape == (m, env.system.nu)
    assert dataset.states.shape == dataset.next_states.shape == (m, env.system.nx)
    assert dataset.episode.tolist() == [i // env.horizon for i in range(m)]
    assert dataset.horizon == env.horizon
    # consecutive rows of an episode chain: next state of step t is the state of step t + 1
    same = dataset.episode[1:] == dataset.episode[:-1]
    torch.testing.assert_close(dataset.next_states[:-1][same], dataset.states[1:][same])
    for name in ("safe", "dangerous", "safe_heldout", "dangerous_heldout"):
        assert getattr(dataset, name).shape == (128, env.system.nx)


def test_transitions_follow_the_dynamics(dataset):
    system = make_env("racecar-8").system
    torch.testing.assert_close(system.step(dataset.states, dataset.actions), dataset.next_states)


def test_dangerous_states_are_contacts_or_approaching(dataset):
    env = make_env("racecar-8")
    system, r = env.system, env.setting.collision_radius
    for x in (dataset.dangerous, dataset.dangerous_heldout):
        dist = obstacle_distances(system, x)
        z = system.bodies(x)
        rel_p = z[:, 1:, :2] - z[:, :1, :2]
        rel_v = z[:, 1:, 2:4] - z[:, :1, 2:4]
        # time to contact at constant relative velocity, per obstacle
        a = (rel_v**2).sum(-1)
        b = 2 * (rel_p * rel_v).sum(-1)
        c = (rel_p**2).sum(-1) - r**2
        disc = b**2 - 4 * a * c
        ttc = torch.where(disc >= 0, (-b - disc.clamp(min=0).sqrt()) / (2 * a), torch.inf)
        soon = (ttc >= -1e-5) & (
            ttc <= SMALL.approach_time + 1e-4
        )  # offsets at r sit on the boundary
        assert ((dist < r) | soon).any(-1).all()


def test_safe_states_come_from_demonstrations(dataset):
    system = make_env("racecar-8").system
    assert (
        obstacle_distances(system, dataset.safe) > make_env("racecar-8").setting.collision_radius
    ).all()
    rows = {tuple(r) for r in dataset.states.tolist()}
    assert all(tuple(r) in rows for r in dataset.safe.tolist())


def test_cache_hit_does_not_regenerate(dataset, tmp_path, monkeypatch):
    path = cache_path(SMALL, tmp_path)
    first = load_or_generate(SMALL, tmp_path)
    assert path.exists()

    def boom(config):
        raise AssertionError("regenerated despite the cache")

    monkeypatch.setattr(sets, "generate", boom)  # what load_or_generate calls
    again = load_or_generate(SMALL, tmp_path)
    torch.testing.assert_close(again.dangerous, first.dangerous)
    torch.testing.assert_close(first.obs, dataset.obs)  # same config, same data


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_a_damaged_cached_dataset_is_regenerated_with_a_notice(damage, tmp_path, capsys):
    path = cache_path(SMALL, tmp_path)
    first = load_or_generate(SMALL, tmp_path)
    digest = io.check_seal(path)
    content = bytearray(path.read_bytes())
    if damage == "flip":
        content[len(content) // 3 : len(content) // 3 + 256] = bytes(256)
    else:
        content = content[: len(content) // 2]
    path.write_bytes(bytes(content))
    capsys.readouterr()
    again = load_or_generate(SMALL, tmp_path)
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "(corrupted or truncated); regenerating it" in err
    assert io.check_seal(path) == digest  # generation is deterministic: the same bytes
    torch.testing.assert_close(again.obs, first.obs)


def test_key_depends_on_config():
    assert SMALL.key() != dataclasses.replace(SMALL, seed=4).key()
    assert SMALL.key() == dataclasses.replace(SMALL).key()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--envs", "boat"], "unknown env 'boat'"),
        (["--episodes", "0"], "--episodes must be positive"),
        (["--seed", "-1"], "--seed must be an integer in [0, 2^32 - 1]"),
        (["--seed", str(2**70)], "--seed must be an integer in [0, 2^32 - 1]"),
        (["--episodes", "1000000000"], "GB of memory; this machine has"),
        (["--shield.horizon-s", "0"], "--shield.horizon-s must be positive"),
        (["--approach-time", "inf"], "invalid finite float value"),
        (["--shield.obstacle-acceleration", "3"],
         "--shield.obstacle-acceleration is read only with --shield.obstacle-model bounded"),
        (["--envs", "racecar-8:clearance=10"], "clearance=10 can never be met"),
        (["--envs", "racecar-8:min_agent_travel=10"], "min_agent_travel=10 can never be met"),
    ],
)  # fmt: skip
def test_cli_bad_input_is_one_line_exit_2(args, message, tmp_path, capsys, exit_code):
    assert exit_code(data.main, [*args, "--cache-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not any(tmp_path.iterdir())  # nothing generated


def test_cli_reports_a_generated_dataset(tmp_path, capsys):
    args = ["--envs", "racecar-8", "--episodes", "3", "--heldout-episodes", "2"]
    assert data.main([*args, "--num-states", "16", "--cache-dir", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert "racecar-8: 300 transitions, generated" in out
    # the expert's rollouts report their progress, a whole line each in a log
    assert "racecar-8: 100% 100/100" in err and "\r" not in err
    quiet = [*args, "--num-states", "17", "--cache-dir", str(tmp_path), "--quiet"]
    assert data.main(quiet) == 0
    assert capsys.readouterr().err == ""


def test_demonstrations_exported_episode_by_episode_round_trip(dataset, tmp_path, capsys):
    data.export_npz(dataset, tmp_path / "d.npz")
    back = data.load_npz(tmp_path / "d.npz")
    env = make_env("racecar-8")
    e, t = 6, env.horizon
    assert back["observations"].shape == (e, t + 1, env.obs_dim)
    assert back["actions"].shape == (e, t, env.system.nu)
    # the same transitions, bit for bit: (s_t, a_t, s_t+1) of every episode and step
    np.testing.assert_array_equal(back["observations"][:, :-1].reshape(e * t, -1), dataset.obs)
    np.testing.assert_array_equal(back["observations"][:, 1:].reshape(e * t, -1), dataset.next_obs)
    np.testing.assert_array_equal(back["states"][:, 1:].reshape(e * t, -1), dataset.next_states)
    np.testing.assert_array_equal(back["actions"].reshape(e * t, -1), dataset.actions)
    assert not back["terminations"].any() and back["truncations"][:, -1].all()
    assert back["truncations"].sum() == e
    assert json.loads(str(back["config"]))["episodes"] == 6


def test_cli_exports(tmp_path, capsys, exit_code):
    args = ["--envs", "racecar-8", "--episodes", "3", "--heldout-episodes", "2"]
    args += ["--num-states", "16", "--cache-dir", str(tmp_path / "c")]
    assert data.main([*args, "--export", "npz", "--export-dir", str(tmp_path / "x")]) == 0
    assert data.load_npz(tmp_path / "x" / "racecar-8.npz")["actions"].shape[0] == 3
    assert data.main([*args, "--export", "minari", "--export-dir", str(tmp_path / "m")]) == 0
    assert "cbfirl/racecar-8/expert-v0" in capsys.readouterr().out
    assert data.load_minari("racecar-8", root=tmp_path / "m")["actions"].shape[0] == 3
    assert exit_code(data.main, [*args, "--export-dir", str(tmp_path / "y")]) == 2
    assert "--export npz or minari" in capsys.readouterr().err


def test_demonstrations_round_trip_through_minari(dataset, tmp_path):
    pytest.importorskip("minari")
    exported = data.export_minari(dataset, root=tmp_path)
    assert exported.total_episodes == 6
    again = data.export_minari(dataset, root=tmp_path)  # an export replaces the earlier one
    assert again.total_episodes == 6
    back, mine = data.load_minari("racecar-8", root=tmp_path), dataset.episodes()
    assert back.keys() == mine.keys()
    for k in mine:  # the same transitions and full states, bit for bit
        np.testing.assert_array_equal(back[k], mine[k])
        assert back[k].dtype == mine[k].dtype, k
    with exports._minari_root(tmp_path):
        import minari

        env = minari.load_dataset("cbfirl/racecar-8/expert-v0").recover_environment()
    assert env.observation_space.shape == mine["observations"].shape[2:]


@pytest.mark.parametrize("case", ["npz-folder", "minari-file", "minari-unwritable", "home"])
def test_cli_export_targets_checked_before_any_work(case, tmp_path, monkeypatch, capsys, exit_code):
    pytest.importorskip("minari")
    args = ["--envs", "racecar-8", "--episodes", "3", "--cache-dir", str(tmp_path / "c")]
    out = tmp_path / "x"
    if case == "npz-folder":
        (out / "racecar-8.npz").mkdir(parents=True)
        args += ["--export", "npz", "--export-dir", str(out)]
        message = f"--export-dir: {out / 'racecar-8.npz'} is a folder, not a file"
    elif case == "minari-file":
        (out / "cbfirl").mkdir(parents=True)
        (out / "cbfirl" / "racecar-8").write_text("")
        args += ["--export", "minari", "--export-dir", str(out)]
        message = f"but {out / 'cbfirl' / 'racecar-8'} is a file"
    elif case == "minari-unwritable":  # /proc refuses new folders, to root too
        monkeypatch.setenv("MINARI_DATASETS_PATH", "/proc/cbfirl-datasets")
        args += ["--export", "minari"]
        message = "the Minari datasets folder /proc/cbfirl-datasets is not writable"
    else:
        monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
        monkeypatch.setenv("HOME", "/proc/no-home")
        args += ["--export", "minari"]
        message = "the Minari datasets folder /proc/no-home/.minari/datasets is not writable"
    assert exit_code(data.main, args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "c").exists() or not any((tmp_path / "c").iterdir())  # no work


def test_an_expert_that_collides_in_its_demonstrations_is_a_loud_warning(capsys):
    from cbfirl.expert import ShieldConfig

    weak = ShieldConfig(margin=0.0, horizon_s=0.2)  # a shield that sees too little ahead
    env = "racecar-8:behaviour=pursuit:pursuers=1"
    data = generate(
        DataConfig(env=env, episodes=20, heldout_episodes=5, num_states=64, shield=weak)
    )
    collided = data.metadata["expert_collided_episodes"]
    err = capsys.readouterr().err
    assert collided > 0 and f"the expert collided in {collided} of its 25 episodes" in err
    assert "--shield.margin wider" in err
    generate(DataConfig(env="racecar-8", episodes=10, heldout_episodes=5, num_states=64))
    assert "collided" not in capsys.readouterr().err  # the built-in expert's are safe
