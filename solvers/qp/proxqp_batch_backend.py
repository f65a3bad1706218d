"""proxsuite's ProxQP on a whole batch: ``proxqp.dense.BatchQP`` and ``solve_in_parallel``."""

from __future__ import annotations

import numpy as np
from proxsuite import proxqp

from solvers.qp.problem import BatchProblem, BatchSolution, WholeBatch

_INFINITY = 1e20
"""ProxQP's stand-in for an infinite bound."""


class ProxQPBatchBackend(WholeBatch):
    """One ProxQP model per problem, solved in C++ on ``threads`` OpenMP threads.

    The box enters as rows of C (the models are built without ProxQP's box option, which
    its batch interface does not set up).
    """

    name = "proxqp-batch"

    def __init__(self, *, num_vars: int, num_constraints: int, threads: int = 1) -> None:
        self.n, self.threads = num_vars, threads

    def solve_batch(self, batch: BatchProblem) -> BatchSolution:
        """Build the batch's models, solve them in parallel, read the solutions back."""
        n = self.n
        c = np.concatenate([batch.G, np.broadcast_to(np.eye(n), (len(batch), n, n))], axis=1)
        lower = np.concatenate([np.full(batch.G.shape[1], -_INFINITY), batch.lb])
        upper = np.minimum(np.concatenate([batch.h, np.broadcast_to(batch.ub, batch.q.shape)],
                                          axis=1), _INFINITY)  # fmt: skip
        qps = proxqp.dense.BatchQP()
        for i in range(len(batch)):
            qp = qps.init_qp_in_place(n, 0, c.shape[1])
            qp.settings.eps_abs = 1e-10
            qp.settings.eps_rel = 0.0
            qp.settings.max_iter = 10_000
            # else, on a few states that need a large slack, ProxQP wrongly declares the
            # (always feasible) QP infeasible (as the qpsolvers backend's retry works around)
            qp.settings.primal_infeasibility_solving = True
            qp.init(batch.P, batch.q[i], None, None, c[i], lower, upper[i])
        proxqp.dense.solve_in_parallel(qps, num_threads=self.threads)
        solved = proxqp.QPSolverOutput.PROXQP_SOLVED
        results = [qps.get(i).results for i in range(len(batch))]
        return BatchSolution(
            x=np.array([r.x for r in results]),
            found=np.array([r.info.status == solved for r in results]),
        )
