import casadi as ca
import pytest
import torch

from cbfirl.barrier import PairBarrier
from cbfirl.envs import make_env


@pytest.fixture(scope="module")
def nominal_scene():
    """(env name, episodes) -> (env, x, u_ref): the episodes 8 nominal-LQR steps in.

    Seeds torch's generator first, so that a barrier built next has the same weights in
    every test that asks for the same scene.
    """

    def make(env_name: str, num_envs: int):
        torch.manual_seed(0)
        env = make_env(env_name, num_envs=num_envs, seed=2)
        env.reset()
        for _ in range(8):
            env.step(env.system.nominal(env.state))
        u_ref = env.system.nominal(env.state).double().numpy()
        return env, env.state.double().numpy(), u_ref

    return make


class ClosingSpeed(PairBarrier):
    """A barrier of one's own, no network: h = |dp| - r + tau dp.dv / |dp| (torch alone).

    It keeps clear, and more so when closing in (dp.dv < 0 lowers h).
    """

    tau = 0.5

    def pairs(self, z_agent, z_obstacle):
        robot, read = self.system.robot, self.system.body_readout
        rel = read(z_obstacle) - read(z_agent)
        dp, dv = rel[..., robot.pos], rel[..., robot.dim : 2 * robot.dim]
        dist = (dp.square().sum(-1) + 1e-12).sqrt()
        return dist - self.collision_radius + self.tau * (dp * dv).sum(-1) / dist


class ClosingSpeedWithCasadi(ClosingSpeed):
    """The same barrier with its CasADi form, so that CasADi's Lie derivatives take it."""

    def pairs_casadi(self, z_agent, z_obstacle):
        robot, read = self.system.robot, self.system.body_readout_casadi
        rel = read(z_obstacle) - read(z_agent)
        dp, dv = rel[: robot.dim, :], rel[robot.dim : 2 * robot.dim, :]
        dist = ca.sqrt(ca.sum1(dp * dp) + 1e-12)
        return dist - self.collision_radius + self.tau * ca.sum1(dp * dv) / dist


@pytest.fixture(scope="session")
def closing_speed():
    """The barriers of one's own: (torch alone, with a CasADi form)."""
    return ClosingSpeed, ClosingSpeedWithCasadi
