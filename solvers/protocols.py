r"""What the solvers read of a robot, its full system and a pair barrier: three protocols.

solvers knows nothing of where these come from. The toolkit's own types
(``cbfirl.systems.ControlAffineRobot``, ``FullSystem``, ``LinearFullSystem`` and
``cbfirl.barrier.PairBarrier``) meet them by having these members; so does a researcher's
own, or the toy pair system of the tests. The full state is the agent's body followed by
the obstacles' bodies, each body a robot state and its goal position,
z = [s, p_goal] of ``body_dim = n + dim`` components::

    agent:     z' = [f(s) + g(s) u, 0]
    obstacle:  z' = [f(s) + g(s) k(s, p_goal), 0]      (k: the robot's nominal controller)

and a pair barrier is one function h_k(z_agent, z_obstacle_k) of one agent-obstacle
pair, h(x) = min_k h_k. Tensors are torch's; the ``*_casadi`` forms take and return CasADi
matrices with one body per column, and are read only by the symbolic models, the CasADi
Lie derivatives and the inspection.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch


class Robot(Protocol):
    """A control-affine robot s' = f(s) + g(s) u with box inputs |u_i| <= u_max_i."""

    name: str
    """What the robot is called (in messages)."""
    state_names: tuple[str, ...]
    """A name per state component (the symbols of the printed dynamics)."""
    u_max: np.ndarray
    """The input bound [nu]."""
    dim: int
    """The workspace's dimension."""

    @property
    def n(self) -> int:
        """The state's dimension."""

    @property
    def pos(self) -> slice:
        """Where the position is in a readout (and the goal's components in a body)."""

    @property
    def vel(self) -> slice:
        """Where the velocity is in a readout."""

    def controller_torch(self, s: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The nominal controller k(s, p_goal) [..., nu] that takes a body to its goal."""


class LinearRobot(Robot, Protocol):
    """A linear robot s' = A s + B u, tracked by the gain K to the reference P p_goal."""

    @property
    def K(self) -> np.ndarray:
        """The nominal gain [nu, n]: u = -K (s - P p_goal)."""

    @property
    def P(self) -> np.ndarray:
        """The reference state of a goal position [n, dim] (that position at rest)."""


@runtime_checkable
class PairSystem(Protocol):
    """The full system: one agent and ``num_obstacles`` obstacles, each a body of ``robot``."""

    robot: Any
    """The robot of every body (a :class:`Robot`)."""
    nx: int
    """The full state's dimension, ``num_bodies * body_dim``."""
    nu: int
    """The agent's input dimension."""
    dt: float
    """The Euler step, seconds."""
    body_dim: int
    """A body's components: its state and its goal position."""
    num_obstacles: int
    """N."""
    num_bodies: int
    """N + 1."""

    def bodies(self, x: torch.Tensor) -> torch.Tensor:
        """View full states x [B, nx] as bodies [B, N + 1, body_dim]."""

    def agent_drift(self, z: torch.Tensor) -> torch.Tensor:
        """The agent body's drift [f(s), 0] [..., body_dim]."""

    def agent_input(self, z: torch.Tensor) -> torch.Tensor:
        """The agent body's input matrix [g(s); 0] [..., body_dim, nu]."""

    def agent_rate(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The agent body's rate [f(s) + g(s) u, 0] [..., body_dim]."""

    def input_gradient(self, grad: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """A gradient in the agent body [..., body_dim] times its input matrix: [..., nu]."""

    def obstacle_drift(self, z: torch.Tensor) -> torch.Tensor:
        """An obstacle body's drift [f(s) + g(s) k(s, p_goal), 0] [..., body_dim]."""

    def body_readout(self, z: torch.Tensor, *, barrier: bool = False) -> torch.Tensor:
        """Readouts [..., readout_dim] of bodies: position at ``robot.pos``, velocity at ``vel``."""

    def body_readout_casadi(self, z: Any, *, barrier: bool = False) -> Any:
        """Symbolic readouts [readout_dim, M] of bodies [body_dim, M]."""

    def agent_drift_casadi(self, z: Any) -> Any:
        """Symbolic agent drifts [body_dim, M]."""

    def obstacle_drift_casadi(self, z: Any) -> Any:
        """Symbolic obstacle drifts [body_dim, M]."""

    def input_gradient_casadi(self, grad: Any, z: Any) -> Any:
        """Gradients [body_dim, M] times the agent's input matrix: [nu, M]."""

    def f_casadi(self, x: Any) -> Any:
        """Symbolic drift f(x) [nx] of the full state."""

    def g_casadi(self, x: Any) -> Any:
        """Symbolic input matrix g(x) [nx, nu] (the agent's rows only)."""


@runtime_checkable
class LinearPairSystem(PairSystem, Protocol):
    """A full system whose bodies move by block matrices (a :class:`LinearRobot`'s).

    agent z' = F_agent z + G_agent u, obstacle z' = F_obstacle z.
    """

    F_agent: np.ndarray
    """[body_dim, body_dim]."""
    F_obstacle: np.ndarray
    """[body_dim, body_dim]: A - B K on the state, B K P on the goal."""
    G_agent: np.ndarray
    """[body_dim, nu]."""


class PairBarrier(Protocol):
    """A barrier of pairs, h(x) = min_k h_k(z_agent, z_obstacle_k), as a torch module."""

    collision_radius: float
    """The distance at which two bodies are in contact."""

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """h [B, N] of full states x [B, nx], one value per obstacle."""

    def pairs(self, z_agent: torch.Tensor, z_obstacle: torch.Tensor) -> torch.Tensor:
        """h_k of pairs of bodies [..., body_dim]: [...]."""

    def pairs_casadi(self, z_agent: Any, z_obstacle: Any) -> Any:
        """h_k as a CasADi expression [1, M] of pairs [body_dim, M]."""

    @property
    def has_casadi_form(self) -> bool:
        """Whether :meth:`pairs_casadi` is written."""

    def pair_lie_derivatives(
        self,
        z_agent: torch.Tensor,
        z_obstacle: torch.Tensor,
        *,
        create_graph: bool = False,
        obstacles: Any = ...,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """h, L_f h [P] and L_g h [P, nu] of P pairs under an obstacle model."""  # fmt: skip

    def obstacle_gradients(
        self, z_agent: torch.Tensor, z_obstacle: torch.Tensor, *, create_graph: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """dh_k/dp_o and dh_k/dv_o [P, dim]: in the obstacle's position and velocity."""

    def parameters(self) -> Any:
        """The torch parameters (their dtype is the filters' differentiable dtype)."""

    def double(self) -> PairBarrier:
        """The barrier in float64 (the filters' copy)."""

    def eval(self) -> PairBarrier:
        """The barrier in evaluation mode."""
