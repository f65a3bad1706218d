"""Control-affine robots, x' = f(x) + g(x) u, and the full agent-plus-obstacles system.

Two modules: the robots, each written once over an array namespace, and their registry
(:mod:`cbfirl.systems.robots`); the full system of an agent and N obstacles of one robot
(:mod:`cbfirl.systems.full`). Their public names are this package's.
"""

from cbfirl.systems.full import FullSystem, LinearFullSystem, make_system, rows_times
from cbfirl.systems.robots import (
    BUILT_IN_ROBOTS,
    CASADI,
    ROBOTS,
    TORCH,
    ControlAffineRobot,
    LinearRobot,
    Ops,
    PlanarQuadrotor,
    Unicycle,
    register_robot,
)

__all__ = [
    "BUILT_IN_ROBOTS", "CASADI", "ROBOTS", "TORCH", "ControlAffineRobot", "FullSystem",
    "LinearFullSystem", "LinearRobot", "Ops", "PlanarQuadrotor", "Unicycle", "make_system",
    "register_robot", "rows_times",
]  # fmt: skip
