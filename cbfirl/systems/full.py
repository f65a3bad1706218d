"""The full system: the agent and N obstacles, each a body of one robot.

Every body carries its robot state followed by its goal position (constant, zero
derivative), so that the obstacles, which track their own goals with the nominal
controller k(s, goal), move by a known drift of the full state and the observation of the
agent is a function of x alone::

    body state z = [s, p_goal]
    agent:     z' = [f(s) + g(s) u, 0]
    obstacle:  z' = [f(s) + g(s) k(s, p_goal), 0]

Obstacles are not subject to input limits, which keeps their drift smooth and exactly
known (the unicycle's and the quadrotor's controllers saturate smoothly themselves).
Integration is explicit Euler, x_{t+1} = x_t + dt x'_t, as in MACBF. Linear robots
(:class:`~cbfirl.systems.robots.LinearRobot`: the racecar and the drone) get
:class:`LinearFullSystem`, the same equations as block matrices with faster products.
"""

from __future__ import annotations

from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
import torch

if TYPE_CHECKING:
    import casadi as ca


# ---- the array namespaces a robot is written over ------------------------------------
from cbfirl.systems.robots import (
    CASADI,
    ROBOTS,
    TORCH,
    ControlAffineRobot,
    LinearRobot,
    casadi_module,
    stack_casadi,
    stack_torch,
)


