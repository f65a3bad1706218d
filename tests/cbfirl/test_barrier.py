import pytest
import torch

from cbfirl import barrier as barrier_cli
from cbfirl.barrier import (
    Barrier,
    BarrierConfig,
    PositionBarrier,
    authors_barrier_loss,
    barrier_loss,
    barrier_of_env,
    dangerous_set,
    load_barrier,
    satisfaction,
    save_barrier,
    train_barrier,
)
from cbfirl.barrier.training import _cycled_draws
from cbfirl.data import DataConfig, contact_states, load_or_generate
from cbfirl.envs import BUILT_IN, make_env, obstacle_distances
from solvers.config import ConfigError


@pytest.mark.parametrize("name", BUILT_IN)
def test_barrier_shapes(name):
    env = make_env(name, num_envs=5)
    env.reset()
    barrier = Barrier(env.system)
    h = barrier(env.state)
    assert h.shape == (5, env.system.num_obstacles)
    torch.testing.assert_close(barrier.h(env.state), h.min(-1).values)


def test_barrier_depends_on_velocity_so_lgh_is_nonzero():
    env = make_env("racecar-8", num_envs=4)
    env.reset()
    barrier = Barrier(env.system)
    u = torch.zeros(4, 2, requires_grad=True)
    barrier(env.system.step(env.state, u)).sum().backward()
    assert u.grad.abs().sum() > 0


def test_barrier_loss_hinges_at_the_margin():
    class Const(Barrier):
        def __init__(self, system, value):
            super().__init__(system)
            self.value = value

        def forward(self, x):
            return torch.full((x.shape[0], self.system.num_obstacles), self.value)

    system = make_env("racecar-8").system
    x = torch.zeros(3, system.nx)
    margin = 0.05
    # on both sides of both kinks: max(margin - h, 0) + max(h + margin, 0)
    for h in (-0.2, -0.05, -0.01, 0.0, 0.01, 0.05, 0.2):
        expected = max(margin - h, 0.0) + max(h + margin, 0.0)
        loss = barrier_loss(Const(system, h), x, x, margin)
        assert loss.item() == pytest.approx(expected, abs=1e-7), h


@pytest.mark.slow
def test_trained_barrier_separates_heldout_sets(tmp_path):
    data = load_or_generate(DataConfig(env="racecar-8", episodes=60, heldout_episodes=20), tmp_path)
    env = make_env("racecar-8")
    barrier = train_barrier(
        env.system,
        env.setting.collision_radius,
        data.states,
        data.dangerous,
        config=BarrierConfig(steps=800),
    )
    rates = satisfaction(barrier, data.safe_heldout, data.dangerous_heldout)
    assert rates["r1_safe"] >= 0.95 and rates["r2_dangerous"] >= 0.95


def test_checkpoint_round_trip(tmp_path):
    env = make_env("drone-32", num_envs=3)
    env.reset()
    barrier = Barrier(env.system, hidden=(8, 8))
    save_barrier(barrier, tmp_path / "b.pt", env="drone-32")
    loaded, name = load_barrier(tmp_path / "b.pt")
    assert name == "drone-32"
    torch.testing.assert_close(loaded(env.state), barrier(env.state))


def test_loading_a_non_barrier_raises(tmp_path):
    torch.save({"kind": "policy"}, tmp_path / "p.pt")
    with pytest.raises(ValueError, match="not a barrier"):
        load_barrier(tmp_path / "p.pt")


