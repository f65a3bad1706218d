"""Any solver installed for qpsolvers (daqp, proxqp, clarabel, quadprog, ...)."""

from __future__ import annotations

import numpy as np
import qpsolvers
import scipy.sparse as sp

from solvers.qp.problem import PerProblem, Problem, Solution

# Tight tolerances for the iterative solvers, so that every backend returns the same u.
_OPTIONS = {
    "proxqp": {
        "eps_abs": 1e-10,
        "eps_rel": 0.0,
        "max_iter": 100000,
        "check_duality_gap": True,
        "eps_duality_gap_abs": 1e-10,
        "eps_duality_gap_rel": 0.0,
    },
    "osqp": {"eps_abs": 1e-8, "eps_rel": 1e-8, "polishing": False, "max_iter": 20000},
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9},
    "clarabel": {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10},
}

_RETRY = {
    "proxqp": {"primal_infeasibility_solving": True},
    "osqp": {"max_iter": 1_000_000},
}


class QpsolversBackend(PerProblem):
    """Solves each QP with ``qpsolvers.solve_problem`` and the chosen solver."""

    def __init__(
        self, *, solver: str, num_vars: int = 0, num_constraints: int = 0, threads: int = 1
    ) -> None:
        self.solver = solver
        self.name = f"qpsolvers:{solver}"
        self.options = _OPTIONS.get(solver, {})
        # solvers that only take sparse matrices get them, rather than a conversion warning
        self._sparse = solver not in qpsolvers.dense_solvers

    def solve(self, problem: Problem, key: int = 0) -> Solution:
        """Solve ``problem`` from scratch (these active-set solvers need no warm start)."""
        ub = np.where(np.isfinite(problem.ub), problem.ub, 1e20)
        p, g = problem.P, problem.G
        if self._sparse:
            p, g = sp.csc_matrix(p), sp.csc_matrix(g)
        qp = qpsolvers.Problem(p, problem.q, g, problem.h, lb=problem.lb, ub=ub)
        sol = qpsolvers.solve_problem(qp, solver=self.solver, **self.options)
        if not sol.found and self.solver in _RETRY:
            # on a few states needing a large slack, OSQP stops short and proxqp wrongly
            # declares the (always feasible) QP infeasible: retry once
            sol = qpsolvers.solve_problem(
                qp, solver=self.solver, **{**self.options, **_RETRY[self.solver]}
            )
        x = sol.x if sol.x is not None else np.zeros(problem.q.shape)
        return Solution(x=np.asarray(x), found=bool(sol.found), z=sol.z)
