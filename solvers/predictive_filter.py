r"""A predictive safety filter on the learned barrier (after Wabersich and Zeilinger).

The CBF-QP of :mod:`solvers.qp_filter` looks one step ahead, and where the policy pushes
the agent into an obstacle it cancels the push: the agent comes to rest before it, a
deadlock. This filter plans N steps ahead instead. Every obstacle's path is predicted
by the obstacle model of ``obstacle_model`` (:mod:`solvers.obstacles`: by default the
known drift of the full system, its tracking of its own goal), and where the
robot is linear the agent's predicted body is affine in the planned inputs,

    z_k = Phi_k z_0 + Gamma_k U,    U = (u_0, ..., u_{N-1});

a nonlinear robot's is so to first order about the current plan (Gamma_k = dz_k/dU
there, chained through the Euler step's Jacobians), relinearised at every SQP iteration.
Where u_ref held over the horizon keeps the discrete-time CBF condition along its own
path, u_ref passes unchanged. Elsewhere the filter solves

    minimise    |u_0 - u_ref|^2 + beta sum_{k >= 1} |u_k - u_ref|^2
                + lambda |p_N - p_goal|^2 + rho delta^2
    subject to  h_j(z_{k+1}, o_{j,k+1}) >= (1 - alpha dt) h_j(z_k, o_{j,k}) - delta,
                k = 0..N-1, j among the M obstacles nearest at k = 0,
                -u_max <= u_k <= u_max,   delta >= 0,

and applies u_0. The goal term (lambda) is what keeps the agent moving: where the policy
pushes into an obstacle, a stop before it is safe, but a plan round it ends nearer the
goal, so it costs less. The barrier makes the problem non-convex, and a local method
stays in the basin it starts in (the gap the policy drives into, or the stop). An SQP
iteration linearises h along the current plan, by exact gradients of the network, and
solves one QP per state and start (DAQP by default). The filter starts from several
plans (:meth:`PredictiveFilter.candidates`: u_ref held, the last plan shifted, a stop,
and a detour on either side), refines each by ``sqp_iterations`` iterations, and applies
the first input of the cheapest refined plan whose nonlinear condition holds along its
path. Two options buy time with answers (both off by default, as both let the agent stop
before a gap it could go round): the last plan, shifted, refined first and applied where
it keeps the condition and makes way to the goal (``warm_iterations``), and the choice
among the starts made after ``start_iterations`` iterations.

It keeps the barrier's condition, no more: where h >= 0 admits contacts (a learned
barrier's errors), a filter that drives along h = 0 meets them, and a smaller alpha
keeps it further inside (``docs/experiments.md``). :meth:`PredictiveFilter.reset`
forgets the last plans (a filter is built per batch of episodes).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import casadi as ca
import numpy as np
import torch

from solvers.config import ConfigError, memory_problem, require
from solvers.obstacles import (
    ACCELERATION_FLAGS,
    DEFAULT_ACCELERATION,
    ObstacleModel,
    ObstacleModelName,
)
from solvers.protocols import LinearPairSystem, PairBarrier, PairSystem
from solvers.qp import BatchProblem, check_backend, make_backend
from solvers.qp_filter import filter_inputs, filter_output
from solvers.symbolic import pairs_gradient_function


@dataclass(frozen=True)
class PredictiveConfig:
    """The predictive safety filter's settings (the one place their defaults live)."""

    horizon: int = 10
    """N, the planned steps: 1 s on the cars (dt 0.1), about their braking time from top
    speed; 0.5 s on the drone and the quadrotor (dt 0.05)."""
    alpha: float = 2.0
    """Class-K gain in 1/s of the discrete condition h_{k+1} >= (1 - alpha dt) h_k: the
    frontier's choice on validation episodes on both racecars (the fewest collisions at
    AIRL's success); on the drone no alpha keeps that success, and one value serves every
    env (``docs/experiments.md``)."""
    later_weight: float = 0.5
    """beta, the weight of the later inputs' distance to u_ref, against 1 for the first."""
    goal_weight: float = 30.0
    """lambda, the weight of the plan's final distance to the agent's goal, squared (in
    1/(map unit^2 s^4)): what makes a plan round an obstacle cost less than stopping
    before it, where u_ref pushes into it (10-100 all went round a closed gap, 0 did not:
    ``docs/experiments.md``)."""
    slack_weight: float = 1e6
    """rho, the weight of the squared slack: stiff, as the dual active-set method solves
    exactly; at the QP filter's 1e3 the condition went soft and no agent got round a
    closed gap (``docs/experiments.md``)."""
    max_constraints: int = 8
    """The obstacles nearest at the first step that get condition rows (the QP filter's)."""
    sqp_iterations: int = 3
    """Linearisations of h per step and start; the condition's residual along the plan is
    reported."""
    start_iterations: int = 3
    """Linearisations of h per start before each state's best start is chosen; the chosen
    one gets the rest of ``sqp_iterations``. All of them by default: with one, the choice
    is made too early and the agent stops before the closed gap at alpha 1 and 2, where
    every start iterated to the end goes round (``docs/experiments.md``)."""
    warm_iterations: int = 0
    """Linearisations of h of the last plan, shifted, tried before the multi-start. None
    by default: at alpha 1 the warm plan, creeping towards the goal, is kept where the
    multi-start goes round the closed gap (``docs/experiments.md``)."""
    detour_radii: float = 4.0
    """How far ahead the detour starts' waypoints lie, in collision radii (0.28 on the
    cars): about the width of a pair of obstacles to go round."""
    detour_angle: float = 60.0
    """The detour starts' turn from the line to the goal, either side (degrees)."""
    feasibility_tol: float = 1e-4
    """A plan is feasible when the condition's worst violation along its path (in h) is
    within this: three linearisations leave about 1e-5 where the condition is tight."""
    qp_backend: str = "daqp"
    """The horizon QPs' solver (:func:`solvers.qp.make_backend`): DAQP, called once per
    QP, solved them 7-8 times as fast as the vectorised ``goldfarb-idnani`` (the exact
    reference, which takes diagonal Hessians only, as here) and agrees with it to about
    1e-8 (``docs/experiments.md``)."""
    gradients: Literal["torch", "casadi"] = "torch"
    """How h and dh/dz are computed, both exact: ``torch`` (autograd of the network, the
    faster: CasADi's virtual machine took 80% of a step) or ``casadi`` (the barrier
    embedded in CasADi, :func:`solvers.symbolic.pairs_gradient_function`)."""
    obstacle_model: ObstacleModelName = "known"
    """What the plans assume of the obstacles' paths (:mod:`solvers.obstacles`): ``known``
    (their drift to their goals, the oracle every result before it used),
    ``constant-velocity``, or ``bounded`` (the condition kept on a tube about the
    constant-velocity paths, of the worst acceleration up to ``obstacle_acceleration``)."""
    obstacle_acceleration: float = DEFAULT_ACCELERATION
    """a_max of the ``bounded`` model, map units per s^2 (the agent's own input bound)."""
    FLAG_NEEDS: ClassVar[dict] = ACCELERATION_FLAGS
    """The flag of the bound is refused with a model that does not read it."""

    def __post_init__(self) -> None:
        require(
            self,
            positive=(
                "horizon",
                "alpha",
                "slack_weight",
                "max_constraints",
                "sqp_iterations",
                "start_iterations",
            ),
            nonnegative=(
                "later_weight",
                "goal_weight",
                "feasibility_tol",
                "detour_radii",
                "warm_iterations",
            ),
            finite=("detour_angle",),
        )
        ObstacleModel(self.obstacle_model, self.obstacle_acceleration)  # checks both
        if self.obstacle_model == "bounded" and self.gradients == "casadi":
            raise ConfigError(
                "gradients", "must be torch for the bounded obstacle model (its tube takes the"
                " barrier's gradient in the obstacle's position and velocity)"
            )  # fmt: skip
        if (problem := check_backend(self.qp_backend)) is not None:
            raise ConfigError("qp_backend", problem)

    def check_gain(self, system: PairSystem, *, prefix: str = "") -> None:
        """Raise a :class:`ConfigError` unless alpha dt <= 1 on ``system``.

        Past it the condition asks h_{k+1} >= a negative multiple of h_k.
        """
        if self.alpha * system.dt > 1:
            raise ConfigError(
                f"{prefix}alpha", f"must be at most 1 / dt = {1 / system.dt:g}, got {self.alpha:g}"
            )

    def check_for(self, system: PairSystem, batch: int, *, prefix: str = "") -> None:
        """Raise a :class:`ConfigError` where this config cannot filter ``batch`` states.

        The error's field is named with ``prefix`` (a command's flag prefix). The gain
        (:meth:`check_gain`), and memory: the condition's rows of every start's plan,
        [C B', N + 1, M, N nu] floats (C = :data:`STARTS`, B' the states refined at once,
        at most :data:`REFINE_CHUNK`), are held about four times over in a step of the SQP.
        """
        self.check_gain(system, prefix=prefix)
        n, m = self.horizon, min(self.max_constraints, system.num_obstacles)
        rows = STARTS * min(batch, REFINE_CHUNK) * (n + 1) * m * n * system.nu
        if (problem := memory_problem(4 * 8 * rows)) is not None:
            raise ConfigError(
                f"{prefix}horizon",
                f"{n} ({m} condition rows per step, {min(batch, REFINE_CHUNK)} states at "
                f"once) {problem}",
            )


