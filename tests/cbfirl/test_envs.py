import dataclasses
import math
import subprocess
import sys

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from cbfirl import envs
from cbfirl.envs import (
    BUILT_IN,
    ENV_NAMES,
    GYM_ID,
    GymVectorEnv,
    env_key,
    get_setting,
    make_env,
    obstacle_distances,
    register_setting,
    sample_episodes,
    variant,
)


@pytest.mark.parametrize("name", BUILT_IN)
def test_every_name_makes_its_setting(name):
    env = make_env(name, num_envs=2)
    assert env.setting.name == name
    assert env.system.num_obstacles == int(name.split("-")[1])
    assert len(GYM_ID) == len(ENV_NAMES)  # one gymnasium id per setting


@pytest.mark.parametrize("name", BUILT_IN)
def test_shapes(name):
    env = make_env(name, num_envs=4, seed=0)
    obs = env.reset()
    system = env.system
    assert obs.shape == (4, env.obs_dim)
    assert env.state.shape == (4, system.nx)
    assert system.g(env.state).shape == (4, system.nx, system.nu)
    obs, reward, term, trunc, info = env.step(torch.zeros(4, system.nu))
    assert obs.shape == (4, env.obs_dim) and reward.shape == (4,)
    assert term.dtype == trunc.dtype == torch.bool
    for key in ("collision", "success"):
        assert info[key].shape == (4,) and info[key].dtype == torch.bool


@pytest.mark.parametrize("name", BUILT_IN)
def test_same_seed_same_episodes(name):
    a = make_env(name, num_envs=3, seed=7).reset()
    b = make_env(name, num_envs=3, seed=7).reset()
    c = make_env(name, num_envs=3, seed=8).reset()
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


@pytest.mark.parametrize("name", BUILT_IN)
def test_initial_states_are_valid(name):
    env = make_env(name, num_envs=200, seed=1)
    env.reset()
    s = env.setting
    assert (obstacle_distances(env.system, env.state) >= s.start_separation).all()
    z = env.system.bodies(env.state)
    goals = z[..., env.system.robot.n :]
    assert ((goals[:, 1:] - goals[:, :1]).norm(dim=-1) >= s.clearance).all()


def _two_body_env(gap):
    env = make_env("racecar-8", num_envs=1)
    env.reset()
    x = env.state.clone()
    z = env.system.bodies(x)
    z[0, :, :4] = 0.0
    z[0, 1:, 0] = 5.0  # park every obstacle far away, at its goal
    z[0, 1:, 4] = 5.0
    z[0, 1:, 5] = 0.0
    z[0, 1, 0] = gap  # except obstacle 1, at rest at distance `gap` on the x axis
    z[0, 1, 4] = gap
    z[0, 0, 4:] = torch.tensor([0.0, 0.0])  # agent goal: where it is
    env.reset(state=x)
    return env


def test_collision_detected_at_the_radius():
    r = make_env("racecar-8").setting.collision_radius
    inside = _two_body_env(r - 1e-3)
    _, _, _, _, info = inside.step(torch.zeros(1, 2))
    assert info["collision"].item()
    outside = _two_body_env(r + 1e-3)
    _, _, _, _, info = outside.step(torch.zeros(1, 2))
    assert not info["collision"].item()


def test_contact_counted_once_per_contiguous_contact():
    r = make_env("racecar-8").setting.collision_radius
    env = _two_body_env(r - 1e-3)
    counts = [env.step(torch.zeros(1, 2))[4]["contacts"].item() for _ in range(5)]
    assert counts == [1, 0, 0, 0, 0]


def test_success_at_goal():
    env = _two_body_env(1.0)
    _, _, _, _, info = env.step(torch.zeros(1, 2))
    assert info["success"].item()


