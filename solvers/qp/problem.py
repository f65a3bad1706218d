"""The QP every backend solves, one at a time or as a batch of one shape, and its solution.

    minimise 1/2 x' P x + q' x   subject to   G x <= h,   lb <= x <= ub

(``ub`` may hold ``inf``), the form of qpsolvers' ``Problem``, written here so that no
solver package is imported before a backend of it is asked for. A backend solves a
:class:`BatchProblem` with ``solve_batch`` and one :class:`Problem` with ``solve``. Those
that solve one QP at a time get ``solve_batch`` from :class:`PerProblem`, which solves the
problems in order (each index is its own warm-start sequence, an episode of the filter);
those that take the whole batch get ``solve`` from :class:`WholeBatch`, as a batch of one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Problem:
    """One dense QP: minimise 1/2 x' P x + q' x  s.t.  G x <= h,  lb <= x <= ub."""

    P: np.ndarray
    """[n, n], symmetric positive definite."""
    q: np.ndarray
    """[n]."""
    G: np.ndarray
    """[m, n]."""
    h: np.ndarray
    """[m]."""
    lb: np.ndarray
    """[n]."""
    ub: np.ndarray
    """[n]; may hold ``inf``."""


@dataclass
class Solution:
    """A QP's primal solution ``x``, whether it was ``found``, and the duals ``z`` of G x <= h."""

    x: np.ndarray
    found: bool
    z: np.ndarray | None = None


@dataclass
class BatchProblem:
    """B dense QPs: minimise 1/2 x' P x + q_i' x  s.t.  G_i x <= h_i,  lb <= x <= ub.

    P [n, n], lb and ub [n] are shared (``ub`` may hold ``inf``); q [B, n], G [B, m, n]
    and h [B, m] are per problem.
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray

    def __len__(self) -> int:
        return self.q.shape[0]

    @classmethod
    def of(cls, problem: Problem) -> BatchProblem:
        """A batch of the one ``problem``."""
        return cls(P=problem.P, q=problem.q[None], G=problem.G[None], h=problem.h[None],
                   lb=problem.lb, ub=problem.ub)  # fmt: skip

    def problem(self, i: int) -> Problem:
        """Problem ``i`` on its own."""
        return Problem(P=self.P, q=self.q[i], G=self.G[i], h=self.h[i], lb=self.lb, ub=self.ub)


@dataclass
class BatchSolution:
    """Primal solutions x [B, n] and which problems were solved, ``found`` [B].

    Active-set backends also give ``active`` [B, n]: the indices of the rows active at
    the solution, in the stacked rows [G; box], -1 for an empty slot (the differentiable
    filter needs them).
    """

    x: np.ndarray
    found: np.ndarray
    active: np.ndarray | None = None


class PerProblem:
    """``solve_batch`` for backends whose ``solve(problem, key)`` solves one problem."""

    def solve_batch(self, batch: BatchProblem) -> BatchSolution:
        """Solve problem i with warm-start key i, in order."""
        x = np.empty_like(batch.q)
        found = np.empty(len(batch), dtype=bool)
        for i in range(len(batch)):
            sol = self.solve(batch.problem(i), key=i)
            x[i], found[i] = sol.x, sol.found
        return BatchSolution(x=x, found=found)


class WholeBatch:
    """``solve`` for backends whose ``solve_batch`` takes the whole batch at once."""

    def solve(self, problem: Problem, key: int = 0) -> Solution:
        """Solve one problem, as a batch of one (``key``: no warm start to keep)."""
        sol = self.solve_batch(BatchProblem.of(problem))
        return Solution(x=sol.x[0], found=bool(sol.found[0]))
