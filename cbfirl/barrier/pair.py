r"""One agent-obstacle pair of a robot in the verifier's coordinates: w = (q, r).

The learned barrier h_w reads a pair through its relative readout q = rho_o - rho_a (the
barrier's ``feature_dim`` components: position, velocity, then what else it reads). Under
a constant-velocity obstacle (its position moving at its readout velocity, the rest of its
state held) and an agent s' = f(s) + g(s) u,

    q_pos' = q_vel,     q_rest' = -J_rest(s) (f(s) + g(s) u),    J = d rho / d s,

the position's rows exact because a robot's readout velocity is its position's rate (checked
at random states), and the rest a function of the agent's state: q' = A q + d(r) + G(r) u
(:mod:`solvers.certify`). r is the agent's state components that d and G vary with (found at
random states); the others range over their box of the data without being split, so that a
certificate holds for all of them. For a linear robot whose obstacle moves as its own drift
without input (the racecar), r is empty and q' = A q - B u.

d and G are bounded from the robot's one definition (:meth:`ControlAffineRobot.dynamics` and
:meth:`~ControlAffineRobot.readout`) evaluated in interval arithmetic (:data:`INTERVAL`), J
from the readout's forward-mode gradient bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cbfirl.barrier.models import Barrier
from cbfirl.data import Dataset
from cbfirl.systems.robots import TORCH, ControlAffineRobot, Ops, stack_torch
from solvers.certify import ConstantRates, LinearRates, PairDynamics, doomed, network_barrier
from solvers.config import UsageError
from solvers.intervals import Bounds, interval_dot


def _no_atan2(*_):
    raise UsageError("--certify: the robot's dynamics use atan2, which has no interval form here")


def _sqrt(x: Bounds) -> Bounds:
    """sqrt of what a robot only ever takes it of, a non-negative quantity.

    x >= 0 on real states, so raising the low end to 0 keeps the value's interval sound; the
    derivative's bound is infinite where it reaches 0 (a readout's derivative then bounds
    nothing, and is never certified: NaN compares false).
    """
    x = x.at_least(0.0)
    root_lo, root_hi = x.lo.sqrt(), x.hi.sqrt()
    return x._chain(root_lo, root_hi, 0.5 / root_hi, 0.5 / root_lo)


INTERVAL = Ops("interval", Bounds.sin, Bounds.cos, Bounds.tanh, _sqrt, _no_atan2)
"""A robot's components as :class:`solvers.intervals.Bounds` (one quantity each)."""
CHECK_STATES = 256
"""Random agent states at which the readout's rates are checked and r is found."""