def test_loading_for_another_env_raises(tmp_path):
    save_barrier(Barrier(make_env("racecar-8").system), tmp_path / "b.pt", env="racecar-8")
    with pytest.raises(ValueError, match="trained on racecar-8, not racecar-16"):
        load_barrier(tmp_path / "b.pt", env="racecar-16")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env", "boat"], "unknown env 'boat'"),
        (["--env", "racecar-8", "--steps", "0"], "--steps must be positive"),
        (["--env", "racecar-8", "--lr", "nan"], "invalid finite float value"),
        (["--env", "racecar-8", "--hidden", "32", "0"], "--hidden must be positive"),
        (["--env", "racecar-8", "--margin", "-0.1"], "--margin must be non-negative"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(args, message, tmp_path, capsys, exit_code):
    out = tmp_path / "b.pt"
    assert exit_code(barrier_cli.main, [*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_cli_out_that_is_a_folder(tmp_path, capsys):
    assert barrier_cli.main(["--env", "racecar-8", "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_the_authors_barrier_sees_positions_only_and_is_zero_when_far(tmp_path):
    env = make_env("racecar-8", num_envs=64, seed=2)
    env.reset()
    torch.manual_seed(0)
    barrier = PositionBarrier(env.system)
    x = env.state.clone()
    h = barrier(x)
    z = env.system.bodies(x)
    dist = (z[:, 1:, env.system.robot.pos] - z[:, :1, env.system.robot.pos]).norm(dim=-1)
    assert (h[dist > 1.0] == 0).all() and (h[dist <= 1.0] != 0).any()
    moved = env.system.bodies(x.clone())
    moved[:, :, env.system.robot.vel] += 1.0  # velocities do not reach it
    torch.testing.assert_close(barrier(moved.reshape(x.shape)), h)
    _, lfh, lgh = barrier.pair_lie_derivatives(z[:, 0], z[:, 1])
    assert (lgh == 0).all()  # L_g h = 0: the action needs a look-ahead to reach h
    save_barrier(barrier, tmp_path / "b.pt", env="racecar-8")
    loaded, _ = load_barrier(tmp_path / "b.pt")
    assert isinstance(loaded, PositionBarrier) and loaded.observation_radius == 1.0
    torch.testing.assert_close(loaded(x), h)


def test_the_authors_dangerous_states_are_all_in_contact():
    env = make_env("racecar-8", num_envs=8)
    env.reset(seed=1)
    frames = env.state.clone()
    x, labels = contact_states(env, frames, 500, generator=torch.Generator().manual_seed(0))
    r = env.setting.collision_radius
    assert (obstacle_distances(env.system, x).min(-1).values <= 0.07 * r / 0.07 + 1e-6).all()
    again, _ = contact_states(env, frames, 500, generator=torch.Generator().manual_seed(0))
    assert torch.equal(x, again)


@pytest.mark.parametrize("name", BUILT_IN)
def test_each_contact_state_is_labelled_with_the_obstacle_it_was_made_from(name):
    env = make_env(name, num_envs=16)
    env.reset(seed=3)
    frames = env.state.clone()
    x, labels = contact_states(env, frames, 400, generator=torch.Generator().manual_seed(1))
    dist = obstacle_distances(env.system, x)
    assert labels.shape == (400,) and labels.dtype == torch.long
    assert (dist[torch.arange(400), labels] <= env.setting.collision_radius + 1e-6).all()
    # the obstacles are where the frames had them: only the agent moved, next to `labels`
    z, z0 = env.system.bodies(x), env.system.bodies(frames)
    source = (z[:, None, 1:] == z0[None, :, 1:]).all(-1).all(-1)  # [400, 16]
    assert source.any(-1).all()
    near = obstacle_distances(env.system, frames).topk(3, largest=False).indices
    frame = source.float().argmax(-1)
    assert (near[frame] == labels[:, None]).any(-1).all()  # one of its frame's 3 nearest


def test_the_authors_barrier_loss_on_a_hand_computed_example():
    env = make_env("racecar-8", num_envs=2)
    env.reset(seed=0)

    class Table(PositionBarrier):  # fixed h_k per state, with the obstacles 5-7 unobserved
        values = torch.tensor(
            [[0.2, -0.1, 0.3, 0.0, -0.4, 9.0, 9.0, 9.0], [0.5, 0.02, -0.3, 0.1, 0.0, 9.0, 9.0, 9.0]]
        )

        def observed_pairs(self, x):
            observed = torch.arange(8) < 5
            return self.values[: x.shape[0]] + 0 * x.sum(), observed.expand(x.shape[0], 8)

    barrier = Table(env.system, hidden=(4,))
    safe, dangerous = env.state[:1], env.state[1:2]
    loss = authors_barrier_loss(barrier, safe, dangerous, torch.tensor([1]))
    # safe state: its 5 observed pairs, max(-h, 0) = 0, .1, 0, 0, .4 -> .5 / 5
    l_safe = 0.5 / (5 + 1e-5)
    # dangerous state, made from obstacle 1 (h = .02): 2 max(.02 + 1e-3, 0) / 1, and the
    # other 4 observed: max(-h, 0) = 0, .3, 0, 0 -> .3 / 4
    l_dangerous = 2 * 0.021 / (1 + 1e-5) + 0.3 / (4 + 1e-5)
    torch.testing.assert_close(loss, torch.tensor(10 * (l_safe + l_dangerous) / 2))
    decayed = authors_barrier_loss(barrier, safe, dangerous, torch.tensor([1]), weight_decay=0.1)
    l2 = sum(p.square().sum() for p in barrier.parameters()) / 2
    torch.testing.assert_close(decayed - loss, 10 * 0.1 * l2)
    # a dangerous state whose obstacle is not observed is left out, as in their code
    alone = authors_barrier_loss(barrier, safe, dangerous, torch.tensor([6]))
    torch.testing.assert_close(alone, torch.tensor(10 * l_safe))


def test_the_authors_observed_set_is_the_12_nearest_within_r_obs():
    env = make_env("drone-32", num_envs=32, seed=4)
    env.reset()
    torch.manual_seed(0)
    barrier = PositionBarrier(env.system, observation_radius=3.0, epsilon=2e-4, top_k=12)
    x = env.state.clone()
    pairs, observed = barrier.observed_pairs(x)
    dist = obstacle_distances(env.system, x)
    nearest = dist.argsort(-1)[:, :12]
    assert torch.equal(observed, torch.zeros_like(observed).scatter_(-1, nearest, True))
    eps_dist = (dist.square() + 2e-4).sqrt()
    assert (pairs[eps_dist > 3.0] == 0).all() and (pairs[eps_dist <= 3.0] != 0).any()
    h = barrier(x)
    assert torch.isinf(h[~observed]).all() and torch.equal(h[observed], pairs[observed])
    torch.testing.assert_close(
        barrier.h(x), pairs.masked_fill(~observed, float("inf")).min(-1).values
    )
    every = PositionBarrier(env.system, observation_radius=3.0, epsilon=2e-4)
    every.load_state_dict(barrier.state_dict())
    assert torch.equal(every(x), pairs)  # top_k None: every obstacle in the minimum


def test_a_run_can_train_the_authors_barrier_on_their_dangerous_set(tmp_path, monkeypatch):

    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    data = load_or_generate(DataConfig(env="racecar-8", episodes=4, heldout_episodes=2))
    config = BarrierConfig(variant="positions", dangerous_set="contact", steps=50, hidden=(16,))
    barrier = barrier_of_env("racecar-8", data, config=config)
    assert isinstance(barrier, PositionBarrier) and barrier.hidden == (16,)
    contact, labels = dangerous_set("racecar-8", data, config)
    env = make_env("racecar-8")
    assert contact.shape == data.dangerous.shape and labels.shape == contact.shape[:1]
    assert (obstacle_distances(env.system, contact).min(-1).values <= 0.07 + 1e-6).all()
    assert torch.equal(contact, dangerous_set("racecar-8", data, config)[0])  # seeded


def test_the_authors_barrier_training_separates_their_sets(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    data = load_or_generate(DataConfig(env="racecar-8", episodes=8, heldout_episodes=4))
    config = BarrierConfig(
        variant="positions", dangerous_set="contact", hidden=(64, 128, 64), loss="authors",
        lr=1e-4, steps=220, batch_size=50, weight_decay=1e-8, draws="cycled", epsilon=2e-4,
        top_k=12,
    )  # fmt: skip
    barrier = barrier_of_env("racecar-8", data, config=config)
    held, _ = dangerous_set("racecar-8", data, config, heldout=True)
    rates = satisfaction(barrier, data.safe_heldout, held)
    assert rates["r2_dangerous"] > 0.9 and rates["r1_safe"] > 0.9
    with pytest.raises(ConfigError, match="contact"):
        BarrierConfig(loss="authors")


def test_the_authors_draws_go_through_both_sets_in_fixed_chunks():
    config = BarrierConfig(batch_size=50, steps=45, draws="cycled")
    draws = list(_cycled_draws(1024, 1024, config, torch.Generator().manual_seed(0)))
    assert [(len(i), len(j)) for i, j in draws[:2]] == [(50, 51), (50, 51)]
    epoch = torch.cat([i for i, _ in draws[:20]])
    assert len(set(epoch.tolist())) == 1000  # 20 chunks of 50, none repeated
    assert all(torch.equal(a[0], b[0]) for a, b in zip(draws[:20], draws[20:40], strict=False))


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--variant", "cones", "--variant must be one of relative, positions"),
        ("--dangerous-set", "all", "--dangerous-set: must be one of ours, contact, got 'all'"),
    ],
)
def test_cli_bad_variants(flag, value, message, tmp_path, capsys, exit_code):
    out = tmp_path / "b.pt"
    assert exit_code(barrier_cli.main, ["--env", "racecar-8", "--out", str(out), flag, value]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_a_barrier_holds_on_a_scene_of_more_obstacles_of_its_robot():
    from cbfirl.policies import policy_factory
    from cbfirl.rollout import evaluate_episodes

    torch.manual_seed(0)
    trained_on = make_env("racecar-8").system
    barrier = Barrier(trained_on)
    dense = make_env("racecar-8:num_obstacles=32:density=1", num_envs=4, seed=1)
    dense.reset()
    other = barrier.on(dense.system)
    assert barrier.on(trained_on) is barrier and other.system is dense.system
    assert other.net is barrier.net  # the same weights
    h = other(dense.state)
    assert h.shape == (4, 32)
    z = dense.system.bodies(dense.state)
    torch.testing.assert_close(h, barrier.pairs(z[:, :1].expand(-1, 32, -1), z[:, 1:]))
    with pytest.raises(ValueError, match="drone"):
        barrier.on(make_env("drone-32").system)
    # a filtered run of racecar-8 evaluated on the denser scene, its barrier on its obstacles
    make = policy_factory("nominal", barrier=barrier.double())
    m, _ = evaluate_episodes("racecar-8:num_obstacles=32:density=1", make, episodes=4)
    assert m.infeasible_fraction is not None
