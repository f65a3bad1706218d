"""Control-affine robots, x' = f(x) + g(x) u, and the full agent-plus-obstacles system.

A robot is written once, as :meth:`ControlAffineRobot.dynamics` over an array namespace
(:data:`TORCH` or :data:`CASADI`): the same lines give the batched, differentiable torch
form that the environments and the losses step, and the CasADi form that the symbolic
solvers differentiate, so the two cannot disagree. Its nominal controller defaults to
python-control's LQR on the linearisation at rest (CasADi's Jacobians); a robot whose
linearisation is not controllable there (a unicycle) gives its own.

The *full system* stacks the agent and N obstacles. Every body carries its robot state
followed by its goal position (constant, zero derivative), so that the obstacles, which
track their own goals with the nominal controller k(s, goal), move by a known drift of
the full state and the observation of the agent is a function of x alone::

    body state z = [s, p_goal]
    agent:     z' = [f(s) + g(s) u, 0]
    obstacle:  z' = [f(s) + g(s) k(s, p_goal), 0]

Obstacles are not subject to input limits, which keeps their drift smooth and exactly
known (the unicycle's and the quadrotor's controllers saturate smoothly themselves).
Integration is explicit Euler, x_{t+1} = x_t + dt x'_t, as in MACBF. Linear robots
(:class:`LinearRobot`: the racecar and the drone) get :class:`LinearFullSystem`, the same
equations as block matrices with faster products.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg
import torch

from solvers.config import first_line

if TYPE_CHECKING:
    import casadi as ca


# ---- the array namespaces a robot is written over ------------------------------------
@dataclass(frozen=True)
class Ops:
    """Elementwise functions of one array library, for :meth:`ControlAffineRobot.dynamics`.

    A robot's components are arrays of this library (torch tensors [...], or CasADi rows
    [1, M] of M states) or plain numbers, which broadcast.
    """

    name: str
    sin: Callable
    cos: Callable
    tanh: Callable
    sqrt: Callable
    atan2: Callable


def _casadi() -> Any:
    import casadi as ca  # on first use: importing the envs should not load CasADi

    return ca


class _CasadiFunction:
    """``casadi.<name>``, imported when first called."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __call__(self, *args):
        return getattr(_casadi(), self.name)(*args)


TORCH = Ops("torch", torch.sin, torch.cos, torch.tanh, torch.sqrt, torch.atan2)
"""Torch: components are tensors of any batch shape."""
CASADI = Ops("casadi", *(_CasadiFunction(f) for f in ("sin", "cos", "tanh", "sqrt", "atan2")))
"""CasADi: components are SX or MX rows [1, M], one column per state."""


def _stack_torch(components: Sequence, like: torch.Tensor) -> torch.Tensor:
    """Stack torch components (numbers broadcast) along a new last axis."""
    shape = like.shape[:-1]
    return torch.stack(
        [c if isinstance(c, torch.Tensor) else like.new_full(shape, float(c)) for c in components],
        dim=-1,
    ).expand(*shape, len(components))


def _stack_casadi(components: Sequence, columns: int):
    """Stack CasADi rows (numbers broadcast) into a matrix [len, columns]."""
    ca = _casadi()
    rows = [
        c
        if isinstance(c, ca.SX | ca.MX | ca.DM) and c.shape[1] == columns
        else ca.repmat(c, 1, columns)
        for c in components
    ]
    return ca.vertcat(*rows)


