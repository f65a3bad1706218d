"""A robot the package does not ship, defined and registered in one file.

A point mass with quadratic air drag, p' = v, v' = u - c |v| v: nonlinear, and its
linearisation at rest (the double integrator) is controllable, so it takes the default
nominal controller, LQR by python-control. Run a study on it with

    export CBFIRL_PLUGINS=tests/plugins/drag_car.py
    python -m studies.ablation --envs dragcar-8 --profile smoke
"""

from dataclasses import dataclass

import numpy as np

from cbfirl.envs import EnvSetting, register_setting
from cbfirl.systems import ControlAffineRobot, register_robot


@dataclass(frozen=True, kw_only=True)
class DragCar(ControlAffineRobot):
    """s = (px, py, vx, vy), u = (ax, ay); drag c |v| v slows it at speed."""

    drag: float = 2.0
    """c, the drag coefficient (1 / map unit): at the top speed 1 it takes 2 of the 2 m/s^2."""

    def dynamics(self, s, ops):
        """f = (v, -c |v| v), g = [0; I]."""
        _, _, vx, vy = s
        speed = ops.sqrt(vx * vx + vy * vy + 1e-9)
        f = [vx, vy, -self.drag * speed * vx, -self.drag * speed * vy]
        return f, [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]


ROBOT = register_robot(
    DragCar(name="dragcar", state_names=("px", "py", "vx", "vy"), dt=0.1,
            u_max=np.array([2.0, 2.0]), dim=2)
)  # fmt: skip
SETTING = register_setting(
    EnvSetting(name="dragcar-8", robot="dragcar", num_obstacles=8, horizon=100,
               collision_radius=0.07, success_radius=0.1, observation_radius=1.0,
               num_observed=12, map_size=1.0, min_agent_travel=0.5, min_obstacle_travel=0.3,
               start_separation=0.105, clearance=0.15)
)  # fmt: skip
