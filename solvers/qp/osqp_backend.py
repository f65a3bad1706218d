"""OSQP: one persistent problem, updated in place and warm-started per sequence."""

from __future__ import annotations

import contextlib

import numpy as np
import osqp
import scipy.sparse as sp

from solvers.qp.problem import PerProblem, Problem, Solution


class _Sink:
    """Swallows what OSQP prints while polishing, even when not verbose."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


_SINK = _Sink()


class OSQPBackend(PerProblem):
    """Persistent OSQP problem for QPs of one size; rows are [G; I] with l <= A x <= u.

    Every QP of the filter has the same sparsity (dense G, fixed P), so the problem is
    set up once and each solve only updates q, the upper bounds and the values of A
    (the lower bounds never change: -inf for G's rows, lb for the identity). The last
    solution of each sequence ``key`` (an episode) warm-starts its next solve.
    """

    name = "osqp"

    def __init__(self, *, num_vars: int, num_constraints: int, threads: int = 1) -> None:
        self.n, self.m = num_vars, num_constraints
        a = sp.vstack([sp.csc_matrix(np.ones((self.m, self.n))), sp.eye(self.n)]).tocsc()
        # CSC values column by column: G[:, j] then the identity's 1; the 1s never change
        self._ax = np.ones((self.n, self.m + 1))
        self._upper = np.full(self.m + self.n, np.inf)
        self._solver = osqp.OSQP()
        self._solver.setup(
            P=sp.triu(sp.eye(self.n)).tocsc(),
            q=np.zeros(self.n),
            A=a,
            l=np.full(self.m + self.n, -np.inf),
            u=self._upper,
            # polishing recovers the exact active-set solution from a 1e-6 ADMM iterate:
            # on racecar-16 rollouts it matches daqp to 1e-7, ~1.5x faster than
            # iterating to 1e-8 without it
            eps_abs=1e-6,
            eps_rel=1e-6,
            polishing=True,
            verbose=False,
            warm_starting=True,
            max_iter=4000,
        )
        self._warm: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._fixed: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _set_fixed(self, problem: Problem) -> None:
        """P and the box bounds: set once, and again only if they change."""
        fixed = (problem.P, problem.lb, problem.ub)
        if self._fixed is not None and all(
            a is b or np.array_equal(a, b) for a, b in zip(fixed, self._fixed, strict=True)
        ):
            return
        lower = np.concatenate([np.full(self.m, -np.inf), problem.lb])
        self._upper[self.m :] = problem.ub
        self._solver.update(Px=np.diag(problem.P).copy(), l=lower)
        self._fixed = fixed

    def solve(self, problem: Problem, key: int = 0) -> Solution:
        """Update the persistent problem with ``problem`` and solve it."""
        self._set_fixed(problem)
        self._ax[:, :-1] = problem.G.T
        self._upper[: self.m] = problem.h
        self._solver.update(q=problem.q, u=self._upper, Ax=self._ax.ravel())
        if key in self._warm:
            self._solver.warm_start(x=self._warm[key][0], y=self._warm[key][1])
        with contextlib.redirect_stdout(_SINK):
            res = self._solver.solve(raise_error=False)
            if res.info.status_val != 1:
                # a warm start can mislead ADMM after an abrupt change (a contact): retry
                # once from zero with a larger budget
                self._solver.warm_start(x=np.zeros(self.n), y=np.zeros(self.m + self.n))
                self._solver.update_settings(max_iter=40000)
                res = self._solver.solve(raise_error=False)
                self._solver.update_settings(max_iter=4000)
        found = res.info.status_val in (1, 2)  # solved, solved inaccurate
        self._warm[key] = (res.x, res.y)
        return Solution(x=np.asarray(res.x), found=found, z=np.asarray(res.y)[: self.m])
