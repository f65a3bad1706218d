r"""What a safety mechanism assumes of the obstacles' motion: the obstacle models.

Each obstacle of an environment tracks its own goal (:mod:`solvers.protocols`), and the
goal is in the full state, so a mechanism that reads the state knows every obstacle's
future: the ``known`` model, an oracle. A robot in the world sees only where the bodies
around it are and how fast they move. The other two models use nothing else::

    known              o' = f(o) + g(o) k(o, p_goal)     the obstacle's own drift (the oracle)
    constant-velocity  p_o' = v_o, the rest held          each keeps the velocity it has now
    bounded            constant velocity, plus any |a_o| <= a_max in the workspace

The bounded model is robust: a mechanism keeps its condition for the worst acceleration.
For the CBF condition of the QP filter that is the robust term, exact in continuous time,

    L_f h - a_max |dh/dv_o| + L_g h u + alpha h >= 0,

and over a horizon (the predictive filter, the expert) a tube about the constant-velocity
path: after t seconds the obstacle is within r(t) = a_max t^2 / 2 of it, at a velocity within
a_max t of its own (:meth:`ObstacleModel.tube`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from solvers.config import ConfigError
from solvers.protocols import PairSystem

ObstacleModelName = Literal["known", "constant-velocity", "bounded"]
"""The obstacle models' names (the module docstring)."""
OBSTACLE_MODELS: tuple[str, ...] = ("known", "constant-velocity", "bounded")
"""Every obstacle model, the oracle first."""
DEFAULT_ACCELERATION = 2.0
"""a_max of the bounded model, map units per s^2: the input bound of the racecar, the
unicycle and the drone (2), so that a bounded obstacle may do what the agent can."""
ACCELERATION_FLAGS = {"obstacle_acceleration": ("obstacle_model", "bounded")}
"""The ``FLAG_NEEDS`` of a config with both fields (read by the command lines): a
bound given with another model would be ignored, so it is refused."""
MAX_ACCELERATION = 1e6
"""The largest a_max: past it no scene is changed (an obstacle may cross any map in a step),
while the robust rows a_max |dh/dv_o| and tubes a_max t^2 / 2 head for overflow."""


@dataclass(frozen=True)
class ObstacleModel:
    """An obstacle model of the module docstring and its bound on the acceleration."""

    kind: ObstacleModelName = "known"
    """``known`` (the oracle), ``constant-velocity`` or ``bounded``."""
    acceleration: float = DEFAULT_ACCELERATION
    """a_max of ``bounded``, map units per s^2 (unused by the other two)."""

    def __post_init__(self) -> None:
        if self.kind not in OBSTACLE_MODELS:
            raise ConfigError(
                "obstacle_model", f"must be one of {', '.join(OBSTACLE_MODELS)}, got {self.kind!r}"
            )
        if not 0 <= self.acceleration <= MAX_ACCELERATION:
            raise ConfigError(
                "obstacle_acceleration",
                f"must be a non-negative number up to {MAX_ACCELERATION:g}, "
                f"got {self.acceleration!r}",
            )

    @property
    def uses_goal(self) -> bool:
        """Whether the model reads the obstacles' goals (only the oracle does)."""
        return self.kind == "known"

    @property
    def robust(self) -> bool:
        """Whether a mechanism must hold its condition for the worst acceleration."""
        return self.kind == "bounded" and self.acceleration > 0

    def drift(self, system: PairSystem, z: torch.Tensor) -> torch.Tensor:
        """The rate [..., body_dim] an obstacle body z [..., body_dim] is assumed to move at.

        Under ``constant-velocity`` and ``bounded``: its position moves at its velocity
        (the robot's readout), every other component of its state and its goal held.
        """
        if self.kind == "known":
            return system.obstacle_drift(z)
        robot = system.robot
        rate = torch.zeros_like(z)
        rate[..., robot.pos] = system.body_readout(z)[..., robot.vel]
        return rate

    def drift_casadi(self, system: PairSystem, z):
        """The symbolic twin of :meth:`drift`: bodies Z [body_dim, M] -> rates [body_dim, M]."""
        if self.kind == "known":
            return system.obstacle_drift_casadi(z)
        import casadi as ca  # only the symbolic solvers ask for this form

        robot = system.robot
        velocity = system.body_readout_casadi(z)[robot.vel.start : robot.vel.stop, :]
        rest = ca.DM.zeros(system.body_dim - robot.dim, z.shape[1])
        return ca.vertcat(velocity, rest)

    def paths(self, system: PairSystem, z: torch.Tensor, steps: int) -> torch.Tensor:
        """Obstacle bodies z [..., body_dim] over ``steps`` Euler steps: [steps + 1, ...]."""
        out = [z]
        with torch.no_grad():
            for _ in range(steps):
                out.append(out[-1] + system.dt * self.drift(system, out[-1]))
        return torch.stack(out)

    def tube(self, seconds) -> tuple:
        """The tube's radii after ``seconds``: of the position, a t^2 / 2, and the velocity, a t.

        Both zero for the models that are not robust.
        """
        a = self.acceleration if self.robust else 0.0
        return 0.5 * a * seconds**2, a * seconds


KNOWN = ObstacleModel()
"""The oracle: every mechanism's model unless told otherwise."""
ORACLE_FIELDS = {"obstacle_model": KNOWN.kind, "obstacle_acceleration": KNOWN.acceleration}
"""A mechanism's obstacle-model fields at the oracle: what every cached dataset and run
before the models was made with, so that cache keys leave them out at these values."""
