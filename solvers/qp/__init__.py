"""Small dense QPs and swappable solver backends, one module per backend.

Every backend solves the same problem, qpsolvers' :class:`qpsolvers.Problem`

    minimise 1/2 x' P x + q' x   subject to   G x <= h,   lb <= x <= ub

(``ub`` may hold ``inf``) and returns a :class:`qpsolvers.Solution` (primal ``x``,
inequality duals ``z``, ``found``); ``solve_batch`` solves a :class:`BatchProblem` of
such problems. Backends are named ``"osqp"`` (one persistent problem, updated in place
and warm-started), ``"cvxpy"`` (a parametrised reference), ``"qpsolvers:<name>"`` for
any solver that qpsolvers finds installed, and two that take the whole batch at once:
``"goldfarb-idnani"`` (an exact dual active-set method vectorised in NumPy),
``"proxqp-batch"`` (proxsuite's ``BatchQP`` with ``solve_in_parallel``) and ``"daqp"``
(DAQP's C solver called once per problem, without qpsolvers' conversions).
"""

from __future__ import annotations

from typing import Protocol

import qpsolvers
from qpsolvers import Problem, Solution

from solvers.qp.batch import BatchProblem, BatchSolution
from solvers.qp.cvxpy_backend import CvxpyBackend
from solvers.qp.daqp_backend import DaqpBackend
from solvers.qp.goldfarb_idnani import GoldfarbIdnaniBackend
from solvers.qp.osqp_backend import OSQPBackend
from solvers.qp.proxqp_batch_backend import ProxQPBatchBackend
from solvers.qp.qpsolvers_backend import QpsolversBackend

__all__ = [
    "Backend",
    "BatchProblem",
    "BatchSolution",
    "Problem",
    "Solution",
    "available_backends",
    "make_backend",
]

BATCH_BACKENDS = (GoldfarbIdnaniBackend.name, ProxQPBatchBackend.name, DaqpBackend.name)
"""The backends that solve a whole batch in one call."""


class Backend(Protocol):
    """A QP solver for problems of a fixed size and sparsity pattern."""

    name: str

    def solve(self, problem: Problem, key: int = 0) -> Solution:
        """Solve ``problem``; ``key`` names the sequence it belongs to (for warm starts)."""
        ...

    def solve_batch(self, batch: BatchProblem) -> BatchSolution:
        """Solve every problem of ``batch`` (problem i in warm-start sequence i)."""
        ...


def installed_qpsolvers() -> list[str]:
    """qpsolvers' solvers that are installed here."""
    return sorted(qpsolvers.available_solvers)


def available_backends() -> list[str]:
    """Every backend name :func:`make_backend` accepts on this machine."""
    return ["osqp", "cvxpy", *BATCH_BACKENDS] + [f"qpsolvers:{s}" for s in installed_qpsolvers()]


def make_backend(name: str, *, num_vars: int, num_constraints: int, threads: int = 1) -> Backend:
    """Build the backend ``name`` for QPs with the given numbers of variables and rows.

    ``threads``: the OpenMP threads of ``proxqp-batch`` (the others run on one).
    """
    if name == "osqp":
        return OSQPBackend(num_vars=num_vars, num_constraints=num_constraints)
    if name == "cvxpy":
        return CvxpyBackend(num_vars=num_vars, num_constraints=num_constraints)
    if name == ProxQPBatchBackend.name:
        return ProxQPBatchBackend(
            num_vars=num_vars, num_constraints=num_constraints, threads=threads
        )
    if name == GoldfarbIdnaniBackend.name:
        return GoldfarbIdnaniBackend(num_vars=num_vars, num_constraints=num_constraints)
    if name == DaqpBackend.name:
        return DaqpBackend(num_vars=num_vars, num_constraints=num_constraints)
    if name.startswith("qpsolvers:") and name.split(":", 1)[1] in installed_qpsolvers():
        return QpsolversBackend(solver=name.split(":", 1)[1])
    raise ValueError(f"unknown QP backend {name!r}; installed: {', '.join(available_backends())}")