def test_truncated_at_horizon_and_step_after_raises():
    env = make_env("racecar-8", num_envs=2)
    env.reset()
    for t in range(env.horizon):
        _, _, term, trunc, _ = env.step(torch.zeros(2, 2))
        assert not term.any()
        assert trunc.all() == (t == env.horizon - 1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(torch.zeros(2, 2))


def test_observation_sorted_and_masked():
    env = make_env("racecar-16", num_envs=50, seed=3)
    obs = env.reset()
    n = env.system.robot.n
    slots = obs[:, n:].reshape(50, env.setting.num_observed, n + 1)
    mask = slots[..., -1]
    dist = slots[..., :2].norm(dim=-1)
    assert ((dist <= env.setting.observation_radius) | (mask == 0)).all()
    visible = torch.where(mask > 0, dist, torch.inf)
    assert (visible[:, 1:] >= visible[:, :-1]).all()


def _plain_rejection(system, setting, num, generator):
    # the sampling as first written: every episode checked again in every round
    d, n = system.robot.dim, system.num_bodies
    extent = torch.tensor([setting.map_size, setting.map_size, setting.map_height][:d])
    start = torch.rand(num, n, d, generator=generator) * extent
    offset = (2 * torch.rand(num, n, d, generator=generator) - 1) * setting.goal_offset
    goal = (start + offset).clamp(torch.zeros(d), extent)
    travel = torch.full((n,), setting.min_obstacle_travel)
    travel[0] = setting.min_agent_travel
    earlier = torch.ones(n, n, dtype=torch.bool).triu()
    while True:
        gap = (start[:, :, None] - start[:, None, :]).norm(dim=-1).masked_fill(earlier, math.inf)
        bad = ((goal - start).norm(dim=-1) < travel) | (
            gap.min(-1).values < setting.start_separation
        )
        bad[:, 1:] |= (goal[:, 1:] - goal[:, :1]).norm(dim=-1) < setting.clearance
        if not bad.any():
            return start, goal
        k = int(bad.sum())
        start[bad] = torch.rand(k, d, generator=generator) * extent
        offset = (2 * torch.rand(k, d, generator=generator) - 1) * setting.goal_offset
        goal[bad] = (start[bad] + offset).clamp(torch.zeros(d), extent)


@pytest.mark.parametrize("name", BUILT_IN)
def test_sampling_draws_the_episodes_of_the_plain_rejection_loop(name):
    # checking only the episodes still invalid is faster and must not change one draw
    env = make_env(name)
    for seed in (0, 5):
        x = sample_episodes(env.system, env.setting, 64, torch.Generator().manual_seed(seed))
        start, goal = _plain_rejection(
            env.system, env.setting, 64, torch.Generator().manual_seed(seed)
        )
        z = env.system.bodies(x)
        assert torch.equal(z[..., env.system.robot.pos], start)
        assert torch.equal(z[..., env.system.robot.n :], goal)


def test_unknown_env_names_the_valid_ones():
    with pytest.raises(ValueError, match="racecar-8, racecar-16, drone-32"):
        make_env("racecar-4")


def test_wrong_action_shape_raises():
    env = make_env("racecar-8", num_envs=2)
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        env.step(torch.zeros(2, 3))


def test_nan_action_raises_and_state_is_untouched():
    env = make_env("racecar-8", num_envs=2)
    env.reset()
    before = env.state.clone()
    with pytest.raises(ValueError, match="NaN"):
        env.step(torch.tensor([[0.0, float("nan")], [0.0, 0.0]]))
    torch.testing.assert_close(env.state, before)


def test_actions_are_clipped_to_bounds():
    env = make_env("racecar-8", num_envs=1)
    env.reset()
    x0 = env.state.clone()
    env.step(torch.tensor([[100.0, -100.0]]))
    dv = (env.state - x0)[0, 2:4] / env.system.dt
    torch.testing.assert_close(dv, torch.tensor([2.0, -2.0]))


@pytest.mark.parametrize("gym_id", [GYM_ID[name] for name in BUILT_IN])
def test_gymnasium_check_env(gym_id):
    env = gymnasium.make(gym_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32
    obs2, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, obs2)


def test_obstacles_still_move_while_the_agent_crosses():
    env = make_env("racecar-8", num_envs=100, seed=0)
    env.reset()
    system = env.system
    speeds = []
    for _ in range(30):  # the first 3 s; the agent needs ~2.7 s to reach its goal
        env.step(system.nominal(env.state))
        speeds.append(system.bodies(env.state)[:, 1:, 2:4].norm(dim=-1).mean())
    assert min(speeds[10:]) > 0.05


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.int64])
def test_any_real_action_dtype_steps_as_float32(dtype):
    env = make_env("racecar-8", num_envs=2, seed=1)
    env.reset()
    ref = make_env("racecar-8", num_envs=2, seed=1)
    ref.reset()
    obs, reward, *_ = env.step(torch.ones(2, 2, dtype=dtype))
    expected, *_ = ref.step(torch.ones(2, 2))
    assert obs.dtype == reward.dtype == env.state.dtype == torch.float32
    torch.testing.assert_close(obs, expected)


