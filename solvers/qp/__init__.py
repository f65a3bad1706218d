"""Small dense QPs and swappable solver backends, one module per backend, imported lazily.

Every backend solves the same problem (:mod:`solvers.qp.problem`)

    minimise 1/2 x' P x + q' x   subject to   G x <= h,   lb <= x <= ub

(``ub`` may hold ``inf``), one at a time (``solve``) or a :class:`BatchProblem` at once
(``solve_batch``), and is built as ``Backend(num_vars=, num_constraints=, threads=)``.
Backends are registered by name with the module that holds them, which is imported only
when one is built, so that asking for one solver imports no other solver's package:

    ``goldfarb-idnani``  an exact dual active-set method vectorised in NumPy (no package)
    ``daqp``             DAQP's C solver called once per problem
    ``osqp``             one persistent OSQP problem, updated in place and warm-started
    ``cvxpy``            a parametrised reference (Clarabel)
    ``proxqp-batch``     proxsuite's ``BatchQP`` with ``solve_in_parallel``
    ``qpsolvers:NAME``   any solver qpsolvers finds installed

A researcher adds one with :func:`register_backend`.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass
from typing import Protocol

from solvers.qp.problem import BatchProblem, BatchSolution, Problem, Solution

__all__ = [
    "BACKENDS",
    "Backend",
    "BackendSpec",
    "BatchProblem",
    "BatchSolution",
    "Problem",
    "Solution",
    "available_backends",
    "batch_backends",
    "check_backend",
    "make_backend",
    "register_backend",
]

QPSOLVERS = "qpsolvers:"
"""The prefix of the backends that go through qpsolvers, ``qpsolvers:<solver>``."""


class Backend(Protocol):
    """A QP solver for problems of a fixed size and sparsity pattern."""

    name: str

    def solve(self, problem: Problem, key: int = 0) -> Solution:
        """Solve ``problem``; ``key`` names the sequence it belongs to (for warm starts)."""
        ...

    def solve_batch(self, batch: BatchProblem) -> BatchSolution:
        """Solve every problem of ``batch`` (problem i in warm-start sequence i)."""
        ...


@dataclass(frozen=True)
class BackendSpec:
    """A registered backend: where its class is, and what it needs installed."""

    name: str
    """What configs call it (``qp_backend``)."""
    target: str
    """``module:Class``, imported when the backend is first built."""
    packages: tuple[str, ...] = ()
    """The import names of the packages it needs (checked without importing them)."""
    batch: bool = False
    """Whether it takes a whole batch in one call."""

    @property
    def missing(self) -> list[str]:
        """The packages it needs that are not installed here (found without importing them)."""
        return [p for p in self.packages if importlib.util.find_spec(p) is None]

    def load(self) -> type:
        """The backend's class (its module imported now)."""
        module, cls = self.target.split(":")
        return getattr(importlib.import_module(module), cls)


BACKENDS: dict[str, BackendSpec] = {}
"""Every registered backend, by name (``qpsolvers:NAME`` are found, not registered)."""
QPSOLVERS_FAMILY = BackendSpec(
    f"{QPSOLVERS}NAME", "solvers.qp.qpsolvers_backend:QpsolversBackend", ("qpsolvers",)
)
"""The backends ``qpsolvers:NAME``: one class for every solver qpsolvers finds."""


def register_backend(
    name: str, target: str, *, packages: tuple[str, ...] = (), batch: bool = False
) -> BackendSpec:
    """Register the backend class at ``target`` (``module:Class``) under ``name``."""
    if name.startswith(QPSOLVERS):
        raise ValueError(f"{QPSOLVERS}... names are qpsolvers' own solvers")
    BACKENDS[name] = BackendSpec(name, target, packages, batch)
    return BACKENDS[name]


def installed_qpsolvers() -> list[str]:
    """qpsolvers' solvers that are installed here (imports qpsolvers and every solver)."""
    if QPSOLVERS_FAMILY.missing:
        return []
    return sorted(importlib.import_module("qpsolvers").available_solvers)


def available_backends() -> list[str]:
    """Every backend name :func:`make_backend` accepts on this machine."""
    own = [spec.name for spec in BACKENDS.values() if not spec.missing]
    return own + [f"{QPSOLVERS}{s}" for s in installed_qpsolvers()]


def batch_backends() -> tuple[str, ...]:
    """The registered backends that solve a whole batch in one call."""
    return tuple(spec.name for spec in BACKENDS.values() if spec.batch)


def check_backend(name: str) -> str | None:
    """Why ``name`` cannot be built here, or None; imports no solver but qpsolvers' own."""
    own = name in BACKENDS
    known = own or name.startswith(QPSOLVERS)
    if known and (missing := (BACKENDS[name] if own else QPSOLVERS_FAMILY).missing):
        return f"{name!r} needs {', '.join(missing)}, not installed here (pip install 'cbfirl[qp]')"
    if own or (known and name.removeprefix(QPSOLVERS) in installed_qpsolvers()):
        return None
    return f"{name!r} unknown; installed: {', '.join(available_backends())}"


def make_backend(name: str, *, num_vars: int, num_constraints: int, threads: int = 1) -> Backend:
    """Build the backend ``name`` for QPs with the given numbers of variables and rows.

    ``threads``: the OpenMP threads of ``proxqp-batch`` (the others run on one).
    """
    if (problem := check_backend(name)) is not None:
        raise ValueError(f"QP backend {problem}")
    sizes = {"num_vars": num_vars, "num_constraints": num_constraints, "threads": threads}
    if name in BACKENDS:
        return BACKENDS[name].load()(**sizes)
    return QPSOLVERS_FAMILY.load()(solver=name.removeprefix(QPSOLVERS), **sizes)


register_backend("goldfarb-idnani", "solvers.qp.goldfarb_idnani:GoldfarbIdnaniBackend", batch=True)
register_backend("daqp", "solvers.qp.daqp_backend:DaqpBackend", packages=("daqp",), batch=True)
register_backend("osqp", "solvers.qp.osqp_backend:OSQPBackend", packages=("osqp",))
register_backend("cvxpy", "solvers.qp.cvxpy_backend:CvxpyBackend", packages=("cvxpy", "clarabel"))
register_backend("proxqp-batch", "solvers.qp.proxqp_batch_backend:ProxQPBatchBackend",
                 packages=("proxsuite",), batch=True)  # fmt: skip
