"""Control-affine robot models and the full agent-plus-obstacles system.

Both robots are linear, x' = A x + B u, so each is defined once by its coefficients
(A, B) and every other form is generated from them: the torch form used by the
environments and the losses, and the CasADi form used by the symbolic solvers. The
nominal controller is the LQR gain of (A, B) computed by python-control.

The *full system* stacks the agent and N obstacles. Every body carries its robot state
followed by its goal position (constant, zero derivative), so that the obstacles, which
track their own goals with the nominal controller, move by a known drift of the full
state and the observation of the agent (relative to its goal) is a function of x alone::

    body state z = [s, p_goal]
    agent:     z' = F_agent z + G u,   F_agent = [[A, 0], [0, 0]],  G = [[B], [0]]
    obstacle:  z' = F_obs z,           F_obs   = [[A - B K, B K P], [0, 0]]

where P maps a goal position to the reference state (that position at rest). Obstacles
are not subject to input limits, which keeps the drift linear and exactly known.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
import torch

if TYPE_CHECKING:
    import casadi as ca


@dataclass(frozen=True)
class Robot:
    """A linear control-affine robot x' = A x + B u, with box input bounds and an LQR gain.

    Parameters
    ----------
    name
        Robot name, e.g. ``"racecar"``.
    A, B
        Continuous-time state and input matrices.
    dt
        Euler integration step in seconds.
    u_max
        Symmetric input bound, ``-u_max <= u <= u_max`` element-wise.
    position, velocity
        Indices of the position and velocity components of the state.
    lqr_q, lqr_r
        LQR weights of the nominal controller.
    """

    name: str
    A: np.ndarray
    B: np.ndarray
    dt: float
    u_max: np.ndarray
    position: tuple[int, ...]
    velocity: tuple[int, ...]
    lqr_q: np.ndarray
    lqr_r: np.ndarray
    state_names: tuple[str, ...] = field(default=())

    @property
    def n(self) -> int:
        """State dimension."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Input dimension."""
        return self.B.shape[1]

    @property
    def dim(self) -> int:
        """Dimension of the workspace (2 for the racecar, 3 for the drone)."""
        return len(self.position)

    def __post_init__(self) -> None:
        for idx in (self.position, self.velocity):
            if list(idx) != list(range(idx[0], idx[0] + len(idx))):
                raise ValueError(f"{self.name}: position and velocity must be contiguous")

    @property
    def pos(self) -> slice:
        """Slice of the position components of the state."""
        return slice(self.position[0], self.position[0] + self.dim)

    @property
    def vel(self) -> slice:
        """Slice of the velocity components of the state."""
        return slice(self.velocity[0], self.velocity[0] + self.dim)

    @cached_property
    def K(self) -> np.ndarray:
        """Nominal LQR gain: u = K (x_ref - x) minimises the integral of x'Qx + u'Ru."""
        import control  # on first use: importing the envs should not load python-control

        gain, _, _ = control.lqr(self.A, self.B, self.lqr_q, self.lqr_r)
        return np.asarray(gain)

    @cached_property
    def P(self) -> np.ndarray:
        """Map [n, dim] from a goal position to the reference state (that position at rest)."""
        p = np.zeros((self.n, self.dim))
        p[list(self.position), range(self.dim)] = 1.0
        return p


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


def _racecar() -> Robot:
    # 2D double integrator of MACBF's cars: d/dt [p, v] = [v, a].
    a = np.zeros((4, 4))
    a[0, 2] = a[1, 3] = 1.0
    b = np.zeros((4, 2))
    b[2, 0] = b[3, 1] = 1.0
    return Robot(
        name="racecar",
        A=a,
        B=b,
        dt=0.1,
        # MACBF had no limits; 2 units/s^2 per axis is ~2x the largest LQR command of a
        # crossing, so braking from the top speed (~0.6) takes under 0.1 units.
        u_max=np.full(2, 2.0),
        position=(0, 1),
        velocity=(2, 3),
        lqr_q=np.eye(4),
        lqr_r=np.eye(2),
        state_names=("px", "py", "vx", "vy"),
    )


