r"""A predictive safety filter on the learned barrier (after Wabersich and Zeilinger).

The CBF-QP of :mod:`solvers.qp_filter` looks one step ahead, and where the policy pushes
the agent into an obstacle it cancels the push: the agent comes to rest before it, a
deadlock. This filter plans N steps ahead instead, on the predictions of
:mod:`solvers.prediction`: every obstacle's path by the obstacle model of
``obstacle_model`` (by default the known drift, its tracking of its own goal), the agent's
body affine in the planned inputs U = (u_0, ..., u_{N-1}), z_k = Phi_k z_0 + Gamma_k U
(to first order about the plan for a nonlinear robot, relinearised at every SQP
iteration). Where u_ref held over the horizon keeps the discrete-time CBF condition along its own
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

import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np

from solvers.config import ConfigError, memory_problem, require
from solvers.obstacles import (
    ACCELERATION_FLAGS,
    DEFAULT_ACCELERATION,
    ObstacleModel,
    ObstacleModelName,
)
from solvers.prediction import Prediction
from solvers.predictive_sqp import PlanSQP
from solvers.protocols import PairBarrier, PairSystem
from solvers.qp import check_backend
from solvers.qp_filter import filter_inputs, filter_output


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
        n = config.horizon
        self.m = min(config.max_constraints, system.num_obstacles)
        self.obstacles = ObstacleModel(config.obstacle_model, config.obstacle_acceleration)
        self.prediction = Prediction(
            system, barrier, horizon=n, max_obstacles=self.m, obstacles=self.obstacles,
            gradients=config.gradients,
        )  # fmt: skip
        self.sqp = PlanSQP(system, self.prediction, config, max_obstacles=self.m)
        self._last = None, None  # the last call's plans and residuals, for the warm start

    @property
    def linear(self) -> bool:
        """Whether the robot is linear: its prediction's constant Phi and Gamma."""
        return self.prediction.linear

    @classmethod
    def from_config(
        cls, system: PairSystem, barrier: PairBarrier, config: PredictiveConfig, *,
        cache_dir: Path | None = None,
    ) -> PredictiveFilter:  # fmt: skip
        """The filter of ``config`` (:class:`solvers.filters.Filter`; it compiles nothing)."""
        return cls(system, barrier, config)

    def residual(self, x: np.ndarray, plan: np.ndarray, *, paths=None) -> np.ndarray:
        """The worst violation [B] of the (nonlinear) condition along a plan [B, N * nu].

        max over k, j of (1 - alpha dt) h_j(z_k) - h_j(z_{k+1}), clipped at 0. ``paths``:
        :meth:`paths` of ``x``, where the caller has them.
        """
        pred = self.prediction
        z0, obstacles = pred.paths(x) if paths is None else paths
        h, _ = pred.barrier_along(pred.agent_path(z0, plan), obstacles, gradient=False)
        violation = self.sqp.decay * h[:, :-1] - h[:, 1:]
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
        held = np.clip(np.tile(u_ref, n), -self.sqp.u_max, self.sqp.u_max)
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
                u = self.prediction.towards(z, w)
                plan.append(u)
                z = self.prediction.step(z, u)
            starts.append(np.concatenate(plan, axis=1))
        return np.stack(starts)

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
        held = np.clip(np.tile(u_ref, n), -self.sqp.u_max, self.sqp.u_max)
        bodies = self.prediction.paths(x)  # once per call: every start of a state shares its paths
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
        plans, sqp = self.sqp.solve(tiled, refs, starts.reshape(c * len(act), -1), iterations)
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
        final = self.prediction.agent_path(tiled[0], plans)[:, -1, pos]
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
        best = self._best(res, self.sqp.cost(tiled[0], refs, plans).reshape(c, -1))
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
        h_now, _ = self.prediction.barrier_along(z0[:, None], obstacles[:, :1], gradient=False)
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
