import pytest
import torch

from cbfirl.barrier import (
    Barrier,
    BarrierConfig,
    barrier_loss,
    load_barrier,
    satisfaction,
    save_barrier,
    train_barrier,
)
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import ENV_NAMES, make_env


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

    sys = make_env("racecar-8").system
    x = torch.zeros(3, sys.nx)
    safe_ok = barrier_loss(Const(sys, 0.1), x, x, 0.05)
    # safe term is 0 (h = 0.1 >= margin), dangerous term is h + margin = 0.15
    assert safe_ok.item() == pytest.approx(0.15)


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
