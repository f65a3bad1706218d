"""The safe expert: the nominal LQR controller behind a model-based shooting shield.

At every step the shield predicts the obstacles over a horizon of H steps, by default
with their known drift (the other obstacle models are those of :mod:`solvers.obstacles`),
and scores C candidate manoeuvres of the agent, each "hold the input u_c for the first
``hold`` steps, then follow the nominal LQR": a candidate is safe when its
predicted distance to every obstacle stays above ``collision_radius + margin``. The
expert applies the nominal input when its own candidate (u_c = u_nom) is safe, else the
safe candidate closest to the nominal input (minimal intervention, as a CBF-QP would),
else the candidate with the largest predicted clearance. All episodes and candidates
are evaluated in one tensor.

Why shooting rather than a CBF QP or MPC: the drone's position has mixed relative degree
(z' ' = u2 but x''' = u0), so a higher-order CBF on the distance loses control authority
whenever the agent and an obstacle fly at one height, and a nonlinear MPC solved with
ipopt per state costs milliseconds, hours for the 10^5 states of a demonstration set.
The shield uses the exact input bounds and the exact obstacle motion on both robots,
and on 500 episodes per env it meets the calibration targets (`docs/results.md`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import ClassVar

import torch

from cbfirl.envs import BatchedEnv, EnvSetting
from cbfirl.systems import FullSystem, make_system
from solvers.config import require
from solvers.obstacles import (
    ACCELERATION_FLAGS,
    DEFAULT_ACCELERATION,
    ObstacleModel,
    ObstacleModelName,
)


@dataclass(frozen=True)
class ShieldConfig:
    """Parameters of the expert's shooting shield, in steps and map units."""

    horizon_s: float = 1.5
    """Prediction horizon in seconds."""
    hold_s: float = 0.5
    """How long each candidate holds its input before handing back to the nominal."""
    margin: float = 0.5
    """Extra clearance beyond the collision radius, as a fraction of that radius."""
    directions: int = 16
    """Candidate input directions (in the plane for 2-D robots, around each axis for 3-D)."""
    magnitudes: tuple[float, ...] = (0.5, 1.0)
    """Candidate input magnitudes as fractions of the input bound."""
    obstacle_model: ObstacleModelName = "known"
    """How the shield predicts the obstacles (:mod:`solvers.obstacles`): ``known`` (their
    drift to their goals, the oracle the demonstrations were made with),
    ``constant-velocity``, or ``bounded`` (a clearance kept from a tube about the
    constant-velocity paths, of radius a_max t^2 / 2)."""
    obstacle_acceleration: float = DEFAULT_ACCELERATION
    """a_max of the ``bounded`` model, map units per s^2 (the agent's own input bound)."""
    FLAG_NEEDS: ClassVar[dict] = ACCELERATION_FLAGS
    """The flag of the bound is refused with a model that does not read it."""

    def __post_init__(self) -> None:
        require(self, positive=("horizon_s", "hold_s", "directions"), nonnegative=("margin",))
        require(self, fraction=("magnitudes",))
        ObstacleModel(self.obstacle_model, self.obstacle_acceleration)  # checks both


def candidate_inputs(u_max: torch.Tensor, config: ShieldConfig) -> torch.Tensor:
    """Fixed candidate inputs [C, nu] inside the input box: zero plus directions x magnitudes."""
    m = u_max.numel()
    angles = torch.arange(config.directions) * (2 * math.pi / config.directions)
    if m == 2:
        dirs = torch.stack([torch.cos(angles), torch.sin(angles)], -1)
    else:  # the 26 directions of a cube's faces, edges and corners, plus a finer ring in xy
        cube = torch.tensor(list(itertools.product((-1.0, 0.0, 1.0), repeat=m)))
        cube = cube[cube.abs().sum(-1) > 0]
        ring = torch.zeros(config.directions, m)
        ring[:, 0], ring[:, 1] = torch.cos(angles), torch.sin(angles)
        dirs = torch.cat([cube / cube.norm(dim=-1, keepdim=True), ring])
    # scale unit directions so the largest component reaches the bound, times magnitude
    dirs = dirs / dirs.abs().amax(-1, keepdim=True)
    cands = [torch.zeros(1, m)] + [dirs * a * u_max for a in config.magnitudes]
    return torch.cat(cands)