def test_a_non_finite_start_state_is_refused():
    env = make_env("racecar-8", num_envs=2)
    env.reset()
    state = env.state.clone()
    state[1, 0] = float("nan")
    with pytest.raises(ValueError, match="state contains NaN"):
        env.reset(state=state)


@pytest.mark.parametrize("seed", [-1, 2**32, 2**70, 1.5])
def test_a_seed_out_of_range_is_a_value_error(seed):
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\^32 - 1\]"):
        make_env("racecar-8", seed=seed)


def test_gymnasium_makes_an_env_in_a_fresh_interpreter():
    code = (
        "import sys, gymnasium; env = gymnasium.make('cbfirl.envs:cbfirl/Racecar16-v0'); "
        "obs, _ = env.reset(seed=0); print(obs.shape, 'cbfirl.envs' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["(64,)", "True"]


def test_importing_the_envs_loads_neither_casadi_nor_python_control():
    code = (
        "import sys, cbfirl.envs; "
        "print(sorted(m for m in ('casadi', 'control') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_make_vec_gives_the_batched_vector_env_and_autoresets():
    vec = gymnasium.make_vec(
        "cbfirl/Racecar16-v0", num_envs=8, vectorization_mode="vector_entry_point"
    )
    assert isinstance(vec.unwrapped, GymVectorEnv) and vec.num_envs == 8
    assert vec.observation_space.shape == (8, 64) and vec.action_space.shape == (8, 2)
    obs, _ = vec.reset(seed=3)
    ref = make_env("racecar-16", num_envs=8)
    expected = ref.reset(seed=3)
    np.testing.assert_array_equal(obs, expected.numpy())
    rng = np.random.default_rng(0)
    for t in range(ref.horizon):
        actions = rng.uniform(-1, 1, size=(8, 2)).astype(np.float32)
        obs, reward, terminated, truncated, info = vec.step(actions)
        ref_obs, ref_reward, _, ref_truncated, ref_info = ref.step(torch.as_tensor(actions))
        np.testing.assert_array_equal(obs, ref_obs.numpy())
        np.testing.assert_array_equal(reward, ref_reward.numpy())
        assert vec.observation_space.contains(obs) and not terminated.any()
        assert truncated.all() == (t == ref.horizon - 1) and truncated.dtype == bool
        assert set(info) == {"collision", "contacts", "success"}
        np.testing.assert_array_equal(info["collision"], ref_info["collision"].numpy())
    # next-step autoreset: actions ignored, new episodes, nothing ended, zero reward
    obs, reward, terminated, truncated, info = vec.step(np.zeros((8, 2), np.float32))
    assert not truncated.any() and not terminated.any() and (reward == 0).all() and info == {}
    assert not np.array_equal(obs, expected.numpy()) and vec.observation_space.contains(obs)
    obs2, *_ = vec.step(np.zeros((8, 2), np.float32))  # and the new episodes run on
    assert not np.array_equal(obs2, obs)


def test_the_vector_env_is_reproducible_through_its_autoresets():
    def episodes(seed):
        vec = GymVectorEnv("racecar-8", num_envs=4)
        vec.reset(seed=seed)
        zeros = np.zeros((4, 2), np.float32)
        return [vec.step(zeros)[0] for _ in range(2 * make_env("racecar-8").horizon + 1)]

    a, b, c = episodes(1), episodes(1), episodes(2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


@pytest.fixture
def restore_settings():
    """The settings' registry (and gymnasium ids) as they were, after the test."""
    from cbfirl import envs

    before, ids = dict(envs.SETTINGS), dict(envs.GYM_ID)
    yield envs
    envs.SETTINGS.clear()
    envs.SETTINGS.update(before)
    envs.GYM_ID.clear()
    envs.GYM_ID.update(ids)


def test_a_registered_setting_is_checked_and_keyed_by_its_definition(restore_settings):
    from dataclasses import replace

    envs = restore_settings
    assert envs.env_key("racecar-8") == "racecar-8"  # what the committed caches hold
    longer = replace(envs.get_setting("racecar-8"), name="racecar-8-long", horizon=200)
    envs.register_setting(longer)
    assert "racecar-8-long" in envs.ENV_NAMES and envs.make_env(longer).setting == longer
    key = envs.env_key("racecar-8-long")
    assert key["setting"]["horizon"] == 200 and "source" in key
    # a built-in name a plugin redefines is keyed by its new definition, not its name
    envs.register_setting(replace(envs.get_setting("racecar-8"), horizon=50), replace=True)
    assert envs.env_key("racecar-8") != "racecar-8"
    with pytest.raises(ValueError, match="already registered"):
        envs.register_setting(replace(longer, horizon=300))
    with pytest.raises(ValueError, match="robot 'boat' is not registered"):
        envs.register_setting(replace(longer, name="boat-8", robot="boat"))
    with pytest.raises(ValueError, match="num_obstacles must be a positive integer"):
        envs.register_setting(replace(longer, name="empty", num_obstacles=0))


def _run(name, steps, *, num_envs=200, seed=3, act=None):
    """The states [steps + 1, B, nx] of ``name`` under the nominal agent (or ``act``)."""
    env = make_env(name, num_envs=num_envs, seed=seed)
    env.reset()
    states = [env.state]
    for _ in range(steps):
        env.step(env.system.nominal(env.state) if act is None else act(env))
        states.append(env.state)
    return env, torch.stack(states)


def test_goal_switches_are_counted_and_come_at_the_stated_rate():
    env, states = _run("racecar-8:behaviour=goal-switching:goal_switches=2", 100)
    n = env.system.robot.n
    goals = env.system.bodies(states)[..., 1:, n:]
    changed = (goals[1:] != goals[:-1]).any(-1).sum((0, 2))  # per episode
    torch.testing.assert_close(changed, env.motion.goal_switches)
    per_obstacle = env.motion.goal_switches.float().mean() / 8
    assert 1.7 <= per_obstacle <= 2.1  # 2 asked; a goal by the agent's is not taken
    # new goals stay in the map and off the agent's goal
    assert (goals >= 0).all() and (goals <= env.setting.map_size).all()
    agent_goal = env.system.bodies(states)[..., :1, n:]
    fresh = (goals[1:] != goals[:-1]).any(-1)
    assert ((goals[1:] - agent_goal[1:]).norm(dim=-1)[fresh] >= env.setting.clearance).all()
    # under training's behaviour no goal moves
    _, still = _run("racecar-8", 100)
    fixed = env.system.bodies(still)[..., 1:, n:]
    assert (fixed == fixed[0]).all()


def test_pursuers_close_in_on_the_agent_within_the_input_bound():
    def rest(env):  # the agent holds still, so that the closing is the pursuers' own
        return torch.zeros(env.num_envs, env.system.nu)

    env, chased = _run("racecar-8:behaviour=pursuit:pursuers=0.25", 20, act=rest)
    _, calm = _run("racecar-8", 20, act=rest)
    assert env.motion.pursuers == 2
    gap = env.system.positions(chased)[..., 1:, :] - env.system.positions(chased)[..., :1, :]
    still = env.system.positions(calm)[..., 1:, :] - env.system.positions(calm)[..., :1, :]
    d, d_calm = gap.norm(dim=-1), still.norm(dim=-1)
    torch.testing.assert_close(d[0], d_calm[0])  # the same episodes
    assert (d[-1, :, :2] < 0.6 * d[0, :, :2]).float().mean() > 0.9  # the pursuers close in
    torch.testing.assert_close(d[..., 2:], d_calm[..., 2:])  # the rest move as trained
    speed = env.system.bodies(chased)[..., 1:3, 2:4]
    acceleration = (speed[1:] - speed[:-1]).norm(dim=-1) / env.system.dt
    assert acceleration.max() <= 2.0 * 2**0.5 + 1e-4  # each input within its bound


def test_noise_perturbs_the_obstacles_by_its_stated_size():
    env, noisy = _run("racecar-8:behaviour=noisy:obstacle_noise=0.5", 1, num_envs=500)
    _, calm = _run("racecar-8", 1, num_envs=500)
    bodies, calm_bodies = env.system.bodies(noisy[1]), env.system.bodies(calm[1])
    dv = bodies[:, 1:, 2:4] - calm_bodies[:, 1:, 2:4]  # an acceleration noise, one step
    assert abs(dv.std().item() / (env.system.dt * 0.5 * 2.0) - 1) < 0.05
    torch.testing.assert_close(bodies[:, :, :2], calm_bodies[:, :, :2])  # positions next
    torch.testing.assert_close(bodies[:, 0], calm_bodies[:, 0])  # the agent untouched
    # a seed gives the same draws
    torch.testing.assert_close(_run("racecar-8:behaviour=noisy", 5, seed=4)[1],
                               _run("racecar-8:behaviour=noisy", 5, seed=4)[1])  # fmt: skip
    assert not torch.equal(_run("racecar-8:behaviour=noisy", 5, seed=4)[1],
                           _run("racecar-8:behaviour=noisy", 5, seed=5)[1][:, :200])  # fmt: skip


@pytest.mark.parametrize(
    ("base", "obstacles", "density"),
    [("racecar-8", 16, 1), ("racecar-8", 32, 1), ("racecar-8", 64, 1), ("racecar-8", 32, 2),
     ("racecar-8", 64, 2), ("drone-32", 64, 1)],
)  # fmt: skip
def test_denser_scenes_keep_their_stated_density(base, obstacles, density):
    name = variant(base, num_obstacles=obstacles, density=density)
    assert name == f"{base}:num_obstacles={obstacles}:density={density}"
    assert name in ENV_NAMES and env_key(name) == name
    setting = get_setting(name)
    assert setting.num_obstacles == obstacles
    ratio = envs.density(setting) / envs.density(get_setting(base))
    assert ratio == pytest.approx(density, rel=1e-12)
    env = make_env(name, num_envs=50, seed=1)
    env.reset()
    p = env.system.positions(env.state)
    assert (p >= 0).all() and (p[..., :2] <= setting.map_size).all()
    # the bodies fill the map: the mean start spacing scales with 1 / sqrt(density)
    assert p[..., 0].max() > 0.9 * setting.map_size


def test_a_variant_is_named_canonically_and_a_bad_one_says_why():
    assert (
        variant("racecar-8", density=1, num_obstacles=32) == "racecar-8:num_obstacles=32:density=1"
    )
    assert get_setting("racecar-8:behaviour=lqr-to-goal").name == "racecar-8"  # no change
    assert get_setting("racecar-8:horizon=50").horizon == 50
    bad = {
        "racecar-8:speed=2": "unknown env option 'speed'",
        "racecar-8:horizon=5.5": "must be an int",
        "racecar-8:behaviour=dancing": "behaviour must be one of",
        "racecar-8:num_obstacles=64:density=10": "would cover",
        "racecar-8:density=1:map_size=2": "density or map_size",
        "racecar-9:density=1": "unknown env 'racecar-9'",
        "racecar-8:pursuers=2": "pursuers must be a share",
        "racecar-8:horizon": "is not field=value",
    }
    for name, message in bad.items():
        assert name not in ENV_NAMES
        assert message in ENV_NAMES.problem(name)
        with pytest.raises(ValueError, match=message.replace("(", r"\(")):
            make_env(name)
    with pytest.raises(ValueError, match="may not hold"):
        register_setting(dataclasses.replace(get_setting("racecar-8"), name="mine:8"))


def test_variants_apart_past_twelve_digits_have_names_and_keys_apart():
    near = get_setting("racecar-8:collision_radius=0.07000000000001")
    assert near.name == "racecar-8:collision_radius=0.07000000000001"
    assert get_setting(near.name) == near and env_key(near.name) != env_key("racecar-8")
    assert variant("racecar-8", obstacle_noise=0.5) == "racecar-8:obstacle_noise=0.5"


def test_a_variant_of_a_variant_changes_its_options():
    assert (
        variant("racecar-8:behaviour=noisy", behaviour="pursuit") == "racecar-8:behaviour=pursuit"
    )
    denser = variant("racecar-8:behaviour=pursuit", num_obstacles=32, density=1)
    assert denser == "racecar-8:num_obstacles=32:behaviour=pursuit:density=1"
    assert variant(denser, behaviour="lqr-to-goal") == "racecar-8:num_obstacles=32:density=1"


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("racecar-8:min_agent_travel=10", "min_agent_travel=10 can never be met"),
        ("racecar-8:goal_offset=0", "min_agent_travel=0.5 can never be met"),
        ("racecar-8:clearance=10", "clearance=10 can never be met"),
        ("racecar-8:start_separation=0:map_size=0.1", "min_agent_travel=0.5 can never be met"),
        ("racecar-8:min_obstacle_travel=5", "min_obstacle_travel=5 can never be met"),
        ("racecar-8:num_obstacles=100000:density=1", "would need about 160 GB"),
        ("racecar-8:obstacle_noise=1e30", "obstacle_noise must be at most 10"),
        ("racecar-8:success_radius=1e30", "success_radius=1e+30 must be below min_agent_travel"),
        ("racecar-8:num_observed=100000", "exceeds both its 8 obstacles and racecar-8's 12 slots"),
    ],
)  # fmt: skip
def test_a_scene_whose_episodes_cannot_be_drawn_is_refused_by_its_name(name, message, monkeypatch):
    from solvers import config  # a machine of 24.6 GB, so that the memory check is this one's

    monkeypatch.setattr(
        config.os, "sysconf", lambda key: 4096 if key == "SC_PAGE_SIZE" else 6_000_000
    )
    assert message in ENV_NAMES.problem(name)


def test_start_conditions_no_redraw_meets_are_an_error_naming_them():
    env = make_env("racecar-8:clearance=1.3")  # possible, too rare to draw
    with pytest.raises(envs.SceneError, match=r"after 1000 rounds .* still fail clearance=1.3"):
        sample_episodes(env.system, env.setting, 20, torch.Generator().manual_seed(0))


def test_too_many_episodes_at_once_is_an_error_before_the_allocation():
    env = make_env("racecar-8:num_obstacles=2000:density=1")
    with pytest.raises(envs.SceneError, match="drawing 10000 episodes' starts among 2000"):
        sample_episodes(env.system, env.setting, 10_000, torch.Generator().manual_seed(0))


def test_the_evaluation_takes_a_variant_and_a_run_of_its_base(exit_code, capsys):
    from cbfirl import evaluate

    scene = "racecar-8:num_obstacles=16:density=1:behaviour=pursuit"
    args = ["--env", scene, "--policy", "expert", "--episodes", "4", "--json", "--quiet"]
    code = exit_code(evaluate.main, args)
    assert code == 0
    assert (
        '"env": "racecar-8:num_obstacles=16:density=1:behaviour=pursuit"' in capsys.readouterr().out
    )
    assert exit_code(evaluate.main, ["--env", "racecar-8:fast=1", "--policy", "expert"]) == 2
    assert "unknown env option 'fast'" in capsys.readouterr().err


def test_an_observed_limit_fills_only_the_nearest_slots():
    limited = make_env("racecar-8:num_obstacles=16:density=1:observed_limit=8", num_envs=5)
    full = make_env("racecar-8:num_obstacles=16:density=1", num_envs=5)
    obs = limited.reset(seed=2)
    every = full.reset(seed=2)
    assert obs.shape == every.shape == (5, 4 + 12 * 5)  # the slots K, as trained
    cut = 4 + 8 * 5
    torch.testing.assert_close(obs[:, :cut], every[:, :cut])  # the 8 nearest, sorted
    assert (obs[:, cut:] == 0).all() and (every[:, cut:].reshape(5, 4, 5)[..., 4] == 1).any()
    with pytest.raises(ValueError, match="observed_limit must be a non-negative"):
        make_env("racecar-8:observed_limit=-1")


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # the point of it
def test_a_step_to_non_finite_states_is_an_error_and_leaves_the_state():
    env = make_env("racecar-8")
    env.reset(seed=0)
    state = env.state.clone()
    state[:, :4] = 3.3e38  # finite, and one Euler step past float32's largest
    env.reset(state=state)
    with pytest.raises(envs.SceneError, match="a step from finite states gave non-finite ones"):
        env.step(torch.zeros(1, 2))
    torch.testing.assert_close(env.state, state)


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros((2, 1)), r"shape \(2,\), got \(2, 1\)"),
        (np.array([1 + 2j, 0]), "real numbers, got dtype complex128"),
        (np.array(["a", "b"]), "real numbers, got dtype <U1"),
    ],
)
def test_the_gymnasium_env_refuses_actions_it_would_misread(action, message):
    env = gymnasium.make("cbfirl/Racecar8-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)
    env.step(np.array([1, 0]))  # integers are real numbers


@pytest.mark.parametrize("num_envs", [0, -1, 1.5, True])
def test_the_vector_env_refuses_a_number_of_envs_that_is_not_one(num_envs):
    with pytest.raises(ValueError, match="num_envs must be a positive integer"):
        gymnasium.make_vec("cbfirl/Racecar8-v0", num_envs=num_envs)


def test_the_absolute_observation_is_the_authors_nearest_states_then_the_agents():
    """A transcription of their ``carEnv.py``: obstacles sorted by squared distance in the
    plane, the first TOP_K kept as they are, the agent's state last, no goal."""
    env = make_env("racecar-16:observation=absolute", num_envs=6)
    obs = env.reset(seed=3)
    assert env.obs_dim == (12 + 1) * 4 and obs.shape == (6, env.obs_dim)
    bodies = env.system.bodies(env.state)[..., :4].numpy()  # [px, py, vx, vy] per body
    for b in range(6):
        agent, obstacles = bodies[b, 0], bodies[b, 1:]
        nearest = np.argsort(np.sum(np.square((obstacles - agent)[:, :2]), axis=1))[:12]
        theirs = np.concatenate([obstacles[nearest], agent[None, :]], axis=0).flatten()
        np.testing.assert_allclose(obs[b].numpy(), theirs)
    few = make_env("racecar-8:observation=absolute")  # 8 obstacles: all of them
    assert few.obs_dim == 9 * 4 and get_setting("racecar-8").observation == "relative"
    with pytest.raises(ValueError, match="observation must be relative or absolute"):
        make_env("racecar-8:observation=raw")