# ---- robots ---------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class ControlAffineRobot:
    """A control-affine robot s' = f(s) + g(s) u: subclass it and write :meth:`dynamics`.

    The first ``dim`` state components are the position in the workspace. What policies
    and the barrier see of a body is its :meth:`readout`, position first, then velocity.
    """

    name: str
    """Robot name, e.g. ``"unicycle"``: the key of :func:`register_robot`."""
    state_names: tuple[str, ...]
    """Names of the state components (their number is the state dimension n)."""
    dt: float
    """Euler integration step in seconds."""
    u_max: np.ndarray
    """Symmetric input bound, ``-u_max <= u <= u_max`` element-wise (its length is m)."""
    dim: int
    """Workspace dimension: the first ``dim`` state components are the position."""
    lqr_q: np.ndarray | None = None
    """State weight of the default LQR controller (None: the identity)."""
    lqr_r: np.ndarray | None = None
    """Input weight of the default LQR controller (None: the identity)."""

    # -- what a robot writes ------------------------------------------------------------
    def dynamics(self, s: Sequence, ops: Ops) -> tuple[list, list[list]]:
        """f(s) as n components and g(s) as n rows of m components.

        ``s`` is the state as n components of ``ops``' library; the result may mix them
        with plain numbers. The one definition of the robot's motion.
        """
        raise NotImplementedError(f"{type(self).__name__} must define dynamics(s, ops)")

    def controller(self, s: Sequence, goal: Sequence, ops: Ops) -> list:
        """The nominal goal-reaching input k(s, goal) as m components.

        By default LQR on the linearisation at rest: u = u_eq - K (s - s_ref(goal)),
        s_ref the goal position at rest. A robot whose linearisation is not controllable
        overrides this.
        """
        ref = [*goal, *([0.0] * (self.n - self.dim))]
        err = [si - ri for si, ri in zip(s, ref, strict=True)]
        k, u_eq = self.K, self.u_equilibrium
        return [
            u_eq[i] - sum(k[i, j] * err[j] for j in range(self.n) if k[i, j] != 0.0)
            for i in range(self.m)
        ]

    def readout(self, s: Sequence, ops: Ops) -> list:
        """What the observation and the barrier see of a body: position, velocity, rest.

        By default the state itself (its components after the position must then start
        with the velocity).
        """
        return list(s)

    def with_velocity(self, s: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        """States s [..., n] with their workspace velocity set to ``velocity`` [..., dim].

        By default the velocity is the state slice after the position; a robot whose
        readout is not its state overrides this.
        """
        if not self.readout_is_state:
            raise NotImplementedError(f"{type(self).__name__} must define with_velocity")
        s = s.clone()
        s[..., self.vel] = velocity
        return s

    barrier_width: int | None = None
    """How many readout components the barrier's pair features use (None: all)."""

    # -- derived ----------------------------------------------------------------------------
    @property
    def n(self) -> int:
        """State dimension."""
        return len(self.state_names)

    @property
    def m(self) -> int:
        """Input dimension."""
        return len(self.u_max)

    @property
    def pos(self) -> slice:
        """Slice of the position components, of the state and of the readout alike."""
        return slice(0, self.dim)

    @property
    def vel(self) -> slice:
        """Slice of the velocity components of the readout."""
        return slice(self.dim, 2 * self.dim)

    @cached_property
    def readout_dim(self) -> int:
        """Number of readout components."""
        return len(self.readout(list(torch.zeros(self.n)), TORCH))

    @property
    def feature_dim(self) -> int:
        """Readout components in the barrier's pair features."""
        return self.barrier_width or self.readout_dim

    @property
    def readout_is_state(self) -> bool:
        """Whether the readout is the state itself (then the velocity is a state slice)."""
        return type(self).readout is ControlAffineRobot.readout

    @cached_property
    def u_equilibrium(self) -> np.ndarray:
        """u_eq with f(s_0) + g(s_0) u_eq = 0 at rest at the origin (least squares)."""
        f, g = self.dynamics_numpy(np.zeros(self.n))
        return np.linalg.lstsq(g, -f, rcond=None)[0]

    @cached_property
    def linearisation(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of s' = f(s) + g(s) u at rest at the origin with u_eq, by CasADi."""
        ca = _casadi()
        s, u = ca.SX.sym("s", self.n), ca.SX.sym("u", self.m)
        f, g = self.dynamics_casadi(s)
        sdot = f + ca.mtimes(g, u)
        fn = ca.Function("linearise", [s, u], [ca.jacobian(sdot, s), ca.jacobian(sdot, u)])
        a, b = fn(np.zeros(self.n), self.u_equilibrium)
        return np.asarray(a), np.asarray(b)

    @cached_property
    def K(self) -> np.ndarray:
        """LQR gain [m, n] of :attr:`linearisation` with weights ``lqr_q``, ``lqr_r``."""
        import control  # on first use: importing the envs should not load python-control

        a, b = self.linearisation
        q = np.eye(self.n) if self.lqr_q is None else self.lqr_q
        r = np.eye(self.m) if self.lqr_r is None else self.lqr_r
        if np.linalg.matrix_rank(control.ctrb(a, b)) < self.n:
            raise ValueError(
                f"robot {self.name!r}: its linearisation at rest is not controllable, so it "
                "has no LQR controller; give it a controller(s, goal, ops)"
            )
        gain, _, _ = control.lqr(a, b, q, r)
        return np.asarray(gain)

    def _checked_dynamics(self, s: torch.Tensor, where: str):
        """f, g of states ``s`` as the filters call it (on tensors that require grad).

        Any warning is an error: numpy called on a tensor fails there, and on a CasADi
        value it warns; the first line of either is the ValueError's message.
        """
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                f, g = self.dynamics_torch(s.clone().requires_grad_(True))
        except Exception as err:  # noqa: BLE001 - any failure of user code is the message
            raise ValueError(f"{where}: dynamics(s, ops) failed: {first_line(err)}") from None
        if f.shape != s.shape:
            raise ValueError(f"{where}: f has {f.shape[-1]} components, the state has {self.n}")
        if g.shape != (*s.shape, self.m):
            raise ValueError(
                f"{where}: g must be {self.n} rows of {self.m} inputs, got shape "
                f"{tuple(g.shape[1:])}"
            )
        return f.detach(), g.detach()

    def _check_symbolic(self, s: torch.Tensor, f: torch.Tensor, g: torch.Tensor, where: str):
        """The CasADi form of the dynamics built, warning-free, and equal to the torch form."""
        ca = _casadi()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                sym = ca.SX.sym("s", self.n)
                f_sym, g_sym = self.dynamics_casadi(sym)
                fg = ca.Function("fg", [sym], [f_sym, g_sym]).map(len(s))
                f_ca, g_ca = (np.asarray(v) for v in fg(s.numpy().T))
        except Exception as err:  # noqa: BLE001 - any failure of user code is the message
            raise ValueError(
                f"{where}: dynamics(s, ops) failed on CasADi symbols: {first_line(err)}"
            ) from None
        g_ca = g_ca.reshape(self.n, len(s), self.m).transpose(1, 0, 2)
        for name, torch_form, casadi_form in (("f", f, f_ca.T), ("g", g, g_ca)):
            if not np.allclose(torch_form.numpy(), casadi_form, rtol=1e-9, atol=1e-9):
                raise ValueError(
                    f"{where}: the torch and CasADi forms of {name} differ: a function called "
                    "outside ops (math, numpy) gives one of them other values"
                )

    # -- the two forms of the one definition --------------------------------------------
    def dynamics_torch(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """f [..., n] and g [..., n, m] of states s [..., n]."""
        f, g = self.dynamics(list(s.unbind(-1)), TORCH)
        rows = [_stack_torch(row, s) for row in g]
        return _stack_torch(f, s), torch.stack(rows, dim=-2)

    def dynamics_casadi(self, s) -> tuple[Any, Any]:
        """f [n, 1] and g [n, m] of one symbolic state s [n, 1]."""
        ca = _casadi()
        f, g = self.dynamics([s[i] for i in range(self.n)], CASADI)
        return _stack_casadi(f, 1), ca.horzcat(*[_stack_casadi(c, 1) for c in zip(*g, strict=True)])

    def controller_torch(self, s: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """k(s, goal) [..., m] of states s [..., n] and goal positions [..., dim]."""
        return _stack_torch(self.controller(list(s.unbind(-1)), list(goal.unbind(-1)), TORCH), s)

    def dynamics_numpy(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """f [n] and g [n, m] of one state s [n] (float64, through the torch form)."""
        f, g = self.dynamics_torch(torch.as_tensor(s, dtype=torch.float64))
        return f.numpy(), g.numpy()

    def check(self) -> None:
        """Raise a one-line ``ValueError`` naming what is wrong with this definition."""
        where = f"robot {self.name!r}"
        if self.dim < 1 or self.dim > self.n:
            raise ValueError(f"{where}: dim = {self.dim} must be within 1..n = {self.n}")
        if self.dt <= 0 or not math.isfinite(self.dt):
            raise ValueError(f"{where}: dt must be a positive number, got {self.dt}")
        u_max = np.asarray(self.u_max, dtype=float)
        if u_max.ndim != 1 or not (np.isfinite(u_max).all() and (u_max > 0).all()):
            raise ValueError(f"{where}: u_max must be a vector of positive numbers, got {u_max}")
        gen = torch.Generator().manual_seed(0)
        # states of every size a scene reaches (positions across a large map, fast bodies)
        scales = torch.tensor([1.0, 10.0, 100.0], dtype=torch.float64).repeat_interleave(16)
        s = torch.randn(len(scales), self.n, generator=gen, dtype=torch.float64) * scales[:, None]
        f, g = self._checked_dynamics(s, where)
        if not (torch.isfinite(f).all() and torch.isfinite(g).all()):
            bad = s[~(torch.isfinite(f).all(-1) & torch.isfinite(g).flatten(1).all(-1))]
            first = bad[bad.abs().max(-1).values.argmin()].numpy()
            raise ValueError(
                f"{where}: f or g is not finite at some states, e.g. s = {first.round(3)}"
            )
        self._check_symbolic(s, f, g, where)
        read = self.readout(list(s.unbind(-1)), TORCH)
        if len(read) < 2 * self.dim:
            raise ValueError(f"{where}: the readout must hold position and velocity first")
        rest = torch.zeros(1, self.n, dtype=torch.float64)
        u = self.controller_torch(rest, torch.full((1, self.dim), 0.5, dtype=torch.float64))
        if u.shape[-1] != self.m or not torch.isfinite(u).all():
            raise ValueError(f"{where}: the controller must give {self.m} finite inputs")
        if (u.abs() > torch.as_tensor(u_max) + 1e-9).any():
            raise ValueError(
                f"{where}: the nominal controller commands {u.numpy().ravel().round(3)} "
                f"from rest 0.5 from its goal, outside the bounds +-{u_max}"
            )


@dataclass(frozen=True, kw_only=True)
class LinearRobot(ControlAffineRobot):
    """A linear robot s' = A s + B u, with the position then the velocity first in s."""

    A: np.ndarray
    """Continuous-time state matrix [n, n]."""
    B: np.ndarray
    """Continuous-time input matrix [n, m]."""

    def dynamics(self, s: Sequence, ops: Ops) -> tuple[list, list[list]]:
        """f = A s and g = B, component by component."""
        n, m = self.n, self.m
        f = [sum(self.A[i, j] * s[j] for j in range(n) if self.A[i, j] != 0.0) for i in range(n)]
        return f, [[float(self.B[i, j]) for j in range(m)] for i in range(n)]

    @cached_property
    def linearisation(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) themselves."""
        return np.asarray(self.A, dtype=float), np.asarray(self.B, dtype=float)

    @property
    def position(self) -> tuple[int, ...]:
        """Indices of the position components of the state."""
        return tuple(range(self.dim))

    @property
    def velocity(self) -> tuple[int, ...]:
        """Indices of the velocity components of the state."""
        return tuple(range(self.dim, 2 * self.dim))

    @cached_property
    def P(self) -> np.ndarray:
        """Map [n, dim] from a goal position to the reference state (that position at rest)."""
        p = np.zeros((self.n, self.dim))
        p[range(self.dim), range(self.dim)] = 1.0
        return p


@dataclass(frozen=True, kw_only=True)
class Unicycle(ControlAffineRobot):
    r"""A unicycle-type car: s = (x, y, theta, v), u = (a, omega).

        x' = v cos theta,  y' = v sin theta,  theta' = omega,  v' = a.

    Its linearisation at rest is not controllable (no sideways motion), so its nominal
    controller steers a look-ahead point q = p + l (cos theta, sin theta), which is fully
    actuated (feedback linearisation): q' = v e + l omega e_perp, with e the heading.
    """

    lookahead: float = 0.05
    """l, the look-ahead distance of the steered point (map units): the car stops this far
    from its goal, half the cars' success radius."""
    gain: float = 1.0
    """Position gain of the look-ahead point, 1/s (its desired velocity is -gain (q - goal))."""
    speed_gain: float = 4.0
    """Speed-tracking gain, 1/s: a = speed_gain (v_des - v)."""
    top_speed: float = 0.5
    """The controller's desired speed saturates smoothly at this (map units per s)."""
    barrier_width: int | None = 4

    def dynamics(self, s, ops):
        """f = (v cos theta, v sin theta, 0, 0), g = [[0, 0], [0, 0], [0, 1], [1, 0]]."""
        _, _, theta, v = s
        return [v * ops.cos(theta), v * ops.sin(theta), 0.0, 0.0], [
            [0.0, 0.0],
            [0.0, 0.0],
            [0.0, 1.0],
            [1.0, 0.0],
        ]

    def controller(self, s, goal, ops):
        """Feedback linearisation of the look-ahead point, saturated by tanh."""
        x, y, theta, v = s
        c, sn = ops.cos(theta), ops.sin(theta)
        l_, k, vmax = self.lookahead, self.gain, self.top_speed
        # desired velocity of q, saturated in each axis so that commands stay bounded
        qx = vmax * ops.tanh(-k * (x + l_ * c - goal[0]) / vmax)
        qy = vmax * ops.tanh(-k * (y + l_ * sn - goal[1]) / vmax)
        v_des = c * qx + sn * qy
        omega = (-sn * qx + c * qy) / l_
        a = self.speed_gain * (v_des - v)
        amax, wmax = (float(b) for b in self.u_max)
        return [amax * ops.tanh(a / amax), wmax * ops.tanh(omega / wmax)]

    def with_velocity(self, s: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        """Heading along ``velocity`` [..., 2] and speed its norm (heading kept at rest)."""
        s = s.clone()
        speed = velocity.norm(dim=-1)
        moving = speed > 0
        s[..., 2] = torch.where(moving, torch.atan2(velocity[..., 1], velocity[..., 0]), s[..., 2])
        s[..., 3] = speed
        return s

    def readout(self, s, ops):
        """(x, y, v cos theta, v sin theta, cos theta, sin theta)."""
        x, y, theta, v = s
        c, sn = ops.cos(theta), ops.sin(theta)
        return [x, y, v * c, v * sn, c, sn]


@dataclass(frozen=True, kw_only=True)
class PlanarQuadrotor(ControlAffineRobot):
    r"""The planar quadrotor of safe-control-gym: s = (x, z, vx, vz, theta, omega).

    Inputs are the two rotors' thrusts about hover, u = (T1, T2) - T_hover (normalised by
    the mass, m/s^2), so that u = 0 hovers::

        vx' = (T1 + T2) sin theta,   vz' = (T1 + T2) cos theta - gravity,
        omega' = (T2 - T1) arm / inertia,

    g depends on the attitude theta: the thrust acts along the body axis.
    """

    gravity: float = 9.81
    """Gravitational acceleration, m/s^2."""
    arm_over_inertia: float = 10.0
    """Arm length over the moment of inertia per unit mass, 1/m."""

    def dynamics(self, s, ops):
        """f = (vx, vz, T_h 2 sin th, T_h 2 cos th - grav, omega, 0); g by the body axis."""
        _, _, vx, vz, theta, omega = s
        sn, c = ops.sin(theta), ops.cos(theta)
        hover = self.gravity / 2  # each rotor's thrust at hover
        k = self.arm_over_inertia
        f = [vx, vz, 2 * hover * sn, 2 * hover * c - self.gravity, omega, 0.0]
        g = [[0.0, 0.0], [0.0, 0.0], [sn, sn], [c, c], [0.0, 0.0], [-k, k]]
        return f, g

    def controller(self, s, goal, ops):
        """LQR on the linearisation at hover, saturated by tanh to the input bounds."""
        u = super().controller(s, goal, ops)
        return [float(b) * ops.tanh(ui / float(b)) for ui, b in zip(u, self.u_max, strict=True)]


def _racecar() -> LinearRobot:
    # 2D double integrator of MACBF's cars: d/dt [p, v] = [v, a].
    a = np.zeros((4, 4))
    a[0, 2] = a[1, 3] = 1.0
    b = np.zeros((4, 2))
    b[2, 0] = b[3, 1] = 1.0
    return LinearRobot(
        name="racecar",
        A=a,
        B=b,
        dt=0.1,
        # MACBF had no limits; 2 units/s^2 per axis is ~2x the largest LQR command of a
        # crossing, so braking from the top speed (~0.6) takes under 0.1 units.
        u_max=np.full(2, 2.0),
        dim=2,
        lqr_q=np.eye(4),
        lqr_r=np.eye(2),
        state_names=("px", "py", "vx", "vy"),
    )


def _drone() -> LinearRobot:
    # MACBF's 8-D drone: p' = v, (vx, vy)' = (s6, s7), vz' = u2, (s6, s7)' = (u0, u1).
    a = np.zeros((8, 8))
    a[0, 3] = a[1, 4] = a[2, 5] = 1.0
    a[3, 6] = a[4, 7] = 1.0
    b = np.zeros((8, 3))
    b[6, 0] = b[7, 1] = b[5, 2] = 1.0
    return LinearRobot(
        name="drone",
        A=a,
        B=b,
        dt=0.05,
        # Tilt rate (u0, u1) and vertical acceleration (u2) limits; LQR crossings of the
        # 8 m map command at most ~1.5, leaving the rest for avoidance.
        u_max=np.full(3, 2.0),
        dim=3,
        lqr_q=np.eye(8),
        lqr_r=np.eye(3),
        state_names=("x", "y", "z", "vx", "vy", "vz", "s6", "s7"),
    )


def _unicycle() -> Unicycle:
    # Acceleration 2 units/s^2 as the racecar's; turn rate 4 rad/s turns round in 0.8 s.
    return Unicycle(
        name="unicycle",
        dt=0.1,
        u_max=np.array([2.0, 4.0]),
        dim=2,
        state_names=("px", "py", "theta", "v"),
    )


def _quadrotor() -> PlanarQuadrotor:
    # Thrust about hover of +-4 m/s^2 per rotor (0.18-1.8 times hover). dt 0.05, so that
    # the predictive filter's 10 steps look 0.5 s ahead; the Euler step's closed loop under
    # the LQR stays stable (its slowest pole 0.95).
    return PlanarQuadrotor(
        name="quadrotor",
        dt=0.05,
        u_max=np.array([4.0, 4.0]),
        dim=2,
        lqr_q=np.diag([1.0, 1.0, 1.0, 1.0, 0.1, 0.1]),
        lqr_r=np.eye(2),
        state_names=("x", "z", "vx", "vz", "theta", "omega"),
    )


ROBOTS: dict[str, ControlAffineRobot] = {}
"""Every registered robot by name: the built-in ones, then any a plugin registers."""


def register_robot(robot: ControlAffineRobot, *, replace: bool = False) -> ControlAffineRobot:
    """Check a robot's definition and register it under its name; returns it.

    Raises a one-line ``ValueError`` naming what is wrong (see
    :meth:`ControlAffineRobot.check`), or when the name is taken and ``replace`` is off.
    """
    if not isinstance(robot, ControlAffineRobot):
        raise ValueError(f"a robot must be a ControlAffineRobot, got {type(robot).__name__}")
    if robot.name in ROBOTS and not replace and ROBOTS[robot.name] != robot:
        raise ValueError(f"a robot named {robot.name!r} is already registered")
    robot.check()
    ROBOTS[robot.name] = robot
    return robot


BUILT_IN_ROBOTS: dict[str, ControlAffineRobot] = {
    r.name: r for r in (_racecar(), _drone(), _unicycle(), _quadrotor())
}
"""The robots this package ships, as it ships them."""
ROBOTS.update(BUILT_IN_ROBOTS)


# ---- the full system ------------------------------------------------------------------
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
        return _stack_torch(read[: robot.feature_dim] if barrier else read, s[..., :1])

    def body_readout_casadi(self, z, *, barrier: bool = False):
        """Symbolic readouts [readout_dim, M] of bodies Z [body_dim, M]."""
        robot = self.robot
        if robot.readout_is_state:
            return z[: robot.n, :]
        read = robot.readout(self._casadi_rows(z)[: robot.n], CASADI)
        return _stack_casadi(read[: robot.feature_dim] if barrier else read, z.shape[1])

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
        return _stack_casadi([*f, *([0.0] * self.robot.dim)], z.shape[1])

    def input_gradient_casadi(self, grad, z):
        """grad [body_dim, M] times the agent's input matrix: L_g of M pairs [nu, M]."""
        ca = _casadi()
        _, g, _ = self._casadi_dynamics(z)
        cols = z.shape[1]
        out = []
        for j in range(self.nu):
            gj = _stack_casadi([g[i][j] for i in range(self.robot.n)], cols)
            out.append(ca.sum1(grad[: self.robot.n, :] * gj))
        return ca.vertcat(*out)

    def obstacle_drift_casadi(self, z):
        """Symbolic obstacle drifts [body_dim, M] of bodies Z [body_dim, M]."""
        f, g, rows = self._casadi_dynamics(z)
        n = self.robot.n
        u = self.robot.controller(rows[:n], rows[n:], CASADI)
        sdot = [f[i] + sum(g[i][j] * u[j] for j in range(self.nu)) for i in range(n)]
        return _stack_casadi([*sdot, *([0.0] * self.robot.dim)], z.shape[1])

    def f_casadi(self, x):
        """Symbolic drift f(x) [nx] from the one definition of the robot."""
        ca = _casadi()
        z = ca.reshape(x, self.body_dim, self.num_bodies)
        parts = [self.agent_drift_casadi(z[:, 0])]
        if self.num_obstacles:
            parts.append(self.obstacle_drift_casadi(z[:, 1:]))
        return ca.reshape(ca.horzcat(*parts), self.nx, 1)

    def g_casadi(self, x):
        """Symbolic input matrix g(x) [nx, nu]: the agent's rows only."""
        ca = _casadi()
        _, g, _ = self._casadi_dynamics(x[: self.body_dim])
        rows = [ca.horzcat(*[_stack_casadi([c], 1) for c in row]) for row in g]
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
        ca = _casadi()
        return ca.mtimes(ca.sparsify(ca.DM(self.A_full)), x)

    def g_casadi(self, x: ca.SX | ca.MX) -> ca.DM:
        """Symbolic input matrix g(x) = B_full [nx, nu] (constant)."""
        ca = _casadi()
        return ca.sparsify(ca.DM(self.B_full))

    def agent_drift_casadi(self, z):
        """F_agent Z [body_dim, M]."""
        ca = _casadi()
        return ca.mtimes(ca.sparsify(ca.DM(self.F_agent)), z)

    def input_gradient_casadi(self, grad, z):
        """G' grad [nu, M]."""
        ca = _casadi()
        return ca.mtimes(ca.sparsify(ca.DM(self.G_agent)).T, grad)

    def obstacle_drift_casadi(self, z):
        """F_obs Z [body_dim, M]."""
        ca = _casadi()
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
