r"""The predictive filter's plans: their cost and the SQP that refines them.

The problem is the one of :mod:`solvers.predictive_filter`'s docstring, on the
predictions of :mod:`solvers.prediction`. Its cost is 1/2 U' H U + q' U with H = L L'
(state-free for a linear robot); in v = L' U it has the unit Hessian the dual active-set
method takes. An SQP iteration linearises h (and a nonlinear robot's path) along the
current plan and solves one QP per state (:meth:`PlanSQP.solve`).
"""

from __future__ import annotations

import time

import numpy as np

from solvers.prediction import Prediction
from solvers.protocols import PairSystem
from solvers.qp import BatchProblem, make_backend


class PlanSQP:
    """The plans' cost and QPs for one filter (``config``: a ``PredictiveConfig``).

    ``max_obstacles``: M, the nearest obstacles whose rows each QP holds.
    """

    def __init__(
        self, system: PairSystem, prediction: Prediction, config, *, max_obstacles: int
    ) -> None:
        n, nu = config.horizon, system.nu
        self.system, self.prediction, self.config = system, prediction, config
        self.m = max_obstacles
        self.decay = 1.0 - config.alpha * system.dt
        self.weights = np.r_[np.ones(nu), np.full((n - 1) * nu, config.later_weight)]
        self.u_max = np.tile(system.robot.u_max, n)
        self._P = np.diag(np.r_[np.ones(n * nu), 2.0])
        self._lb = np.r_[np.full(n * nu, -np.inf), 0.0]
        self._ub = np.full(n * nu + 1, np.inf)
        self._slack_scale = 1.0 / np.sqrt(config.slack_weight)
        self.backend = make_backend(
            config.qp_backend, num_vars=n * nu + 1, num_constraints=n * self.m + 2 * n * nu
        )
        if self.linear:
            self._linear_model()

    @property
    def linear(self) -> bool:
        """Whether the robot is linear: the prediction's constant Gamma, the cost's factor."""
        return self.prediction.linear

    def _linear_model(self) -> None:
        """The cost's factor of a linear robot, from its constant Gamma (module docstring)."""
        system, n, nb = self.system, self.config.horizon, self.system.body_dim
        gamma = self.prediction.gamma
        # the cost in U: sum_k w_k |u_k - u_ref|^2 + lambda |p_N - p_goal|^2, with
        # p_N = E (Phi_N z_0 + Gamma_N U), is 1/2 U' H U + q' U with a state-free H = L L';
        # in v = L' U it is 1/2 |v|^2 + (L^-1 q)' v, the unit Hessian the dual method takes
        self._goal_rows = gamma[n][list(range(nb))[system.robot.pos]]  # E Gamma_N
        self._inv_lt, self._box = self._factor(self._goal_rows)
        self._gamma_v = gamma[1:] @ self._inv_lt  # dz_k / dv, k >= 1

    def _factor(self, goal_rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """L^-T of the cost's Hessian and the input bounds' rows in v, from E Gamma_N.

        ``goal_rows`` [..., dim, N nu] (one per state for a nonlinear robot): the Hessian
        2 (W + lambda (E Gamma_N)' E Gamma_N) = L L'. The bounds' rows are U = L^-T v
        within u_max; the slack y = sqrt(rho) delta keeps its own bound.
        """
        weights = np.diag(np.maximum(self.weights, 1e-4))
        gram = np.swapaxes(goal_rows, -1, -2) @ goal_rows
        inv_lt = np.swapaxes(
            np.linalg.inv(np.linalg.cholesky(2.0 * (weights + self.config.goal_weight * gram))),
            -1, -2,
        )  # fmt: skip
        box = np.concatenate([inv_lt, -inv_lt], axis=-2)
        return inv_lt, np.concatenate([box, np.zeros((*box.shape[:-1], 1))], axis=-1)

    def cost(self, z0: np.ndarray, u_ref: np.ndarray, plan: np.ndarray) -> np.ndarray:
        """The objective [B] of plans [B, N * nu], slack aside (module docstring)."""
        n, pos = self.config.horizon, self.system.robot.pos
        reference = np.tile(u_ref, n)
        final = self.prediction.agent_path(z0, plan)[:, -1, pos]
        goal = z0[:, self.system.robot.n :]
        return (self.weights * (plan - reference) ** 2).sum(1) + self.config.goal_weight * (
            (final - goal) ** 2
        ).sum(1)

    def solve(
        self, paths, u_ref: np.ndarray, plan: np.ndarray, iterations: int
    ) -> tuple[np.ndarray, dict]:
        """``iterations`` SQP iterations from plans [B, N * nu]: plans and slack.

        ``paths``: the states' :meth:`Prediction.paths`, the agent's body and the
        obstacles' paths. Each iteration linearises h_k(U) ~ h_k + g_k Gamma_k (U - plan)
        at steps k >= 1 (z_0 is fixed: Gamma_0 = 0, and h_0 does not move with the plan).
        A nonlinear robot's path is linearised along the plan too, z_k(U) ~ z_k +
        Gamma_k (U - plan), and so is its goal term, each iteration: Gamma, L and the
        bounds' rows per state.
        """
        start = time.perf_counter()
        z0, obstacles = paths
        problem, reference = self._problem(z0, u_ref)
        h0, _ = self.prediction.barrier_along(z0[:, None], obstacles[:, :1], gradient=False)
        found, slack = np.ones(len(z0), dtype=bool), np.zeros(len(z0))
        times = {"linearise": 0.0, "solve": 0.0}
        for _ in range(iterations):
            t0 = time.perf_counter()
            agent, moved, gamma_v, inv_lt = self._linearise(problem, z0, reference, plan)
            h, grad = self.prediction.barrier_along(agent, obstacles[:, 1:], first=1)
            times["linearise"] += time.perf_counter() - t0
            self._condition_rows(problem, h, grad, moved, gamma_v, h0)
            t1 = time.perf_counter()
            sol = self.backend.solve_batch(problem)
            times["solve"] += time.perf_counter() - t1
            found &= sol.found
            v = sol.x[:, :-1]
            solved = v @ inv_lt.T if inv_lt.ndim == 2 else np.einsum("buv,bv->bu", inv_lt, v)
            plan = np.where(sol.found[:, None], solved, plan)
            slack = np.where(sol.found, sol.x[:, -1] * self._slack_scale, slack)
        plan = np.clip(plan, -self.u_max, self.u_max)
        times["rows"] = time.perf_counter() - start - times["linearise"] - times["solve"]
        return plan, {**times, "slack": slack, "found": found}

    def _problem(self, z0: np.ndarray, u_ref: np.ndarray) -> tuple[BatchProblem, np.ndarray]:
        """The SQP's batch of QPs in y = [v, sqrt(rho) delta], and the plans' reference.

        Rows coeff U + delta + const >= 0 as G y <= h: the slack's column is the same at
        every iteration, and so, for a linear robot, are the bounds' rows and q.
        """
        n, nu, b = self.config.horizon, self.system.nu, len(z0)
        rows, bounds = n * self.m, 2 * n * nu
        reference = np.tile(u_ref, n)
        q = np.zeros((b, n * nu + 1))
        G = np.zeros((b, rows + bounds, n * nu + 1))
        if self.linear:
            pos, goal = self.system.robot.pos, z0[:, self.system.robot.n :]
            drift = np.einsum("ij,bj->bi", self.prediction.phi[n], z0)[:, pos]  # p_N, U = 0
            q_u = -2.0 * (self.weights * reference + self.config.goal_weight
                          * (goal - drift) @ self._goal_rows)  # fmt: skip
            q[:, :-1] = q_u @ self._inv_lt
            G[:, rows:] = self._box
        G[:, :rows, -1] = -self._slack_scale
        h_rows = np.empty((b, rows + bounds))
        h_rows[:, rows:] = np.r_[self.u_max, self.u_max]
        return BatchProblem(P=self._P, q=q, G=G, h=h_rows, lb=self._lb, ub=self._ub), reference

    def _linearise(self, problem: BatchProblem, z0, reference, plan):
        """The agent's path along ``plan`` and Gamma_k plan [B, N, nb], dz/dv and L^-T.

        A linear robot's are its constant ones. A nonlinear robot's are taken along the
        plan, and its goal term's q and the bounds' rows of ``problem`` with them.
        """
        n, pred = self.config.horizon, self.prediction
        if self.linear:
            moved = np.einsum("kiu,bu->bki", pred.gamma[1:], plan)  # Gamma_k U, k >= 1
            return np.einsum("kij,bj->bki", pred.phi[1:], z0) + moved, moved, None, self._inv_lt
        pos, goal = self.system.robot.pos, z0[:, self.system.robot.n :]
        path, gamma = pred.nonlinear_path(z0, plan, jacobian=True)
        moved = np.einsum("bkiu,bu->bki", gamma[:, 1:], plan)
        goal_rows = gamma[:, n][:, list(range(z0.shape[1]))[pos]]  # E Gamma_N
        inv_lt, problem.G[:, n * self.m :] = self._factor(goal_rows)
        drift = path[:, n, pos] - np.einsum("bdu,bu->bd", goal_rows, plan)
        q_u = -2.0 * (self.weights * reference + self.config.goal_weight
                      * np.einsum("bd,bdu->bu", goal - drift, goal_rows))  # fmt: skip
        problem.q[:, :-1] = np.einsum("bu,buv->bv", q_u, inv_lt)
        return path[:, 1:], moved, gamma[:, 1:] @ inv_lt[:, None], inv_lt

    def _condition_rows(self, problem: BatchProblem, h, grad, moved, gamma_v, h0) -> None:
        """The condition's linearised rows in v at the plan, into ``problem``'s G and h.

        Rows g_k Gamma_k L^-T (``gamma_v`` = dz_k/dv; None: the linear robot's constant
        one), and h_k - g_k Gamma_k plan at the plan, chained by the decay 1 - alpha dt.
        """
        n, b, m = self.config.horizon, len(h), self.m
        if gamma_v is None:
            g_v = np.matmul(grad.transpose(1, 0, 2, 3).reshape(n, b * m, -1), self._gamma_v)
            g_v = g_v.reshape(n, b, m, -1).transpose(1, 0, 2, 3)  # [B, N, M, N nu]
        else:
            g_v = np.einsum("bkmi,bkiv->bkmv", grad, gamma_v)
        level = h - np.einsum("bkmi,bki->bkm", grad, moved)
        coeff = g_v.copy()
        coeff[:, 1:] -= self.decay * g_v[:, :-1]
        const = level.copy()
        const[:, 0] -= self.decay * h0[:, 0]
        const[:, 1:] -= self.decay * level[:, :-1]
        problem.G[:, : n * m, :-1] = -coeff.reshape(b, n * m, -1)
        problem.h[:, : n * m] = const.reshape(b, n * m)
