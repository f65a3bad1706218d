"""cvxpy: the readable reference, one parametrised (DPP) problem reused for every QP."""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from solvers.qp.problem import PerProblem, Problem, Solution


class CvxpyBackend(PerProblem):
    """The QP written as cvxpy states it; P is taken as diagonal (the filter's is)."""

    name = "cvxpy"

    def __init__(self, *, num_vars: int, num_constraints: int, threads: int = 1) -> None:
        self.x = cp.Variable(num_vars)
        self.p_diag = cp.Parameter(num_vars, nonneg=True)
        self.q = cp.Parameter(num_vars)
        self.G = cp.Parameter((num_constraints, num_vars))
        self.h = cp.Parameter(num_constraints)
        self.lb = cp.Parameter(num_vars)
        self.ub = cp.Parameter(num_vars)
        objective = 0.5 * cp.sum(cp.multiply(self.p_diag, cp.square(self.x))) + self.q @ self.x
        self.constraints = [self.G @ self.x <= self.h, self.x >= self.lb, self.x <= self.ub]
        self.problem = cp.Problem(cp.Minimize(objective), self.constraints)

    def solve(self, problem: Problem, key: int = 0) -> Solution:
        """Set the parameters and solve with cvxpy's default QP solver."""
        if np.count_nonzero(problem.P - np.diag(np.diag(problem.P))):
            raise ValueError("the cvxpy backend takes diagonal P only")
        self.p_diag.value = np.diag(problem.P)
        self.q.value, self.G.value, self.h.value = problem.q, problem.G, problem.h
        self.lb.value = problem.lb
        self.ub.value = np.where(np.isfinite(problem.ub), problem.ub, 1e20)
        # tight tolerances: the reference must be accurate to well below 1e-5
        self.problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        found = self.problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
        x = self.x.value if found else np.zeros(problem.q.shape)
        return Solution(x=np.asarray(x), found=found, z=self.constraints[0].dual_value)
