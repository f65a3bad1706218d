"""Small dense QPs and swappable solver backends, one module per backend.

Every backend solves the same :class:`QPProblem`

    minimise 1/2 y' P y + q' y   subject to   G y <= h,   lb <= y <= ub

and returns a :class:`QPSolution`. Backends are named ``"osqp"`` (one persistent
problem, updated in place and warm-started), ``"cvxpy"`` (a parametrised reference) and
``"qpsolvers:<name>"`` for any solver that qpsolvers finds installed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class QPProblem:
    """Dense QP data; ``ub`` may hold ``inf``."""

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray


@dataclass
class QPSolution:
    """Primal solution ``y``, constraint duals ``z`` (when the backend gives them)."""

    y: np.ndarray
    found: bool
    z: np.ndarray | None = None


class Backend(Protocol):
    """A QP solver for problems of a fixed size and sparsity pattern."""

    name: str

    def solve(self, problem: QPProblem, key: int = 0) -> QPSolution:
        """Solve ``problem``; ``key`` names the sequence it belongs to (for warm starts)."""
        ...


def installed_qpsolvers() -> list[str]:
    """qpsolvers' solvers that are installed here."""
    import qpsolvers

    return sorted(qpsolvers.available_solvers)


def available_backends() -> list[str]:
    """Every backend name :func:`make_backend` accepts on this machine."""
    return ["osqp", "cvxpy"] + [f"qpsolvers:{s}" for s in installed_qpsolvers()]


def make_backend(name: str, *, num_vars: int, num_constraints: int) -> Backend:
    """Build the backend ``name`` for QPs with the given numbers of variables and rows."""
    if name == "osqp":
        from solvers.qp.osqp_backend import OSQPBackend

        return OSQPBackend(num_vars=num_vars, num_constraints=num_constraints)
    if name == "cvxpy":
        from solvers.qp.cvxpy_backend import CvxpyBackend

        return CvxpyBackend(num_vars=num_vars, num_constraints=num_constraints)
    if name.startswith("qpsolvers:") and name.split(":", 1)[1] in installed_qpsolvers():
        from solvers.qp.qpsolvers_backend import QpsolversBackend

        return QpsolversBackend(solver=name.split(":", 1)[1])
    raise ValueError(f"unknown QP backend {name!r}; installed: {', '.join(available_backends())}")