PARTS = ("check", "starts", "linearise", "rows", "solve", "accept", "rest")
"""Where a call's time goes (``info["parts_s"]``): the check of u_ref held along its own
path (with the nearest obstacles' paths, found once a call), the SQP's starting plans,
the barrier and its gradient along the plans (its linearisation), the QPs' rows, their
solve, the acceptance of a refined plan (its residual and cost), and the rest (h now).
``info["stages_s"]`` splits the same seconds by :data:`STAGES`."""

STAGES = ("check", "warm", "multi-start", "rest")
"""The stages of a call (:meth:`PredictiveFilter.plan`): the check of u_ref held, the
warm start tried first, the multi-start where it was not taken, and the rest."""

STARTS = 5
"""The SQP's starts per state, at most (:meth:`PredictiveFilter.candidates`): u_ref held,
the last plan shifted, a stop and two detours."""

REFINE_CHUNK = 128
"""States refined at once, at most: a larger batch is refined in chunks of this many, as
each state's plans are its own. Above a study evaluation's 100 episodes, so that those
are refined in one pass, and small enough that a chunk's barrier pairs stay in cache: at
1024 states in one pass the linearisation cost about twice as much per refined state
(BENCHMARKS.md)."""


class PredictiveFilter:
    """The predictive safety filter of ``config`` on ``barrier`` for the full system ``system``.

    Called as the QP filter is, ``u, info = flt(x, u_ref)`` (:mod:`solvers.filters`).
    """

    def __init__(self, system: PairSystem, barrier: PairBarrier, config: PredictiveConfig) -> None:
        config.check_gain(system)
        self.system, self.barrier, self.config = system, barrier, config
        n, nu = config.horizon, system.nu
        self.m = min(config.max_constraints, system.num_obstacles)
        self.decay = 1.0 - config.alpha * system.dt
        self.obstacles = ObstacleModel(config.obstacle_model, config.obstacle_acceleration)
        # the tube's radii at steps 0..N of the plan (zero but for the bounded model)
        self._tube = self.obstacles.tube(system.dt * np.arange(n + 1))
        # a linear robot's path is affine in the plan with constant coefficients, built
        # once here; any other robot's is linearised along each plan (_nonlinear_path)
        self.linear = isinstance(system, LinearPairSystem)
        self._weights = np.r_[np.ones(nu), np.full((n - 1) * nu, config.later_weight)]
        self._u_max = np.tile(system.robot.u_max, n)
        self._P = np.diag(np.r_[np.ones(n * nu), 2.0])
        self._lb = np.r_[np.full(n * nu, -np.inf), 0.0]
        self._ub = np.full(n * nu + 1, np.inf)
        self._slack_scale = 1.0 / np.sqrt(config.slack_weight)
        self.backend = make_backend(
            config.qp_backend, num_vars=n * nu + 1, num_constraints=n * self.m + 2 * n * nu
        )
        self._gradients: dict[int, ca.Function] = {}
        self._last = None, None  # the last call's plans and residuals, for the warm start
        # the weights as they are now, in double precision (as the CasADi embedding)
        self._barrier64 = copy.deepcopy(barrier).double().eval()
        if self.linear:
            self._linear_model()

    def _linear_model(self) -> None:
        """Phi, Gamma and the cost's factor of a linear robot (module docstring)."""
        system, config = self.system, self.config
        n, nu, nb = config.horizon, system.nu, system.body_dim
        # agent: z_{k+1} = A z_k + B u_k (the Euler step of systems.step); obstacles: Ao
        a = self._agent_a = np.eye(nb) + system.dt * system.F_agent
        b = self._agent_b = system.dt * system.G_agent
        self._obstacle_step = np.eye(nb) + system.dt * system.F_obstacle
        powers = [np.linalg.matrix_power(a, k) for k in range(n + 1)]
        self._phi = np.stack(powers)  # [N + 1, nb, nb]
        self._gamma = np.zeros((n + 1, nb, n * nu))  # dz_k / dU
        for k in range(1, n + 1):
            for j in range(k):
                self._gamma[k, :, j * nu : (j + 1) * nu] = powers[k - 1 - j] @ b
        # the cost in U: sum_k w_k |u_k - u_ref|^2 + lambda |p_N - p_goal|^2, with
        # p_N = E (Phi_N z_0 + Gamma_N U), is 1/2 U' H U + q' U with a state-free H = L L';
        # in v = L' U it is 1/2 |v|^2 + (L^-1 q)' v, the unit Hessian the dual method takes
        self._goal_rows = self._gamma[n][list(range(nb))[system.robot.pos]]  # E Gamma_N
        self._inv_lt, self._box = self._factor(self._goal_rows)
        self._gamma_v = self._gamma[1:] @ self._inv_lt  # dz_k / dv, k >= 1

    def _factor(self, goal_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """L^-T of the cost's Hessian and the input bounds' rows in v, from E Gamma_N.

        ``goal_rows`` [..., dim, N nu] (one per state for a nonlinear robot): the Hessian
        2 (W + lambda (E Gamma_N)' E Gamma_N) = L L'. The bounds' rows are U = L^-T v
        within u_max; the slack y = sqrt(rho) delta keeps its own bound.
        """
        weights = np.diag(np.maximum(self._weights, 1e-4))
        gram = np.swapaxes(goal_rows, -1, -2) @ goal_rows
        inv_lt = np.swapaxes(
            np.linalg.inv(np.linalg.cholesky(2.0 * (weights + self.config.goal_weight * gram))),
            -1, -2,
        )  # fmt: skip
        box = np.concatenate([inv_lt, -inv_lt], axis=-2)
        return inv_lt, np.concatenate([box, np.zeros((*box.shape[:-1], 1))], axis=-1)

    @classmethod
    def from_config(
        cls,
        system: PairSystem,
        barrier: PairBarrier,
        config: PredictiveConfig,
        *,
        cache_dir: Path | None = None,
    ) -> PredictiveFilter:
        """The filter of ``config`` (:class:`solvers.filters.Filter`; it compiles nothing)."""
        return cls(system, barrier, config)

    def paths(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The agent's body now [B, nb] and the M nearest obstacles' paths [B, N + 1, M, nb]."""
        system, b = self.system, x.shape[0]
        z = x.reshape(b, system.num_bodies, system.body_dim)
        pos = system.robot.pos
        d2 = ((z[:, 1:, pos] - z[:, :1, pos]) ** 2).sum(-1)
        near = np.argsort(d2, axis=1, kind="stable")[:, : self.m]
        obstacles = np.take_along_axis(z[:, 1:], near[..., None], 1)  # [B, M, nb]
        if not self.linear or not self.obstacles.uses_goal:  # the model's drift, stepped
            start = torch.from_numpy(np.ascontiguousarray(obstacles))
            path = self.obstacles.paths(system, start, self.config.horizon)
            return z[:, 0], path.movedim(0, 1).numpy()
        path = [obstacles]
        for _ in range(self.config.horizon):
            path.append(path[-1] @ self._obstacle_step.T)
        return z[:, 0], np.stack(path, axis=1)

    def agent_path(self, z0: np.ndarray, plan: np.ndarray) -> np.ndarray:
        """The agent's predicted bodies [B, N + 1, nb] under inputs ``plan`` [B, N * nu]."""
        if not self.linear:
            return self._nonlinear_path(z0, plan, jacobian=False)[0]
        return np.einsum("kij,bj->bki", self._phi, z0) + np.einsum("kiu,bu->bki", self._gamma, plan)

    # ---- a nonlinear robot: its path and Gamma along a plan (torch, double precision) ---
    def _agent_step(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The agent body's Euler step z + dt (f(z) + g(z) u), as the full system steps it."""
        return z + self.system.dt * self.system.agent_rate(z, u)

    def _step_jacobian(self, z: torch.Tensor, u: torch.Tensor) -> np.ndarray:
        """dz_{k+1} / dz_k [B, nb, nb] of the agent's step at bodies z [B, nb], inputs u.

        One backward pass: the batch copied once per output, each copy's output summed.
        """
        nb = z.shape[-1]
        with torch.enable_grad():
            zr = z.detach().expand(nb, *z.shape).clone().requires_grad_(True)
            out = self._agent_step(zr, u.expand(nb, *u.shape))
            rows = torch.autograd.grad(torch.diagonal(out, dim1=0, dim2=2).sum(), zr)[0]
        return rows.transpose(0, 1).numpy()

    def _nonlinear_path(self, z0: np.ndarray, plan: np.ndarray, *, jacobian: bool):
        """The agent's bodies [B, N + 1, nb] under ``plan`` [B, N nu], and Gamma.

        Gamma [B, N + 1, nb, N nu] = dz_k / dU along the path (None without
        ``jacobian``), chained as Gamma_{k+1} = A_k Gamma_k + [0 .. dt g(z_k) .. 0].
        """
        n, nu, dt = self.config.horizon, self.system.nu, self.system.dt
        b, nb = z0.shape
        z = torch.from_numpy(np.ascontiguousarray(z0))
        u = torch.from_numpy(np.ascontiguousarray(plan)).reshape(b, n, nu)
        path, gamma = [z], np.zeros((b, n + 1, nb, n * nu)) if jacobian else None
        with torch.no_grad():
            for k in range(n):
                if jacobian:
                    gamma[:, k + 1] = self._step_jacobian(z, u[:, k]) @ gamma[:, k]
                    gamma[:, k + 1, :, k * nu : (k + 1) * nu] = dt * self.system.agent_input(z)
                z = self._agent_step(z, u[:, k])
                path.append(z)
        return torch.stack(path, dim=1).numpy(), gamma

    def _towards(self, z: np.ndarray, waypoint: np.ndarray) -> np.ndarray:
        """The robot's nominal input [B, nu] at bodies z towards ``waypoint`` [B, dim]."""
        robot = self.system.robot
        if self.linear:
            u = -(z[:, : robot.n] - waypoint @ robot.P.T) @ robot.K.T
        else:
            s, w = torch.from_numpy(z[:, : robot.n]), torch.from_numpy(waypoint)
            u = robot.controller_torch(s, w).numpy()
        return np.clip(u, -robot.u_max, robot.u_max)

    def barrier_along(
        self, agent: np.ndarray, obstacles: np.ndarray, *, gradient: bool = True, first: int = 0
    ):
        """h [B, K, M] along the paths and dh/dz_agent [B, K, M, nb], at steps first.. of the plan.

        The gradient is None without ``gradient``: the checks of a plan need h alone.
        Under the bounded obstacle model h is its worst case on the tube of radii r_k, w_k
        about each obstacle's path, to first order in them,

            h_k - r_k |dh/dp_o| - w_k |dh/dv_o|,

        and the gradient is h's own (the SQP linearises the margin as a constant; the
        acceptance of a plan checks the worst case itself).
        """
        b, k1, m, nb = obstacles.shape
        za = np.broadcast_to(agent[:, :, None], obstacles.shape).reshape(-1, nb)
        zo = obstacles.reshape(-1, nb)
        if self.config.gradients == "torch":
            z = torch.tensor(za, requires_grad=gradient)
            with torch.set_grad_enabled(gradient):
                h = self._barrier64.pairs(z, torch.from_numpy(zo))
            grad = torch.autograd.grad(h.sum(), z)[0].numpy() if gradient else None
            h = h.detach().numpy()
        else:
            pairs = za.shape[0]
            if pairs not in self._gradients:
                self._gradients[pairs] = pairs_gradient_function(self.barrier, nb, pairs)
            h, grad = self._gradients[pairs](za.T, zo.T)
            h, grad = np.asarray(h), (np.asarray(grad).T if gradient else None)
        h = h.reshape(b, k1, m)
        if self.obstacles.robust:
            dp, dv = self._barrier64.obstacle_gradients(torch.from_numpy(za), torch.from_numpy(zo))
            r, w = (radius[first : first + k1, None] for radius in self._tube)
            h = h - r * dp.norm(dim=-1).numpy().reshape(b, k1, m)
            h = h - w * dv.norm(dim=-1).numpy().reshape(b, k1, m)
        return h, None if grad is None else grad.reshape(b, k1, m, nb)

    def residual(self, x: np.ndarray, plan: np.ndarray, *, paths=None) -> np.ndarray:
        """The worst violation [B] of the (nonlinear) condition along a plan [B, N * nu].

        max over k, j of (1 - alpha dt) h_j(z_k) - h_j(z_{k+1}), clipped at 0. ``paths``:
        :meth:`paths` of ``x``, where the caller has them.
        """
        z0, obstacles = self.paths(x) if paths is None else paths
        h, _ = self.barrier_along(self.agent_path(z0, plan), obstacles, gradient=False)
        violation = self.decay * h[:, :-1] - h[:, 1:]
        return np.maximum(violation.reshape(len(x), -1).max(axis=1), 0.0)

    def reset(self) -> None:
        """Forget the last plans: the next call has no warm start."""
        self._last = None, None

    def shifted(self, plans: np.ndarray) -> np.ndarray:
        """Plans [B, N * nu] one step on: their inputs from the second, the last held."""
        nu = self.system.nu
        return np.concatenate([plans[:, nu:], plans[:, -nu:]], axis=1)

    def candidates(self, z0: np.ndarray, u_ref: np.ndarray, warm: np.ndarray | None) -> np.ndarray:
        """The SQP's starting plans [C, B, N * nu]: the candidates of the multi-start.

        u_ref held over the horizon; the last call's plans shifted by one step (when there
        are any); and closed-loop plans of the robot's LQR towards waypoints: its position
        now (a stop, the backup plan that is safe wherever the obstacles' own paths keep
        away), and points ``detour_radii`` collision radii ahead, turned by
        +-``detour_angle`` from the line to the goal in the horizontal plane (a way round
        on either side). From u_ref alone the SQP stays in the basin of the gap the
        policy drives into; from a stop, in the stop's.
        """
        n, robot = self.config.horizon, self.system.robot
        held = np.clip(np.tile(u_ref, n), -self._u_max, self._u_max)
        starts = [held]
        if warm is not None:
            starts.append(self.shifted(warm))
        pos = robot.pos
        p, goal = z0[:, pos], z0[:, robot.n :]
        reach = self.config.detour_radii * self.barrier.collision_radius
        ahead = (
            (goal - p) * reach / np.maximum(np.linalg.norm(goal - p, axis=1, keepdims=True), 1e-9)
        )
        waypoints = [p]
        for angle in (self.config.detour_angle, -self.config.detour_angle):
            c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
            turned = ahead.copy()
            turned[:, 0] = c * ahead[:, 0] - s * ahead[:, 1]
            turned[:, 1] = s * ahead[:, 0] + c * ahead[:, 1]
            waypoints.append(p + turned)
        for w in waypoints:
            z, plan = z0.copy(), []
            for _ in range(n):
                u = self._towards(z, w)
                plan.append(u)
                z = self._step(z, u)
            starts.append(np.concatenate(plan, axis=1))
        return np.stack(starts)

    def _step(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The agent's bodies [B, nb] one Euler step on under inputs u [B, nu]."""
        if not self.linear:
            with torch.no_grad():
                return self._agent_step(torch.from_numpy(z), torch.from_numpy(u)).numpy()
        return z @ self._agent_a.T + u @ self._agent_b.T

    def cost(self, z0: np.ndarray, u_ref: np.ndarray, plan: np.ndarray) -> np.ndarray:
        """The objective [B] of plans [B, N * nu], slack aside (module docstring)."""
        n, pos = self.config.horizon, self.system.robot.pos
        reference = np.tile(u_ref, n)
        final = self.agent_path(z0, plan)[:, -1, pos]
        goal = z0[:, self.system.robot.n :]
        return (self._weights * (plan - reference) ** 2).sum(1) + self.config.goal_weight * (
            (final - goal) ** 2
        ).sum(1)

    def plan(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, dict]:
        """The plans [B, N * nu] and what the SQP found (module docstring).

        The cheapest checks first. Where u_ref held over the horizon keeps the condition
        along its own path, the plan is that (u_ref passes unchanged). Elsewhere the last
        call's plan, shifted by one step, is refined by ``warm_iterations`` SQP iterations
        and taken where it keeps the condition along its path (or violates it no more than
        the plan it continues) and ends nearer the goal than the agent is now
        (:meth:`_warm`). Elsewhere every candidate start (:meth:`candidates`) is refined,
        and of each state's refined plans the filter takes the cheapest whose nonlinear
        condition holds along its path (residual within ``feasibility_tol``), or, where
        none does, the one of least residual (:meth:`_multi_start`).
        """
        b, n = x.shape[0], self.config.horizon
        t0 = time.perf_counter()
        held = np.clip(np.tile(u_ref, n), -self._u_max, self._u_max)
        bodies = self.paths(x)  # once per call: every start of a state shares its paths
        residual = self.residual(x, held, paths=bodies)
        plan = held.copy()
        stats = {"slack": np.zeros(b), "found": np.ones(b, bool), "residual": residual,
                 "start": np.full(b, -1), "refined": np.zeros(b, bool),
                 "warm": np.zeros(b, bool)}  # fmt: skip
        times, stages = dict.fromkeys(PARTS, 0.0), dict.fromkeys(STAGES, 0.0)
        times["check"] = stages["check"] = time.perf_counter() - t0
        refined = np.flatnonzero(residual > self.config.feasibility_tol)
        stats["refined"][refined] = True
        last, last_residual = self._last
        has_last = last is not None and last.shape == held.shape
        for first in range(0, len(refined), REFINE_CHUNK):
            act = refined[first : first + REFINE_CHUNK]
            warm = last[act] if has_last else None
            if warm is not None and self.config.warm_iterations:
                t1 = time.perf_counter()
                bound = np.maximum(last_residual[act], self.config.feasibility_tol)
                taken = self._warm(bodies, act, x, u_ref, warm, bound, plan, stats, times)
                stages["warm"] += time.perf_counter() - t1
                act, warm = act[~taken], warm[~taken]
            if len(act):
                t1 = time.perf_counter()
                self._multi_start(bodies, act, x, u_ref, warm, plan, stats, times)
                stages["multi-start"] += time.perf_counter() - t1
        self._last = plan, stats["residual"].copy()
        return plan, stats | {"times": times, "stages": stages, "paths": bodies}

    def _refine(self, bodies, act, u_ref, starts, times, iterations):
        """Every start [C, A, N * nu] of the states ``act`` refined: plans, SQP, paths.

        Returns the refined plans [C A, N * nu] (start-major), the SQP's slack and found,
        and the states' paths tiled to match; adds the SQP's seconds to ``times``.
        """
        t0 = time.perf_counter()
        c = len(starts)
        refs = np.tile(u_ref[act], (c, 1))
        tiled = np.tile(bodies[0][act], (c, 1)), np.tile(bodies[1][act], (c, 1, 1, 1))
        times["starts"] += time.perf_counter() - t0
        plans, sqp = self._sqp(tiled, refs, starts.reshape(c * len(act), -1), iterations)
        for part in ("linearise", "rows", "solve"):
            times[part] += sqp[part]
        return plans, sqp, tiled, refs

    def _warm(self, bodies, act, x, u_ref, warm, bound, plan, stats, times) -> np.ndarray:
        """The warm start tried first on the states ``act``: which of them it settled.

        One start and ``warm_iterations`` iterations instead of the multi-start's five
        starts. Its plan is taken where its residual is within ``bound`` (the larger of
        ``feasibility_tol`` and the residual of the plan it continues: where no plan kept
        the condition, the multi-start's least violation is not to grow) and it ends
        nearer the goal: a plan that keeps the condition but makes no way (a stop) is not
        taken from it, so that the multi-start can look for a way round, as it would
        have without the warm start.
        """
        plans, sqp, tiled, _ = self._refine(
            bodies, act, u_ref, self.shifted(warm)[None], times, self.config.warm_iterations
        )
        t0 = time.perf_counter()
        res = self.residual(x[act], plans, paths=tiled)
        pos, goal = self.system.robot.pos, tiled[0][:, self.system.robot.n :]
        final = self.agent_path(tiled[0], plans)[:, -1, pos]
        nearer = np.linalg.norm(final - goal, axis=1) < np.linalg.norm(
            tiled[0][:, pos] - goal, axis=1
        )
        taken = sqp["found"] & (res <= bound) & nearer
        done = act[taken]
        plan[done], stats["residual"][done], stats["start"][done] = plans[taken], res[taken], 1
        stats["warm"][done] = True
        stats["slack"][done], stats["found"][done] = sqp["slack"][taken], True
        times["accept"] += time.perf_counter() - t0
        return taken

    def _multi_start(self, bodies, act, x, u_ref, warm, plan, stats, times) -> None:
        """Every candidate start refined on the states ``act``; the best plan of each taken.

        Every start gets ``start_iterations`` SQP iterations; each state's best plan then
        (:meth:`_best`) gets the rest of ``sqp_iterations``, and is taken where that keeps
        the condition, or violates it less than before.
        """
        t0 = time.perf_counter()
        starts = self.candidates(bodies[0][act], u_ref[act], warm)
        times["starts"] += time.perf_counter() - t0
        first = min(self.config.start_iterations, self.config.sqp_iterations)
        plans, sqp, tiled, refs = self._refine(bodies, act, u_ref, starts, times, first)
        t1 = time.perf_counter()
        c, a = len(starts), np.arange(len(act))
        res = self.residual(np.tile(x[act], (c, 1)), plans, paths=tiled).reshape(c, -1)
        best = self._best(res, self.cost(tiled[0], refs, plans).reshape(c, -1))
        pick = best * len(act) + a
        plan[act], res = plans[pick], res[best, a]
        stats["slack"][act], stats["found"][act] = sqp["slack"][pick], sqp["found"][pick]
        stats["residual"][act], stats["start"][act] = res, best
        times["accept"] += time.perf_counter() - t1
        if first == self.config.sqp_iterations:
            return
        more, sqp, tiled, _ = self._refine(
            bodies, act, u_ref, plan[act][None], times, self.config.sqp_iterations - first
        )
        t2 = time.perf_counter()
        res_more = self.residual(x[act], more, paths=tiled)
        better = (res_more <= np.maximum(res, self.config.feasibility_tol)) & sqp["found"]
        done = act[better]
        plan[done], stats["residual"][done] = more[better], res_more[better]
        stats["slack"][done] = sqp["slack"][better]
        times["accept"] += time.perf_counter() - t2

    def _best(self, residual: np.ndarray, cost: np.ndarray) -> np.ndarray:
        """Each state's best of its refined plans [C, A] (residuals and costs).

        The cheapest that keeps the condition (residual within ``feasibility_tol``), or
        the one of least residual.
        """
        ok = residual <= self.config.feasibility_tol
        return np.where(ok.any(0), np.where(ok, cost, np.inf).argmin(0), residual.argmin(0))

    def _sqp(
        self, paths, u_ref: np.ndarray, plan: np.ndarray, iterations: int
    ) -> tuple[np.ndarray, dict]:
        """``iterations`` SQP iterations from plans [B, N * nu]: plans and slack.

        ``paths``: the states' :meth:`paths`, the agent's body and the obstacles' paths.
        Each iteration linearises h_k(U) ~ h_k + g_k Gamma_k (U - plan) at steps k >= 1
        (z_0 is fixed: Gamma_0 = 0, and h_0 does not move with the plan). A nonlinear
        robot's path is linearised along the plan too, z_k(U) ~ z_k + Gamma_k (U - plan),
        and so is its goal term, each iteration: Gamma, L and the bounds' rows per state.
        """
        start = time.perf_counter()
        n, nu, m = self.config.horizon, self.system.nu, self.m
        z0, obstacles = paths
        b = z0.shape[0]
        reference = np.tile(u_ref, n)
        pos = self.system.robot.pos
        goal = z0[:, self.system.robot.n :]  # each body carries its goal position
        q = np.zeros((b, n * nu + 1))
        # coeff U + delta + const >= 0, as G y <= h with y = [v, sqrt(rho) delta]: the
        # slack's column is the same at every iteration, and so, for a linear robot, are
        # the bounds' rows and q
        rows, bounds = n * m, 2 * n * nu
        G = np.zeros((b, rows + bounds, n * nu + 1))
        if self.linear:
            drift = np.einsum("ij,bj->bi", self._phi[n], z0)[:, pos]  # p_N under U = 0
            q_u = -2.0 * (self._weights * reference + self.config.goal_weight
                          * (goal - drift) @ self._goal_rows)  # fmt: skip
            q[:, :-1] = q_u @ self._inv_lt
            G[:, rows:] = self._box
        G[:, :rows, -1] = -self._slack_scale
        h_rows = np.empty((b, rows + bounds))
        h_rows[:, rows:] = np.r_[self._u_max, self._u_max]
        problem = BatchProblem(P=self._P, q=q, G=G, h=h_rows, lb=self._lb, ub=self._ub)
        h0, _ = self.barrier_along(z0[:, None], obstacles[:, :1], gradient=False)
        found = np.ones(b, dtype=bool)
        times = {"linearise": 0.0, "solve": 0.0}
        slack = np.zeros(b)
        for _ in range(iterations):
            t0 = time.perf_counter()
            if self.linear:
                moved = np.einsum("kiu,bu->bki", self._gamma[1:], plan)  # Gamma_k U, k >= 1
                agent = np.einsum("kij,bj->bki", self._phi[1:], z0) + moved
            else:
                path, gamma = self._nonlinear_path(z0, plan, jacobian=True)
                agent, moved = path[:, 1:], np.einsum("bkiu,bu->bki", gamma[:, 1:], plan)
                goal_rows = gamma[:, n][:, list(range(z0.shape[1]))[pos]]  # E Gamma_N
                inv_lt, G[:, rows:] = self._factor(goal_rows)
                drift = path[:, n, pos] - np.einsum("bdu,bu->bd", goal_rows, plan)
                q_u = -2.0 * (self._weights * reference + self.config.goal_weight
                              * np.einsum("bd,bdu->bu", goal - drift, goal_rows))  # fmt: skip
                q[:, :-1] = np.einsum("bu,buv->bv", q_u, inv_lt)
            h, grad = self.barrier_along(agent, obstacles[:, 1:], first=1)  # [B, N, M (, nb)]
            times["linearise"] += time.perf_counter() - t0
            # in v: the rows g_k Gamma_k L^-T, and h_k - g_k Gamma_k plan at the plan
            if self.linear:
                g_v = np.matmul(grad.transpose(1, 0, 2, 3).reshape(n, b * m, -1), self._gamma_v)
                g_v = g_v.reshape(n, b, m, -1).transpose(1, 0, 2, 3)  # [B, N, M, N nu]
            else:
                g_v = np.einsum("bkmi,bkiv->bkmv", grad, gamma[:, 1:] @ inv_lt[:, None])
            level = h - np.einsum("bkmi,bki->bkm", grad, moved)
            coeff = g_v.copy()
            coeff[:, 1:] -= self.decay * g_v[:, :-1]
            const = level.copy()
            const[:, 0] -= self.decay * h0[:, 0]
            const[:, 1:] -= self.decay * level[:, :-1]
            G[:, :rows, :-1] = -coeff.reshape(b, rows, -1)
            h_rows[:, :rows] = const.reshape(b, rows)
            t1 = time.perf_counter()
            sol = self.backend.solve_batch(problem)
            times["solve"] += time.perf_counter() - t1
            found &= sol.found
            solved = (
                sol.x[:, :-1] @ self._inv_lt.T
                if self.linear
                else np.einsum("buv,bv->bu", inv_lt, sol.x[:, :-1])
            )
            plan = np.where(sol.found[:, None], solved, plan)
            slack = np.where(sol.found, sol.x[:, -1] * self._slack_scale, slack)
        plan = np.clip(plan, -self._u_max, self._u_max)
        times["rows"] = time.perf_counter() - start - times["linearise"] - times["solve"]
        return plan, {**times, "slack": slack, "found": found}

    @staticmethod
    def _empty_info() -> dict:
        flags = {name: np.zeros(0, bool) for name in ("feasible", "solved", "refined")}
        values = {name: np.zeros(0) for name in ("slack", "h", "intervention", "residual")}
        zero = {"lie_s": 0.0, "solve_s": 0.0, "build_s": 0.0}
        return {**flags, **values, **zero, "parts_s": dict.fromkeys(PARTS, 0.0),
                "stages_s": dict.fromkeys(STAGES, 0.0)}  # fmt: skip

    def __call__(self, x, u_ref):
        """Filter inputs ``u_ref`` [B, nu] at full states ``x`` [B, nx]: the plans' first inputs.

        Returns ``u`` (torch in, torch out) and per state ``feasible`` (the plan's
        residual within ``feasibility_tol``), ``slack``, ``h`` (min over obstacles now),
        ``intervention`` (|u - u_ref|), ``solved`` (every QP solved), ``residual`` (the nonlinear
        condition's worst violation along the plan), ``refined`` (u_ref held failed its
        check, so the SQP ran) and the batch's times: ``lie_s`` (the barrier and its
        gradient along the plans), ``solve_s`` (the QPs), ``build_s`` (the rest), and the
        same seconds split by :data:`PARTS` in ``parts_s`` and by :data:`STAGES` in ``stages_s``.
        """
        xs, us = filter_inputs(self.system, x, u_ref)
        if len(xs) == 0:  # nothing to plan: the shapes a batch's answer has, as the QP filter
            return filter_output(us, u_ref), self._empty_info()
        t0 = time.perf_counter()
        plans, stats = self.plan(xs, us)
        nu = self.system.nu
        u = plans[:, :nu]
        z0, obstacles = stats["paths"]
        h_now, _ = self.barrier_along(z0[:, None], obstacles[:, :1], gradient=False)
        info = {
            "feasible": stats["residual"] <= self.config.feasibility_tol,
            "slack": stats["slack"],
            "h": h_now.reshape(len(xs), -1).min(axis=1),
            "intervention": np.linalg.norm(u - us, axis=1),
            "solved": stats["found"],
            "residual": stats["residual"],
            "refined": stats["refined"],
        }
        parts, stages = stats["times"], stats["stages"]
        total = time.perf_counter() - t0
        parts["rest"] = total - sum(parts.values())
        stages["rest"] = total - sum(stages.values())
        info["parts_s"], info["stages_s"] = parts, stages
        info["lie_s"], info["solve_s"] = parts["linearise"], parts["solve"]
        info["build_s"] = sum(parts.values()) - info["lie_s"] - info["solve_s"]
        return filter_output(u, u_ref), info
