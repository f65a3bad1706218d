"""The QP backends' registry: lazily imported, one package per backend, a researcher's own."""

import subprocess
import sys

import numpy as np
import pytest

from solvers import qp
from solvers.qp import BACKENDS, Problem, check_backend, make_backend, register_backend
from solvers.qp.problem import PerProblem, Solution
from solvers.qp_filter import FilterConfig

SOLVER_PACKAGES = ("qpsolvers", "osqp", "cvxpy", "proxsuite", "daqp", "scs", "clarabel", "highspy")


def imported_after(code: str) -> set[str]:
    """The solver packages imported once ``code`` has run in a fresh interpreter."""
    probe = f"{code}\nimport sys; print(sorted({{m.split('.')[0] for m in sys.modules}}))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return {p for p in SOLVER_PACKAGES if f"'{p}'" in out.stdout}


def test_the_default_filter_imports_no_solver_package():
    code = (
        "from solvers.filters import make_filter\n"
        "from solvers.qp_filter import FilterConfig\n"
        "from solvers.qp import make_backend\n"
        "FilterConfig(); make_backend('goldfarb-idnani', num_vars=3, num_constraints=4)"
    )
    assert imported_after(code) == set()


def test_a_backend_imports_its_own_package_alone():
    assert imported_after(
        "from solvers.qp import make_backend; make_backend('osqp', num_vars=3, num_constraints=4)"
    ) == {"osqp"}
    assert imported_after(
        "from solvers.qp import make_backend; make_backend('daqp', num_vars=3, num_constraints=4)"
    ) == {"daqp"}


class Clipped(PerProblem):
    """A researcher's own backend: the box-clipped minimiser of 1/2 x' P x + q' x, no rows."""

    name = "clipped"

    def __init__(self, *, num_vars: int, num_constraints: int, threads: int = 1) -> None:
        self.calls = 0

    def solve(self, problem: Problem, key: int = 0) -> Solution:
        self.calls += 1
        x = np.clip(-problem.q / np.diag(problem.P), problem.lb, problem.ub)
        return Solution(x=x, found=True)


@pytest.fixture
def clipped():
    spec = register_backend("clipped", f"{__name__}:Clipped")
    yield spec
    del BACKENDS["clipped"]


def test_a_registered_backend_is_found_by_name_and_by_the_filter_config(clipped):
    assert "clipped" in qp.available_backends() and check_backend("clipped") is None
    backend = make_backend("clipped", num_vars=2, num_constraints=1)
    problem = Problem(P=2 * np.eye(2), q=np.array([-4.0, 1.0]), G=np.zeros((1, 2)),
                      h=np.zeros(1), lb=-np.ones(2), ub=np.ones(2))  # fmt: skip
    np.testing.assert_allclose(backend.solve(problem).x, [1.0, -0.5])
    assert FilterConfig(qp_backend="clipped").qp_backend == "clipped"


def test_a_backend_whose_package_is_missing_says_so():
    register_backend("ghost", "ghost_qp:Ghost", packages=("ghost_qp_not_installed",))
    try:
        assert check_backend("ghost") .startswith(
            "'ghost' needs ghost_qp_not_installed, not installed here"
        )
        assert "ghost" not in qp.available_backends()
        with pytest.raises(ValueError, match="needs ghost_qp_not_installed"):
            FilterConfig(qp_backend="ghost")
    finally:
        del BACKENDS["ghost"]
    assert check_backend("qpsolvers:nope").startswith("'qpsolvers:nope' unknown; installed:")