@dataclass(frozen=True)
class RobotRates:
    """d(r) = -J_rest f and G(r) = -J_rest g of any control-affine robot's pair (0 on q_pos).

    The agent's state s [n] has its components ``split`` from the box (r) and the others
    anywhere in [lo, hi] (their intervals in the bounds, their centre at points).
    """

    robot: ControlAffineRobot
    nq: int
    """The relative readout's components."""
    split: tuple[int, ...]
    """The state components of r."""
    lo: np.ndarray
    hi: np.ndarray
    """The agent's state box [n] (r's entries replaced by each box's)."""

    @property
    def dims(self) -> int:
        """The components of r."""
        return len(self.split)

    def _states(self, r_lo: torch.Tensor, r_hi: torch.Tensor) -> tuple:
        """The agent state's boxes [B, n] of boxes of r."""
        lo = torch.as_tensor(self.lo, dtype=torch.float64).repeat(len(r_lo), 1)
        hi = torch.as_tensor(self.hi, dtype=torch.float64).repeat(len(r_lo), 1)
        lo[:, list(self.split)], hi[:, list(self.split)] = r_lo, r_hi
        return lo, hi

    def bounds(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple:
        """d's and G's intervals: the readout's gradient bounds times f's and g's."""
        s = Bounds.of_box(*self._states(lo, hi))
        comps = [s[i : i + 1] for i in range(self.robot.n)]
        rho = self.robot.readout(comps, INTERVAL)
        f, g = self.robot.dynamics(comps, INTERVAL)
        b, n, m, dim = len(lo), self.robot.n, self.robot.m, self.robot.dim
        zero = torch.zeros(b, n, dtype=torch.float64)
        f_lo, f_hi = _ends(f, b)  # [B, n]
        g_ends = [_ends([row[k] for row in g], b) for k in range(m)]  # m x ([B, n], [B, n])
        d_lo, d_hi = (torch.zeros(b, self.nq, dtype=torch.float64) for _ in range(2))
        g_lo, g_hi = (torch.zeros(b, self.nq, m, dtype=torch.float64) for _ in range(2))
        for i in range(dim, self.nq):
            j_lo, j_hi = (rho[i].glo[:, 0], rho[i].ghi[:, 0]) if isinstance(rho[i], Bounds) else (
                zero, zero)  # fmt: skip
            lo_i, hi_i = interval_dot(j_lo, j_hi, f_lo, f_hi)
            d_lo[:, i], d_hi[:, i] = -hi_i, -lo_i
            for k, (c_lo, c_hi) in enumerate(g_ends):
                lo_k, hi_k = interval_dot(j_lo, j_hi, c_lo, c_hi)
                g_lo[:, i, k], g_hi[:, i, k] = -hi_k, -lo_k
        return d_lo, d_hi, g_lo, g_hi

    def at(self, r: torch.Tensor) -> tuple:
        """d and G at the states with r's components, the others at their box's centre."""
        s = torch.as_tensor((self.lo + self.hi) / 2, dtype=torch.float64).repeat(len(r), 1)
        s[:, list(self.split)] = r.double()
        d, g = readout_rates(self.robot, s, self.nq)
        return d, g


def _ends(components: list, b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The intervals [B, len] of components that are Bounds or numbers."""
    lo, hi = [], []
    for c in components:
        if isinstance(c, Bounds):
            lo.append(c.lo[:, 0])
            hi.append(c.hi[:, 0])
        else:
            lo.append(torch.full((b,), float(c), dtype=torch.float64))
            hi.append(lo[-1])
    return torch.stack(lo, 1), torch.stack(hi, 1)


def readout_rates(robot: ControlAffineRobot, s: torch.Tensor, nq: int):
    """d = -J f and G = -J g [P, nq], [P, nq, m] at states s [P, n], 0 on the position's rows."""
    with torch.enable_grad():
        return _readout_rates(robot, s.detach().double().requires_grad_(True), nq)


def _readout_rates(robot: ControlAffineRobot, s: torch.Tensor, nq: int):
    _, f, g, jacs = _readout_jacobian(robot, s, range(robot.dim, nq))
    d = torch.zeros(len(s), nq, dtype=torch.float64)
    big = torch.zeros(len(s), nq, robot.m, dtype=torch.float64)
    for i, jac in zip(range(robot.dim, nq), jacs, strict=True):
        d[:, i] = -(jac * f).sum(1).detach()
        big[:, i] = -torch.einsum("pn,pnm->pm", jac, g).detach()
    return d, big


def _readout_jacobian(robot: ControlAffineRobot, s: torch.Tensor, rows) -> tuple:
    """rho(s), f(s), g(s) and d rho_i / ds [P, n] for each i of ``rows`` at states s."""
    rho = stack_torch(robot.readout(list(s.unbind(-1)), TORCH), s)
    f, g = robot.dynamics_torch(s)
    jacs = []
    for i in rows:
        (jac,) = torch.autograd.grad(rho[:, i].sum(), s, retain_graph=True, allow_unused=True)
        jacs.append(torch.zeros_like(s) if jac is None else jac)
    return rho, f, g, jacs


def _agent_states(system, data: Dataset) -> torch.Tensor:
    return system.bodies(data.states.double())[:, 0, : system.robot.n]


def _check_readout(robot: ControlAffineRobot, s: torch.Tensor) -> None:
    """The two facts the relative form rests on, at states s: else a UsageError."""
    s = s.detach().double().requires_grad_(True)
    rho, f, g, jacs = _readout_jacobian(robot, s, range(robot.readout_dim))
    u = (torch.rand(len(s), robot.m, dtype=torch.float64) * 2 - 1) * torch.as_tensor(robot.u_max)
    rate = f + (g @ u[..., None])[..., 0]
    for i, jac in enumerate(jacs):
        if i < robot.dim and not torch.allclose((jac * rate).sum(1), rho[:, robot.dim + i],
                                                atol=1e-9):  # fmt: skip
            raise UsageError(f"--certify: robot {robot.name}'s readout velocity is not its "
                             "position's rate, so a constant-velocity pair has no relative "
                             "form")  # fmt: skip
        if i >= robot.dim and jac[:, robot.pos].abs().max() > 0:
            raise UsageError(f"--certify: robot {robot.name}'s readout beyond its position "
                             "depends on the position, so a pair has no relative form")  # fmt: skip


def _varying(robot: ControlAffineRobot, s: torch.Tensor, nq: int) -> tuple[int, ...]:
    """The state components that d or G change with, each moved at random at states s."""
    gen = torch.Generator().manual_seed(1)
    d0, g0 = readout_rates(robot, s, nq)
    found = []
    for j in range(robot.n):
        moved = s.clone()
        moved[:, j] += torch.randn(len(s), generator=gen, dtype=torch.float64)
        d1, g1 = readout_rates(robot, moved, nq)
        if not (torch.allclose(d0, d1, atol=1e-12) and torch.allclose(g0, g1, atol=1e-12)):
            found.append(j)
    return tuple(found)


def is_racecar_like(robot) -> bool:
    """A linear robot s = (p, v) with s' = [v, B u]: its obstacle moves as its own drift."""
    if not hasattr(robot, "A") or not robot.readout_is_state or robot.feature_dim != robot.n:
        return False
    drift = np.zeros((robot.n, robot.n))
    drift[robot.pos, robot.vel] = np.eye(robot.dim)
    return robot.n == 2 * robot.dim and np.allclose(drift, robot.A)


def pair_dynamics(system, barrier: Barrier, data: Dataset | None = None,
                  margin: float = 0.1, *, known: bool = False) -> PairDynamics:  # fmt: skip
    """The pair's q' = A q + d(r) + G(r) u: a UsageError where it has no such form.

    ``data`` and ``margin``: the agent's state box (the demonstrations' widened by
    ``margin`` per side) that r and the unsplit components range over; without data the
    robot's form is checked at standard normal states only (the box then is theirs).
    ``known``: the obstacle on its own controller towards its goal (:func:`known_pair`).
    """
    robot = system.robot
    layers = [m for m in barrier.net if not isinstance(m, torch.nn.Tanh)]
    if type(barrier).pairs is not Barrier.pairs or not all(
        isinstance(m, torch.nn.Linear) for m in layers
    ):
        raise UsageError("--certify: the barrier must be cbfirl.barrier.Barrier's tanh network")
    nq = robot.feature_dim
    if nq < 2 * robot.dim:
        raise UsageError(f"--certify: robot {robot.name}'s barrier reads no velocity")
    a = np.zeros((nq, nq))
    a[robot.pos, robot.vel] = np.eye(robot.dim)
    common = dict(u_max=np.asarray(robot.u_max, dtype=float), pos=robot.pos, vel=robot.vel,
                  radius=barrier.collision_radius)  # fmt: skip
    if known:
        return known_pair(system, common)
    if is_racecar_like(robot):
        return PairDynamics(robot.A, ConstantRates(robot.B), **common)
    gen = torch.Generator().manual_seed(0)
    if data is None:
        lo = hi = np.zeros(robot.n)
        s = torch.randn(CHECK_STATES, robot.n, generator=gen, dtype=torch.float64)
    else:
        lo, hi = _widened(_agent_states(system, data), margin)
        s = torch.as_tensor(lo) + torch.as_tensor(hi - lo) * torch.rand(
            CHECK_STATES, robot.n, generator=gen, dtype=torch.float64)  # fmt: skip
    _check_readout(robot, s)
    rates = RobotRates(robot, nq, _varying(robot, s, nq), lo, hi)
    r = torch.as_tensor(np.stack([lo, hi]))[:, list(rates.split)]
    try:  # the interval form is tried once here, so that a robot it fails on is refused early
        rates.bounds(r[:1], r[1:])
    except (TypeError, ValueError, RuntimeError) as e:
        raise UsageError(f"--certify: robot {robot.name}'s dynamics have no interval form "
                         f"here ({e})") from e
    return PairDynamics(a, rates, **common)


def known_pair(system, common: dict) -> PairDynamics:
    r"""The pair under the ``known`` model of a linear robot on its LQR controller.

    The obstacle moves as o' = (A - B K) s_o + B K P g_o (its own controller towards its
    goal g_o, :class:`cbfirl.systems.LinearFullSystem`), so with s_o = q + s_a

        q' = (A - B K) q - B K (s_a - P g_o) - B u,

    r = s_a - P g_o: the agent's state less the obstacle goal's reference (the goal at rest).
    """
    robot = system.robot
    if not (hasattr(system, "F_obstacle") and robot.readout_is_state
            and robot.feature_dim == robot.n):  # fmt: skip
        raise UsageError(f"--certify-model known: robot {robot.name} is not linear with its "
                         "state as readout, so its obstacles' own controller has no linear "
                         "pair form here")  # fmt: skip
    n = robot.n
    return PairDynamics(system.F_obstacle[:n, :n], LinearRates(-robot.B @ robot.K, robot.B),
                        **common)  # fmt: skip


def _pair_r(system, dyn: PairDynamics, z: torch.Tensor) -> torch.Tensor:
    """r of every pair of bodies z [B, N + 1, body_dim]: [B, N, dims]."""
    n = system.robot.n
    agent = z[:, :1, :n].expand(-1, z.shape[1] - 1, -1)
    if isinstance(dyn.rates, LinearRates):  # known: s_a - P g_o
        goal = z[:, 1:, n:]
        return agent - goal @ torch.as_tensor(system.robot.P.T, dtype=z.dtype)
    return agent[..., list(dyn.rates.split)]


def _widened(x: torch.Tensor, margin: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = x.min(0).values.numpy(), x.max(0).values.numpy()
    return lo - margin * (hi - lo), hi + margin * (hi - lo)


def pair_domain(system, data: Dataset, margin: float,
                dyn: PairDynamics | None = None) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The box of the demonstrations' w = (q, r), widened by ``margin`` per side.

    q = rho_o - rho_a over every obstacle of every state; r the agent's components.
    """
    z = system.bodies(data.states.double())
    rho = system.body_readout(z, barrier=True)
    q = (rho[:, 1:] - rho[:, :1]).reshape(-1, rho.shape[-1])
    lo, hi = _widened(q, margin)
    if dyn is None or not dyn.rates.dims:
        return lo, hi
    r_lo, r_hi = _widened(_pair_r(system, dyn, z).reshape(-1, dyn.rates.dims), margin)
    return np.concatenate([lo, r_lo]), np.concatenate([hi, r_hi])


def pair_value(barrier: Barrier):
    """h at points w [P, nq + dims]: the barrier's network on the relative readout w[:, :nq]."""
    nq = len(barrier.scale)

    def h(w: torch.Tensor) -> torch.Tensor:
        return barrier.net(barrier._features(w[:, :nq])).squeeze(-1)

    return h


def pair_functions(system, barrier: Barrier):
    """h's bounds over boxes of w (:func:`solvers.certify.network_barrier`) and h at points."""
    linear = [m for m in barrier.net if isinstance(m, torch.nn.Linear)]
    layers = [(m.weight.detach().double(), m.bias.detach().double()) for m in linear]
    bounds = network_barrier(layers, barrier.scale.double(), barrier.collision_radius,
                             system.robot.pos)  # fmt: skip
    return bounds, pair_value(barrier)


def coordinates(system, dyn: PairDynamics) -> dict:
    """How a full state maps to w = (q, r), in words and numbers, for a certificate's JSON."""
    robot = system.robot
    names = (robot.state_names[: dyn.nq] if robot.readout_is_state
             else [f"rho_{i}" for i in range(dyn.nq)])  # fmt: skip
    out = {
        "q": f"q = rho(obstacle)[:{dyn.nq}] - rho(agent)[:{dyn.nq}], the relative readout "
        f"({', '.join(names)}; rho is robot {robot.name}'s readout, position then velocity)",
        "r": [],
    }
    if isinstance(dyn.rates, LinearRates):
        out["r"] = [f"agent.{name} - P goal_obstacle" for name in robot.state_names]
    if isinstance(dyn.rates, RobotRates):
        rates = dyn.rates
        out["r"] = [f"agent.{robot.state_names[j]}" for j in rates.split]
        out["agent_box"] = {
            "components": list(robot.state_names),
            "lo": rates.lo.tolist(), "hi": rates.hi.tolist(),
            "meaning": "the agent's other state components range over this box unsplit: "
            "a certified box holds for all of them",
        }  # fmt: skip
    return out


def doomed_states(system, dyn: PairDynamics, x: torch.Tensor) -> int | None:
    """How many states x [B, nx] have a pair that collides whatever the input.

    :func:`solvers.certify.doomed` on every agent-obstacle pair; None where it does not apply.
    """
    rho = system.body_readout(system.bodies(x.double()), barrier=True)
    q = (rho[:, 1:] - rho[:, :1]).reshape(-1, rho.shape[-1])
    found = doomed(q, dyn)
    return None if found is None else int(found.reshape(len(x), -1).any(1).sum())
