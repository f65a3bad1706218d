import numpy as np
import pytest
import qpsolvers
import torch

from solvers.qp import BatchProblem, Problem, make_backend
from solvers.qp.goldfarb_idnani import GoldfarbIdnaniBackend, active_set_solution


def random_batch(seed, size=300, n=3, m=8, tight=0.0):
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(size, m, n))
    g[..., -1] = -0.05  # a slack column: every problem is feasible
    h = rng.normal(size=(size, m)) - tight
    lb, ub = np.r_[-np.ones(n - 1), 0.0], np.r_[np.ones(n - 1), np.inf]
    return BatchProblem(P=2 * np.eye(n), q=rng.normal(size=(size, n)), G=g, h=h, lb=lb, ub=ub)


@pytest.mark.parametrize("tight", [0.0, 3.0])  # 3: most problems need a large slack
@pytest.mark.parametrize("n", [3, 4])
def test_agrees_with_exact_active_set_solvers(n, tight):
    batch = random_batch(n + int(tight), n=n, tight=tight)
    sol = GoldfarbIdnaniBackend().solve_batch(batch)
    assert sol.found.all()
    for i in range(len(batch)):
        for solver in ("daqp", "quadprog"):
            ub = np.where(np.isfinite(batch.ub), batch.ub, 1e20)
            qp = batch.problem(i)
            ref = qpsolvers.solve_problem(
                qpsolvers.Problem(qp.P, qp.q, qp.G, qp.h, lb=qp.lb, ub=ub), solver=solver
            )
            np.testing.assert_allclose(sol.x[i], ref.x, atol=1e-7, err_msg=f"{solver} {i}")


def test_active_rows_hold_with_equality():
    batch = random_batch(1, tight=1.0)
    sol = GoldfarbIdnaniBackend().solve_batch(batch)
    box = np.concatenate([np.eye(3)[[0, 1]], -np.eye(3)])  # upper u, lower u and slack
    rows = np.concatenate([batch.G, np.broadcast_to(box, (len(batch), 5, 3))], axis=1)
    rhs = np.concatenate([batch.h, np.broadcast_to(np.r_[1, 1, 1, 1, 0], (len(batch), 5))], 1)
    residual = np.einsum("bmn,bn->bm", rows, sol.x) - rhs
    assert (residual <= 1e-9).all()
    for i, act in enumerate(sol.active):
        for j in act[act >= 0]:
            assert abs(residual[i, j]) <= 1e-9


def test_infeasible_problem_is_flagged():
    # x <= -1 and x >= 1
    qp = Problem(P=np.eye(1), q=np.zeros(1), G=np.array([[1.0], [-1.0]]), h=np.array([-1.0, -1.0]),
                 lb=np.array([-5.0]), ub=np.array([5.0]))  # fmt: skip
    assert not GoldfarbIdnaniBackend().solve(qp).found


def test_one_problem_and_a_textbook_answer():
    qp = Problem(P=2 * np.eye(2), q=np.array([-2.0, -2.0]), G=np.ones((1, 2)), h=np.array([1.0]),
                 lb=np.zeros(2), ub=np.ones(2))  # fmt: skip
    sol = make_backend("goldfarb-idnani", num_vars=2, num_constraints=1).solve(qp)
    assert sol.found
    np.testing.assert_allclose(sol.x, [0.5, 0.5], atol=1e-12)


def test_only_a_positive_diagonal_p():
    batch = random_batch(0, size=2)
    batch.P = np.array([[2.0, 0.5, 0], [0.5, 2.0, 0], [0, 0, 2.0]])
    with pytest.raises(ValueError, match="positive diagonal P"):
        GoldfarbIdnaniBackend().solve_batch(batch)


def test_zero_rows_are_satisfied_or_infeasible():
    g = np.array([[0.0, 0.0], [1.0, 0.0]])
    qp = Problem(P=np.eye(2), q=np.zeros(2), G=g, h=np.array([1.0, 1.0]), lb=-np.ones(2),
                 ub=np.ones(2))  # fmt: skip
    sol = GoldfarbIdnaniBackend().solve(qp)
    assert sol.found and np.allclose(sol.x, 0.0)
    qp.h = np.array([-1.0, 1.0])  # 0 <= -1
    assert not GoldfarbIdnaniBackend().solve(qp).found


def test_the_differentiable_solution_takes_parallel_active_rows():
    """Two obstacles' rows can coincide; N N' is then singular, the projection is not."""
    row = torch.tensor([0.6, 0.8], dtype=torch.float32)
    a = torch.stack([row, row, torch.tensor([1.0, 0.0])])[None]  # [1, 3, 2]
    b = torch.tensor([[1.0, 1.0, 5.0]])
    y0 = torch.tensor([[3.0, 4.0]], requires_grad=True)
    both = active_set_solution(y0, a, b, np.array([[0, 1]]))
    one = active_set_solution(y0, a, b, np.array([[0, -1]]))
    assert torch.allclose(both, one) and torch.isclose((both * row).sum(), torch.tensor(1.0))
    (grad,) = torch.autograd.grad(both.sum(), y0)
    assert torch.isfinite(grad).all()