def _drone() -> Robot:
    # MACBF's 8-D drone: p' = v, (vx, vy)' = (s6, s7), vz' = u2, (s6, s7)' = (u0, u1).
    a = np.zeros((8, 8))
    a[0, 3] = a[1, 4] = a[2, 5] = 1.0
    a[3, 6] = a[4, 7] = 1.0
    b = np.zeros((8, 3))
    b[6, 0] = b[7, 1] = b[5, 2] = 1.0
    return Robot(
        name="drone",
        A=a,
        B=b,
        dt=0.05,
        # Tilt rate (u0, u1) and vertical acceleration (u2) limits; LQR crossings of the
        # 8 m map command at most ~1.5, leaving the rest for avoidance.
        u_max=np.full(3, 2.0),
        position=(0, 1, 2),
        velocity=(3, 4, 5),
        lqr_q=np.eye(8),
        lqr_r=np.eye(3),
        state_names=("x", "y", "z", "vx", "vy", "vz", "s6", "s7"),
    )


ROBOTS: dict[str, Robot] = {"racecar": _racecar(), "drone": _drone()}


class FullSystem:
    """The agent followed by ``num_obstacles`` obstacles of the same robot model.

    State layout: ``x = [z_agent, z_obs_1, ..., z_obs_N]`` with each body
    ``z = [s (robot.n), p_goal (robot.dim)]``, so ``nx = (N + 1) * (n + dim)``.
    The input is the agent's, ``nu = robot.m``.

    Parameters
    ----------
    robot
        The robot model shared by the agent and the obstacles.
    num_obstacles
        Number of obstacles N.
    """

    def __init__(self, robot: Robot, *, num_obstacles: int) -> None:
        self.robot = robot
        self.num_obstacles = num_obstacles
        self.num_bodies = num_obstacles + 1
        n, d, m = robot.n, robot.dim, robot.m
        self.body_dim = n + d
        self.nx = self.num_bodies * self.body_dim
        self.nu = m
        self.dt = robot.dt
        bk = robot.B @ robot.K
        self.F_agent = np.block([[robot.A, np.zeros((n, d))], [np.zeros((d, n + d))]])
        self.F_obstacle = np.block([[robot.A - bk, bk @ robot.P], [np.zeros((d, n + d))]])
        self.G_agent = np.vstack([robot.B, np.zeros((d, m))])
        self.u_max = torch.tensor(robot.u_max, dtype=torch.float32)
        self.u_min = -self.u_max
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

    def __repr__(self) -> str:
        return f"FullSystem({self.robot.name}, num_obstacles={self.num_obstacles}, nx={self.nx})"

    # ---- torch form -------------------------------------------------------------------
    def bodies(self, x: torch.Tensor) -> torch.Tensor:
        """View x [B, nx] as bodies [B, N + 1, n + dim]."""
        return x.reshape(*x.shape[:-1], self.num_bodies, self.body_dim)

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

    def positions(self, x: torch.Tensor) -> torch.Tensor:
        """Positions of all bodies [B, N + 1, dim]; index 0 is the agent."""
        return self.bodies(x)[..., self.robot.pos]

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
        """Symbolic drift f(x) [nx] from the same coefficients as :meth:`f`."""
        import casadi as ca  # on first use, as python-control

        return ca.mtimes(ca.sparsify(ca.DM(self.A_full)), x)

    def g_casadi(self, x: ca.SX | ca.MX) -> ca.DM:
        """Symbolic input matrix g(x) [nx, nu] (constant)."""
        import casadi as ca

        return ca.sparsify(ca.DM(self.B_full))


def make_system(robot: str | Robot, *, num_obstacles: int) -> FullSystem:
    """Build the full system of ``robot`` (a name in :data:`ROBOTS` or a :class:`Robot`)."""
    if isinstance(robot, str):
        if robot not in ROBOTS:
            raise ValueError(f"unknown robot {robot!r}; valid: {', '.join(ROBOTS)}")
        robot = ROBOTS[robot]
    return FullSystem(robot, num_obstacles=num_obstacles)
