"""DAQP (Arnström, Bemporad and Axehill, 2022), a dual active-set solver in C, called directly.

``qpsolvers:daqp`` reaches the same solver through qpsolvers' checks and conversions,
which cost more than DAQP's own solve of a filter's QP; this backend passes each
problem of a batch straight to ``daqp.solve``, the box as DAQP's simple bounds.
"""

from __future__ import annotations

import daqp
import numpy as np

from solvers.qp.problem import BatchProblem, BatchSolution, WholeBatch

_INFINITY = 1e30
"""DAQP's stand-in for an infinite bound."""


class DaqpBackend(WholeBatch):
    """Solves each problem of a batch with ``daqp.solve``, in order.

    Parameters
    ----------
    num_vars, num_constraints, threads
        The common backend signature (DAQP needs none of them: one problem at a time).
    primal_tol
        The largest violation of a row DAQP accepts. 1e-9 rather than its 1e-6, so that
        its solutions agree with the exact dual active-set method's to about 1e-8 (at 1e-6
        a few horizon QPs differed by up to 2e-3) for the same time.
    """

    name = "daqp"

    def __init__(
        self, *, num_vars: int = 0, num_constraints: int = 0, threads: int = 1,
        primal_tol: float = 1e-9,
    ) -> None:  # fmt: skip
        self.primal_tol = primal_tol
        self.reported_s = 0.0
        """DAQP's own solve seconds over every problem solved so far, as it reports them
        (its set-up and the call from Python aside): the QPs' floor that
        ``studies.predictive_benchmark`` reads."""

    def solve_batch(self, batch: BatchProblem) -> BatchSolution:
        """Solve every problem; ``found`` where DAQP reports an optimum (exit flag > 0)."""
        rows = batch.G.shape[1]
        upper = np.empty(len(batch.lb) + rows)
        lower = np.full(len(batch.lb) + rows, -_INFINITY)
        upper[: len(batch.lb)] = np.minimum(batch.ub, _INFINITY)
        lower[: len(batch.lb)] = np.maximum(batch.lb, -_INFINITY)
        x = np.zeros_like(batch.q)
        found = np.zeros(len(batch), dtype=bool)
        for i in range(len(batch)):
            upper[len(batch.lb) :] = batch.h[i]
            xi, _, flag, info = daqp.solve(
                batch.P, batch.q[i], batch.G[i], upper, lower, primal_tol=self.primal_tol
            )
            self.reported_s += info["solve_time"]
            if flag > 0:
                x[i], found[i] = xi, True
        return BatchSolution(x=x, found=found)
