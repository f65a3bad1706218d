import pytest
import torch

from cbfirl import barrier as barrier_cli
from cbfirl.barrier import (
    Barrier,
    BarrierConfig,
    PositionBarrier,
    barrier_loss,
    load_barrier,
    satisfaction,
    save_barrier,
    train_barrier,
)
from cbfirl.data import DataConfig, contact_states, load_or_generate
from cbfirl.envs import ENV_NAMES, make_env, obstacle_distances


@pytest.mark.parametrize("name", ENV_NAMES)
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
    x = contact_states(env, frames, 500, generator=torch.Generator().manual_seed(0))
    r = env.setting.collision_radius
    assert (obstacle_distances(env.system, x).min(-1).values <= 0.07 * r / 0.07 + 1e-6).all()
    again = contact_states(env, frames, 500, generator=torch.Generator().manual_seed(0))
    assert torch.equal(x, again)


def test_a_run_can_train_the_authors_barrier_on_their_dangerous_set(tmp_path, monkeypatch):
    from cbfirl.barrier import barrier_of_env, dangerous_set
    from cbfirl.io import key_content

    assert key_content(BarrierConfig()) == key_content(BarrierConfig(variant="relative"))
    assert "variant" not in key_content(BarrierConfig())  # the cached barriers keep their keys
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    data = load_or_generate(DataConfig(env="racecar-8", episodes=4, heldout_episodes=2))
    config = BarrierConfig(variant="positions", dangerous_set="contact", steps=50, hidden=(16,))
    barrier = barrier_of_env("racecar-8", data, config=config)
    assert isinstance(barrier, PositionBarrier) and barrier.hidden == (16,)
    contact = dangerous_set("racecar-8", data, config)
    env = make_env("racecar-8")
    assert contact.shape == data.dangerous.shape
    assert (obstacle_distances(env.system, contact).min(-1).values <= 0.07 + 1e-6).all()
    assert torch.equal(contact, dangerous_set("racecar-8", data, config))  # seeded


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--variant", "cones", "--variant must be one of relative, positions"),
        ("--dangerous-set", "all", "--dangerous-set must be ours or contact"),
    ],
)
def test_cli_bad_variants(flag, value, message, tmp_path, capsys, exit_code):
    out = tmp_path / "b.pt"
    assert exit_code(barrier_cli.main, ["--env", "racecar-8", "--out", str(out), flag, value]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
