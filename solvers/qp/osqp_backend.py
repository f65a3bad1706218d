"""OSQP: one persistent problem, updated in place and warm-started per sequence."""

from __future__ import annotations

import numpy as np
import osqp
import scipy.sparse as sp

from solvers.qp import QPProblem, QPSolution


class OSQPBackend:
    """Persistent OSQP problem for QPs of one size; rows are [G; I] with l <= A y <= u.

    Every QP of the filter has the same sparsity (dense G, diagonal P), so the problem
    is set up once and each solve only updates q, the bounds and the values of A. The
    last solution of each sequence ``key`` (an episode) warm-starts its next solve.
    """

    name = "osqp"

    def __init__(self, *, num_vars: int, num_constraints: int) -> None:
        self.n, self.m = num_vars, num_constraints
        a = sp.vstack([sp.csc_matrix(np.ones((self.m, self.n))), sp.eye(self.n)]).tocsc()
        self._a_rows = a.indices.copy()  # CSC order of the entries, to refill A's values
        self._solver = osqp.OSQP()
        self._solver.setup(
            P=sp.triu(sp.eye(self.n)).tocsc(),
            q=np.zeros(self.n),
            A=a,
            l=np.full(self.m + self.n, -np.inf),
            u=np.full(self.m + self.n, np.inf),
            eps_abs=1e-9,
            eps_rel=1e-9,
            polishing=True,
            verbose=False,
            warm_starting=True,
            max_iter=20000,
        )
        self._warm: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._p_set: np.ndarray | None = None

    def solve(self, problem: QPProblem, key: int = 0) -> QPSolution:
        """Update the persistent problem with ``problem`` and solve it."""
        n, m = self.n, self.m
        # A in CSC: column j holds G[:, j] then the 1 of the identity row m + j
        ax = np.empty(m * n + n)
        cols = np.vstack([problem.G, np.ones((1, n))])
        ax[:] = cols.T.ravel()
        p_diag = np.diag(problem.P).copy()
        kw = {}
        if self._p_set is None or not np.array_equal(p_diag, self._p_set):
            kw["Px"], self._p_set = p_diag, p_diag
        self._solver.update(
            q=problem.q,
            Ax=ax,
            l=np.concatenate([np.full(m, -np.inf), problem.lb]),
            u=np.concatenate([problem.h, problem.ub]),
            **kw,
        )
        if key in self._warm:
            self._solver.warm_start(x=self._warm[key][0], y=self._warm[key][1])
        res = self._solver.solve(raise_error=False)
        found = res.info.status_val in (1, 2)  # solved, solved inaccurate
        self._warm[key] = (res.x, res.y)
        return QPSolution(y=np.asarray(res.x), found=found, z=np.asarray(res.y)[:m])