class FullSystem:
    """The agent followed by ``num_obstacles`` obstacles of the same robot model.

    State layout: ``x = [z_agent, z_obs_1, ..., z_obs_N]`` with each body
    ``z = [s (robot.n), p_goal (robot.dim)]``, so ``nx = (N + 1) * (n + dim)``.
    The input is the agent's, ``nu = robot.m``. The body-level forms (``agent_drift``,
    ``agent_input``, ``obstacle_drift`` and their CasADi twins) are what the Lie
    derivatives of a pair barrier use.

    Parameters
    ----------
    robot
        The robot model shared by the agent and the obstacles.
    num_obstacles
        Number of obstacles N.
    """

    def __init__(self, robot: ControlAffineRobot, *, num_obstacles: int) -> None:
        self.robot = robot
        self.num_obstacles = num_obstacles
        self.num_bodies = num_obstacles + 1
        self.body_dim = robot.n + robot.dim
        self.nx = self.num_bodies * self.body_dim
        self.nu = robot.m
        self.dt = robot.dt
        self.u_max = torch.tensor(np.asarray(robot.u_max), dtype=torch.float32)
        self.u_min = -self.u_max

    def __repr__(self) -> str:
        name, robot = type(self).__name__, self.robot.name
        return f"{name}({robot}, num_obstacles={self.num_obstacles}, nx={self.nx})"

    # ---- torch form, per body -----------------------------------------------------------
    def bodies(self, x: torch.Tensor) -> torch.Tensor:
        """View x [B, nx] as bodies [B, N + 1, n + dim]."""
        return x.reshape(*x.shape[:-1], self.num_bodies, self.body_dim)

    def _with_goal_rate(self, ds: torch.Tensor) -> torch.Tensor:
        return torch.cat([ds, ds.new_zeros(*ds.shape[:-1], self.robot.dim)], dim=-1)

    def agent_drift(self, z: torch.Tensor) -> torch.Tensor:
        """The agent body's drift [f(s), 0] [..., body_dim] of bodies z [..., body_dim]."""
        f, _ = self.robot.dynamics_torch(z[..., : self.robot.n])
        return self._with_goal_rate(f)

    def agent_input(self, z: torch.Tensor) -> torch.Tensor:
        """The agent body's input matrix [g(s); 0] [..., body_dim, nu]."""
        _, g = self.robot.dynamics_torch(z[..., : self.robot.n])
        return torch.cat([g, g.new_zeros(*g.shape[:-2], self.robot.dim, self.nu)], dim=-2)

    def agent_rate(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The agent body's rate [f(s) + g(s) u, 0] [..., body_dim] under inputs u [..., nu]."""
        return self.agent_drift(z) + (self.agent_input(z) @ u.unsqueeze(-1)).squeeze(-1)

    def input_gradient(self, grad: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """grad [..., body_dim] times the agent's input matrix at z: L_g of a pair [..., nu]."""
        return (grad.unsqueeze(-1) * self.agent_input(z)).sum(-2)

    def obstacle_drift(self, z: torch.Tensor) -> torch.Tensor:
        """An obstacle body's drift [f(s) + g(s) k(s, goal), 0] [..., body_dim]."""
        robot = self.robot
        s, goal = z[..., : robot.n], z[..., robot.n :]
        f, g = robot.dynamics_torch(s)
        u = robot.controller_torch(s, goal)
        return self._with_goal_rate(f + (g @ u.unsqueeze(-1)).squeeze(-1))

    # ---- torch form, full state -------------------------------------------------------------
    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift f(x) [B, nx] of x' = f(x) + g(x) u."""
        z = self.bodies(x)
        dz = torch.cat(
            [self.agent_drift(z[..., :1, :]), self.obstacle_drift(z[..., 1:, :])], dim=-2
        )
        return dz.reshape(x.shape)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix g(x) [B, nx, nu]: only the agent's rows are non-zero."""
        g = x.new_zeros(*x.shape, self.nu)
        g[..., : self.body_dim, :] = self.agent_input(x[..., : self.body_dim])
        return g

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Euler step x + dt (f(x) + g(x) u); differentiable in x and u."""
        z = self.bodies(x)
        agent = self.agent_rate(z[..., 0, :], u)
        dz = torch.cat([agent.unsqueeze(-2), self.obstacle_drift(z[..., 1:, :])], dim=-2)
        return x + self.dt * dz.reshape(x.shape)

    def positions(self, x: torch.Tensor) -> torch.Tensor:
        """Positions of all bodies [B, N + 1, dim]; index 0 is the agent."""
        return self.bodies(x)[..., self.robot.pos]

    def body_readout(self, z: torch.Tensor, *, barrier: bool = False) -> torch.Tensor:
        """Readouts [..., readout_dim] of bodies z [..., body_dim].

        ``barrier``: only the barrier's ``feature_dim`` components.
        """
        robot = self.robot
        s = z[..., : robot.n]
        if robot.readout_is_state:
            return s
        read = robot.readout(list(s.unbind(-1)), TORCH)
        return stack_torch(read[: robot.feature_dim] if barrier else read, s[..., :1])

    def body_readout_casadi(self, z, *, barrier: bool = False):
        """Symbolic readouts [readout_dim, M] of bodies Z [body_dim, M]."""
        robot = self.robot
        if robot.readout_is_state:
            return z[: robot.n, :]
        read = robot.readout(self._casadi_rows(z)[: robot.n], CASADI)
        return stack_casadi(read[: robot.feature_dim] if barrier else read, z.shape[1])

    def readouts(self, x: torch.Tensor) -> torch.Tensor:
        """Readouts of all bodies [B, N + 1, readout_dim] (position, velocity, rest)."""
        return self.body_readout(self.bodies(x))

    def velocities(self, x: torch.Tensor) -> torch.Tensor:
        """Velocities of all bodies [B, N + 1, dim] in the workspace."""
        return self.readouts(x)[..., self.robot.vel]

    def agent_error(self, x: torch.Tensor) -> torch.Tensor:
        """The agent's readout relative to its goal [B, readout_dim] (position minus goal)."""
        z = self.bodies(x)[..., 0, :]
        own = self.readouts(x)[..., 0, :]
        d = self.robot.dim
        return torch.cat([own[..., :d] - z[..., self.robot.n :], own[..., d:]], dim=-1)

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """The agent's nominal command k(s, goal), clipped to the input bounds."""
        robot, z = self.robot, x[..., : self.body_dim]
        u = robot.controller_torch(z[..., : robot.n], z[..., robot.n :])
        return torch.maximum(torch.minimum(u, self.u_max.to(x.dtype)), self.u_min.to(x.dtype))

    # ---- CasADi form, per body (columns of Z [body_dim, M] are bodies) ------------------------
    def _casadi_rows(self, z):
        return [z[i, :] for i in range(self.body_dim)]

    def _casadi_dynamics(self, z):
        rows = self._casadi_rows(z)
        f, g = self.robot.dynamics(rows[: self.robot.n], CASADI)
        return f, g, rows

    def agent_drift_casadi(self, z):
        """Symbolic agent drifts [body_dim, M] of bodies Z [body_dim, M]."""
        f, _, _ = self._casadi_dynamics(z)
        return stack_casadi([*f, *([0.0] * self.robot.dim)], z.shape[1])

    def input_gradient_casadi(self, grad, z):
        """grad [body_dim, M] times the agent's input matrix: L_g of M pairs [nu, M]."""
        ca = casadi_module()
        _, g, _ = self._casadi_dynamics(z)
        cols = z.shape[1]
        out = []
        for j in range(self.nu):
            gj = stack_casadi([g[i][j] for i in range(self.robot.n)], cols)
            out.append(ca.sum1(grad[: self.robot.n, :] * gj))
        return ca.vertcat(*out)

    def obstacle_drift_casadi(self, z):
        """Symbolic obstacle drifts [body_dim, M] of bodies Z [body_dim, M]."""
        f, g, rows = self._casadi_dynamics(z)
        n = self.robot.n
        u = self.robot.controller(rows[:n], rows[n:], CASADI)
        sdot = [f[i] + sum(g[i][j] * u[j] for j in range(self.nu)) for i in range(n)]
        return stack_casadi([*sdot, *([0.0] * self.robot.dim)], z.shape[1])

    def f_casadi(self, x):
        """Symbolic drift f(x) [nx] from the one definition of the robot."""
        ca = casadi_module()
        z = ca.reshape(x, self.body_dim, self.num_bodies)
        parts = [self.agent_drift_casadi(z[:, 0])]
        if self.num_obstacles:
            parts.append(self.obstacle_drift_casadi(z[:, 1:]))
        return ca.reshape(ca.horzcat(*parts), self.nx, 1)

    def g_casadi(self, x):
        """Symbolic input matrix g(x) [nx, nu]: the agent's rows only."""
        ca = casadi_module()
        _, g, _ = self._casadi_dynamics(x[: self.body_dim])
        rows = [ca.horzcat(*[stack_casadi([c], 1) for c in row]) for row in g]
        zeros = ca.DM.zeros(self.nx - self.robot.n, self.nu)
        return ca.vertcat(*rows, zeros)


class _RowsTimesConstant(torch.autograd.Function):
    """z @ m for a float32 CPU tensor z [R, k] and a constant matrix m [k, j].

    The per-body products of the dynamics are tall and thin (R = B (N + 1) rows, 6-11
    columns); NumPy's BLAS runs them 5-10x faster than torch's CPU matmul does (see
    BENCHMARKS.md), so the forward and backward products go through NumPy. The backward
    is itself this function, so the step stays differentiable to any order.
    """

    @staticmethod
    def forward(ctx, z: torch.Tensor, m: np.ndarray) -> torch.Tensor:
        ctx.m = m
        return torch.from_numpy(z.detach().numpy() @ m)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return _RowsTimesConstant.apply(grad, np.ascontiguousarray(ctx.m.T)), None


def rows_times(z: torch.Tensor, m: np.ndarray, m_torch: torch.Tensor) -> torch.Tensor:
    """Z [R, k] @ m [k, j] for a constant m given in NumPy and torch form."""
    if z.device.type == "cpu" and z.dtype == torch.float32:
        return _RowsTimesConstant.apply(z, m)
    return z @ m_torch.to(z)


class LinearFullSystem(FullSystem):
    """The full system of a :class:`LinearRobot`: the same equations as block matrices.

    Every body is first moved as an obstacle, in one product over all bodies, then the
    agent's rows are corrected; the products go through :func:`rows_times`::

        agent:     z' = F_agent z + G u,   F_agent = [[A, 0], [0, 0]],  G = [[B], [0]]
        obstacle:  z' = F_obs z,           F_obs   = [[A - B K, B K P], [0, 0]]

    where P maps a goal position to the reference state (that position at rest).
    """

    def __init__(self, robot: LinearRobot, *, num_obstacles: int) -> None:
        super().__init__(robot, num_obstacles=num_obstacles)
        n, d, m = robot.n, robot.dim, robot.m
        bk = robot.B @ robot.K
        self.F_agent = np.block([[robot.A, np.zeros((n, d))], [np.zeros((d, n + d))]])
        self.F_obstacle = np.block([[robot.A - bk, bk @ robot.P], [np.zeros((d, n + d))]])
        self.G_agent = np.vstack([robot.B, np.zeros((d, m))])
        # torch forms of the same coefficients. Every body is first moved as an obstacle,
        # in one product over all bodies, then the agent's rows are corrected.
        self._fo_np = np.ascontiguousarray(self.F_obstacle.T, dtype=np.float32)
        self._fo = torch.from_numpy(self._fo_np)
        step_o = np.eye(self.body_dim) + self.dt * self.F_obstacle
        self._step_o_np = np.ascontiguousarray(step_o.T, dtype=np.float32)
        self._step_o = torch.from_numpy(self._step_o_np)
        self._fa_minus_fo = torch.tensor((self.F_agent - self.F_obstacle).T, dtype=torch.float32)
        self._ga = torch.tensor(self.G_agent.T, dtype=torch.float32)
        self._reference = torch.tensor(robot.P.T, dtype=torch.float32)
        self._k = torch.tensor(robot.K.T, dtype=torch.float32)

    # ---- torch form -------------------------------------------------------------------
    def agent_drift(self, z: torch.Tensor) -> torch.Tensor:
        """F_agent z [..., body_dim]."""
        return z @ torch.as_tensor(self.F_agent, dtype=z.dtype).T

    def agent_input(self, z: torch.Tensor) -> torch.Tensor:
        """G [..., body_dim, nu] (constant)."""
        g = torch.as_tensor(self.G_agent, dtype=z.dtype)
        return g.expand(*z.shape[:-1], *g.shape)

    def input_gradient(self, grad: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """grad G [..., nu]."""
        return grad @ torch.as_tensor(self.G_agent, dtype=grad.dtype)

    def obstacle_drift(self, z: torch.Tensor) -> torch.Tensor:
        """F_obs z [..., body_dim]."""
        return z @ torch.as_tensor(self.F_obstacle, dtype=z.dtype).T

    def f(self, x: torch.Tensor) -> torch.Tensor:
        """Drift f(x) [B, nx] of x' = f(x) + g(x) u."""
        nb = self.body_dim
        dz = rows_times(x.reshape(-1, nb), self._fo_np, self._fo).reshape(x.shape)
        dz[..., :nb] += x[..., :nb] @ self._fa_minus_fo.to(x.dtype)
        return dz

    def g(self, x: torch.Tensor) -> torch.Tensor:
        """Input matrix g(x) [B, nx, nu] (constant: only the agent's rows are non-zero)."""
        g = x.new_zeros(*x.shape, self.nu)
        g[..., : self.body_dim, :] = self._ga.T.to(x.dtype)
        return g

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Euler step x + dt (f(x) + g(x) u); differentiable in x and u."""
        nb = self.body_dim
        nxt = rows_times(x.reshape(-1, nb), self._step_o_np, self._step_o).reshape(x.shape)
        nxt[..., :nb] += self.dt * (
            x[..., :nb] @ self._fa_minus_fo.to(x.dtype) + u @ self._ga.to(x.dtype)
        )
        return nxt

    def agent_error(self, x: torch.Tensor) -> torch.Tensor:
        """The agent's state relative to its reference (its goal, at rest) [B, n]."""
        z = self.bodies(x)[..., 0, :]
        return z[..., : self.robot.n] - z[..., self.robot.n :] @ self._reference.to(x.dtype)

    def nominal(self, x: torch.Tensor) -> torch.Tensor:
        """The agent's nominal LQR command -K (s - x_ref), clipped to the input bounds."""
        u = -self.agent_error(x) @ self._k.to(x.dtype)
        return torch.maximum(torch.minimum(u, self.u_max.to(x.dtype)), self.u_min.to(x.dtype))

    # ---- CasADi form ------------------------------------------------------------------
    @cached_property
    def A_full(self) -> np.ndarray:
        """Dense drift matrix of the full system, f(x) = A_full x."""
        return scipy.linalg.block_diag(self.F_agent, *[self.F_obstacle] * self.num_obstacles)

    @cached_property
    def B_full(self) -> np.ndarray:
        """Input matrix of the full system, g(x) = B_full."""
        b = np.zeros((self.nx, self.nu))
        b[: self.body_dim] = self.G_agent
        return b

    def f_casadi(self, x: ca.SX | ca.MX) -> ca.SX | ca.MX:
        """Symbolic drift f(x) = A_full x [nx] (sparse, so dependencies stay exact)."""
        ca = casadi_module()
        return ca.mtimes(ca.sparsify(ca.DM(self.A_full)), x)

    def g_casadi(self, x: ca.SX | ca.MX) -> ca.DM:
        """Symbolic input matrix g(x) = B_full [nx, nu] (constant)."""
        ca = casadi_module()
        return ca.sparsify(ca.DM(self.B_full))

    def agent_drift_casadi(self, z):
        """F_agent Z [body_dim, M]."""
        ca = casadi_module()
        return ca.mtimes(ca.sparsify(ca.DM(self.F_agent)), z)

    def input_gradient_casadi(self, grad, z):
        """G' grad [nu, M]."""
        ca = casadi_module()
        return ca.mtimes(ca.sparsify(ca.DM(self.G_agent)).T, grad)

    def obstacle_drift_casadi(self, z):
        """F_obs Z [body_dim, M]."""
        ca = casadi_module()
        return ca.mtimes(ca.sparsify(ca.DM(self.F_obstacle)), z)


def make_system(robot: str | ControlAffineRobot, *, num_obstacles: int) -> FullSystem:
    """Build the full system of ``robot`` (a name in :data:`ROBOTS`, or a robot)."""
    if isinstance(robot, str):
        if robot not in ROBOTS:
            raise ValueError(f"unknown robot {robot!r}; valid: {', '.join(ROBOTS)}")
        robot = ROBOTS[robot]
    if isinstance(robot, LinearRobot):
        return LinearFullSystem(robot, num_obstacles=num_obstacles)
    return FullSystem(robot, num_obstacles=num_obstacles)
