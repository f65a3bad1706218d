"""Control-affine robots, s' = f(s) + g(s) u, each written once, and their registry.

A robot is written once, as :meth:`ControlAffineRobot.dynamics` over an array namespace
(:data:`TORCH` or :data:`CASADI`): the same lines give the batched, differentiable torch
form that the environments and the losses step, and the CasADi form that the symbolic
solvers differentiate, so the two cannot disagree. Its nominal controller defaults to
python-control's LQR on the linearisation at rest (CasADi's Jacobians); a robot whose
linearisation is not controllable there (a unicycle) gives its own.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from solvers.config import first_line

if TYPE_CHECKING:
    pass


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


def casadi_module() -> Any:
    """CasADi, imported on first use."""
    import casadi as ca  # on first use: importing the envs should not load CasADi

    return ca


class _CasadiFunction:
    """``casadi.<name>``, imported when first called."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __call__(self, *args):
        return getattr(casadi_module(), self.name)(*args)


TORCH = Ops("torch", torch.sin, torch.cos, torch.tanh, torch.sqrt, torch.atan2)
"""Torch: components are tensors of any batch shape."""
CASADI = Ops("casadi", *(_CasadiFunction(f) for f in ("sin", "cos", "tanh", "sqrt", "atan2")))
"""CasADi: components are SX or MX rows [1, M], one column per state."""


def stack_torch(components: Sequence, like: torch.Tensor) -> torch.Tensor:
    """Stack torch components (numbers broadcast) along a new last axis."""
    shape = like.shape[:-1]
    return torch.stack(
        [c if isinstance(c, torch.Tensor) else like.new_full(shape, float(c)) for c in components],
        dim=-1,
    ).expand(*shape, len(components))


def stack_casadi(components: Sequence, columns: int):
    """Stack CasADi rows (numbers broadcast) into a matrix [len, columns]."""
    ca = casadi_module()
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
        ca = casadi_module()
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
        ca = casadi_module()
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
        rows = [stack_torch(row, s) for row in g]
        return stack_torch(f, s), torch.stack(rows, dim=-2)

    def dynamics_casadi(self, s) -> tuple[Any, Any]:
        """f [n, 1] and g [n, m] of one symbolic state s [n, 1]."""
        ca = casadi_module()
        f, g = self.dynamics([s[i] for i in range(self.n)], CASADI)
        return stack_casadi(f, 1), ca.horzcat(*[stack_casadi(c, 1) for c in zip(*g, strict=True)])

    def controller_torch(self, s: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """k(s, goal) [..., m] of states s [..., n] and goal positions [..., dim]."""
        return stack_torch(self.controller(list(s.unbind(-1)), list(goal.unbind(-1)), TORCH), s)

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