class Expert:
    """Safe expert policy for one environment setting.

    Parameters
    ----------
    system
        The full system of the environment.
    setting
        The environment setting (collision radius).
    config
        Shield parameters.
    """

    def __init__(
        self, system: FullSystem, setting: EnvSetting, *, config: ShieldConfig | None = None
    ) -> None:
        self.system = system
        self.setting = setting
        self.config = config or ShieldConfig()
        self.agent = make_system(system.robot, num_obstacles=0)
        self.horizon = max(1, round(self.config.horizon_s / system.dt))
        self.hold = max(1, round(self.config.hold_s / system.dt))
        self.candidates = candidate_inputs(system.u_max, self.config)
        self.safe_distance = setting.collision_radius * (1 + self.config.margin)
        config = self.config
        self.obstacles = ObstacleModel(config.obstacle_model, config.obstacle_acceleration)
        # the bounded model's tube radius at each predicted step (zero for the others)
        steps = torch.arange(1, self.horizon + 1, dtype=torch.float32)
        self.tube = self.obstacles.tube(system.dt * steps)[0]

    @classmethod
    def for_env(cls, env: BatchedEnv, *, config: ShieldConfig | None = None) -> Expert:
        """The expert of a batched environment."""
        return cls(env.system, env.setting, config=config)

    @torch.no_grad()
    def predict_obstacles(self, x: torch.Tensor) -> torch.Tensor:
        """Obstacle positions [H, B, N, dim] over the horizon, by the shield's obstacle model.

        They ignore the agent.
        """
        system = self.system
        if not self.obstacles.uses_goal:
            bodies = system.bodies(x)[:, 1:]
            return self.obstacles.paths(system, bodies, self.horizon)[1:, ..., system.robot.pos]
        out, u = [], torch.zeros(x.shape[0], system.nu)
        for _ in range(self.horizon):
            x = system.step(x, u)
            out.append(system.positions(x)[:, 1:])
        return torch.stack(out)

    @torch.no_grad()
    def clearance(
        self, x: torch.Tensor, u_first: torch.Tensor, obstacles: torch.Tensor
    ) -> torch.Tensor:
        """Predicted minimum distance [B, C] to any obstacle for candidate inputs [B, C, nu].

        Under the bounded model, to the nearest point of each obstacle's tube.
        """
        agent, pos = self.agent, self.system.robot.pos
        za = x[:, None, : self.system.body_dim].expand(-1, u_first.shape[1], -1)
        nearest = torch.full(u_first.shape[:2], math.inf)
        for t in range(self.horizon):
            u = u_first if t < self.hold else agent.nominal(za)
            za = agent.step(za, u)
            d = (za[..., None, pos] - obstacles[t][:, None]).norm(dim=-1) - self.tube[t]
            nearest = torch.minimum(nearest, d.min(-1).values)
        return nearest

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Expert input [B, nu] at full states x [B, nx]."""
        u = self.system.nominal(x)
        obstacles = self.predict_obstacles(x)
        unsafe = self.clearance(x, u[:, None], obstacles)[:, 0] <= self.safe_distance
        if not unsafe.any():
            return u
        # score every candidate only where the nominal input is not safe
        x, u_nom, obstacles = x[unsafe], u[unsafe], obstacles[:, unsafe]
        cands = self.candidates[None].expand(x.shape[0], -1, -1)
        clearance = self.clearance(x, cands, obstacles)
        safe = clearance > self.safe_distance
        deviation = (cands - u_nom[:, None]).square().sum(-1)
        # the safe candidate nearest the nominal input; if none is safe, the most clearance
        score = torch.where(safe, deviation, math.inf)
        best = torch.where(safe.any(-1), score.argmin(-1), clearance.argmax(-1))
        u[unsafe] = cands[torch.arange(x.shape[0]), best]
        return u
