"""A toy pair system and pair barrier written from scratch, without cbfirl.

Bodies of a planar double integrator, z = [p (2), v (2), p_goal (2)], s' = [v, u]; an
obstacle tracks its goal with u = -K (s - P p_goal). The barrier is a closing-speed one,
h_k = |dp| - r + tau dp.dv / |dp| (dp = p_a - p_o, dv = v_a - v_o), whose L_g h is
tau dp / |dp| != 0. What solvers reads of them is :mod:`solvers.protocols`, nothing more.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import torch
from torch import nn

from solvers.obstacles import KNOWN


class ToyRobot:
    """A planar double integrator with inputs |u_i| <= 1."""

    name = "toy"
    state_names = ("px", "py", "vx", "vy")
    u_max = np.array([1.0, 1.0])
    dim, n = 2, 4
    pos, vel = slice(0, 2), slice(2, 4)
    K = np.array([[1.0, 0.0, 2.0, 0.0], [0.0, 1.0, 0.0, 2.0]])
    P = np.vstack([np.eye(2), np.zeros((2, 2))])

    def controller_torch(self, s: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """-K (s - P p_goal)."""
        k, p = (torch.as_tensor(a, dtype=s.dtype) for a in (self.K, self.P))
        return -(s - goal @ p.T) @ k.T


class ToyPairSystem:
    """One toy agent and ``num_obstacles`` toy obstacles, in block matrices."""

    def __init__(self, num_obstacles: int = 3, dt: float = 0.05) -> None:
        self.robot, self.dt = ToyRobot(), dt
        self.nu, self.body_dim = 2, 6
        self.num_obstacles, self.num_bodies = num_obstacles, num_obstacles + 1
        self.nx = self.num_bodies * self.body_dim
        a = np.block([[np.zeros((2, 2)), np.eye(2)], [np.zeros((2, 4))]])
        b = np.vstack([np.zeros((2, 2)), np.eye(2)])
        bk = b @ self.robot.K
        self.F_agent = np.block([[a, np.zeros((4, 2))], [np.zeros((2, 6))]])
        self.F_obstacle = np.block([[a - bk, bk @ self.robot.P], [np.zeros((2, 6))]])
        self.G_agent = np.vstack([b, np.zeros((2, 2))])

    def _times(self, m: np.ndarray, z: torch.Tensor) -> torch.Tensor:
        return z @ torch.as_tensor(m, dtype=z.dtype).T

    def bodies(self, x):
        return x.reshape(*x.shape[:-1], self.num_bodies, self.body_dim)

    def agent_drift(self, z):
        return self._times(self.F_agent, z)

    def agent_input(self, z):
        g = torch.as_tensor(self.G_agent, dtype=z.dtype)
        return g.expand(*z.shape[:-1], *g.shape)

    def agent_rate(self, z, u):
        return self.agent_drift(z) + self._times(self.G_agent, u)

    def input_gradient(self, grad, z):
        return grad @ torch.as_tensor(self.G_agent, dtype=grad.dtype)

    def obstacle_drift(self, z):
        return self._times(self.F_obstacle, z)

    def body_readout(self, z, *, barrier=False):
        return z[..., :4]

    def body_readout_casadi(self, z, *, barrier=False):
        return z[:4, :]

    def agent_drift_casadi(self, z):
        return ca.mtimes(ca.DM(self.F_agent), z)

    def obstacle_drift_casadi(self, z):
        return ca.mtimes(ca.DM(self.F_obstacle), z)

    def input_gradient_casadi(self, grad, z):
        return ca.mtimes(ca.DM(self.G_agent).T, grad)

    def f_casadi(self, x):
        z = ca.reshape(x, self.body_dim, self.num_bodies)
        rates = [self.agent_drift_casadi(z[:, 0])]
        rates += [self.obstacle_drift_casadi(z[:, k]) for k in range(1, self.num_bodies)]
        return ca.vertcat(*rates)

    def g_casadi(self, x):
        return ca.vertcat(ca.DM(self.G_agent), ca.DM.zeros(self.nx - self.body_dim, self.nu))

    def step(self, x, u):
        """The Euler step of the full state (for the tests' rollouts)."""
        z = self.bodies(x)
        rate = torch.cat([self.agent_rate(z[..., :1, :], u[..., None, :]),
                          self.obstacle_drift(z[..., 1:, :])], dim=-2)  # fmt: skip
        return (z + self.dt * rate).reshape(x.shape)


class ClosingSpeedBarrier(nn.Module):
    """h_k = |dp| - r + tau dp.dv / |dp|, with tau a parameter (so that gradients flow)."""

    def __init__(self, system: ToyPairSystem, *, radius: float = 0.1, tau: float = 0.5):
        super().__init__()
        self.system, self.collision_radius = system, radius
        self.tau = nn.Parameter(torch.tensor(tau))
        self.has_casadi_form = True

    def pairs(self, z_agent, z_obstacle):
        dp = z_agent[..., 0:2] - z_obstacle[..., 0:2]
        dv = z_agent[..., 2:4] - z_obstacle[..., 2:4]
        dist = (dp.square().sum(-1) + 1e-12).sqrt()
        return dist - self.collision_radius + self.tau * (dp * dv).sum(-1) / dist

    def pairs_casadi(self, z_agent, z_obstacle):
        dp, dv = z_agent[0:2, :] - z_obstacle[0:2, :], z_agent[2:4, :] - z_obstacle[2:4, :]
        dist = ca.sqrt(ca.sum1(dp * dp) + 1e-12)
        tau = float(self.tau.detach())
        return dist - self.collision_radius + tau * ca.sum1(dp * dv) / dist

    def forward(self, x):
        z = self.system.bodies(x)
        return self.pairs(z[..., :1, :], z[..., 1:, :])

    def pair_lie_derivatives(self, z_agent, z_obstacle, *, create_graph=False, obstacles=KNOWN):
        """L_f h = dh/dz_a f_a + dh/dz_o f_o - a_max |dh/dv_o|, L_g h = dh/dz_a g_a."""
        with torch.enable_grad():
            za = z_agent if create_graph and z_agent.requires_grad else z_agent.detach()
            zo = z_obstacle.detach()
            za, zo = za.requires_grad_(True), zo.requires_grad_(True)
            h = self.pairs(za, zo)
            ga, go = torch.autograd.grad(h.sum(), (za, zo), create_graph=create_graph)
        fo = obstacles.drift(self.system, zo.detach())
        lfh = (ga * self.system.agent_drift(za)).sum(-1) + (go * fo).sum(-1)
        if obstacles.robust:
            lfh = lfh - obstacles.acceleration * go[..., 2:4].norm(dim=-1)
        lgh = self.system.input_gradient(ga, za)
        if not create_graph:
            h, lfh, lgh = h.detach(), lfh.detach(), lgh.detach()
        return h, lfh, lgh

    def obstacle_gradients(self, z_agent, z_obstacle, *, create_graph=False):
        with torch.enable_grad():
            zo = z_obstacle.detach().requires_grad_(True)
            (go,) = torch.autograd.grad(self.pairs(z_agent.detach(), zo).sum(), zo)
        return go[..., 0:2], go[..., 2:4]


def toy_states(system: ToyPairSystem, b: int, seed: int = 0) -> torch.Tensor:
    """B full states [B, nx] in float64: bodies in the unit square, small speeds."""
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(b, system.num_bodies, 6, generator=g, dtype=torch.float64)
    z[..., 2:4] = 0.4 * (z[..., 2:4] - 0.5)
    return z.reshape(b, system.nx)
