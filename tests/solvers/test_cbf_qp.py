"""The CBF-QP over rows given by hand, with its answers in closed form."""

import numpy as np
import pytest
import torch

from solvers.cbf_qp import CBFQP

RHO = 1000.0


def qp(**options):
    settings = dict(u_max=np.array([2.0, 2.0]), num_rows=1, alpha=1.0, slack_weight=RHO,
                    feasibility_tol=1e-6, backend="goldfarb-idnani")  # fmt: skip
    return CBFQP(**(settings | options))


@pytest.mark.parametrize("backend", ["goldfarb-idnani", "daqp"])
def test_one_active_row_has_the_closed_form_answer(backend):
    # the row u_0 + delta >= 1 (h = 0, L_f h = -1, L_g h = [1, 0]) from u_ref = (r, 0.3):
    # min (u_0 - r)^2 + rho (1 - u_0)^2 gives u_0 = (r + rho) / (1 + rho), delta = 1 - u_0
    r = np.array([0.0, -0.5])
    h, lfh, lgh = np.zeros((2, 1)), -np.ones((2, 1)), np.tile([[[1.0, 0.0]]], (2, 1, 1))
    u, info = qp(backend=backend).solve(np.c_[r, [0.3, 0.3]], h, lfh, lgh)
    np.testing.assert_allclose(u[:, 0], (r + RHO) / (1 + RHO), atol=1e-8)
    np.testing.assert_allclose(u[:, 1], 0.3, atol=1e-8)  # the row does not see u_1
    np.testing.assert_allclose(info["slack"], 1 - u[:, 0], atol=1e-8)
    assert not info["feasible"].any() and info["solved"].all()


def test_a_row_no_input_can_meet_keeps_the_bounded_reference():
    h, lfh, lgh = np.zeros((1, 1)), -np.ones((1, 1)), np.zeros((1, 1, 2))  # L_g h = 0
    u, info = qp().solve(np.array([[5.0, -1.0]]), h, lfh, lgh)
    np.testing.assert_allclose(u, [[2.0, -1.0]], atol=1e-8)  # u_ref within the bounds
    np.testing.assert_allclose(info["slack"], [1.0], atol=1e-8)


def test_its_differentiable_solution_has_the_closed_form_gradient():
    u_ref = torch.tensor([[0.0, 0.3]], dtype=torch.float64, requires_grad=True)
    lfh = torch.tensor([[-1.0]], dtype=torch.float64, requires_grad=True)
    h = torch.zeros(1, 1, dtype=torch.float64)
    lgh = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
    u = qp().differentiable(u_ref, h, lfh, lgh)
    u[0, 0].backward()
    # u_0 = (r + rho c) / (1 + rho), c = -L_f h: du_0/dr = 1/(1 + rho), du_0/dL_f h = -rho/(1 + rho)
    np.testing.assert_allclose(u_ref.grad.numpy(), [[1 / (1 + RHO), 0.0]], atol=1e-9)
    np.testing.assert_allclose(lfh.grad.numpy(), [[-RHO / (1 + RHO)]], atol=1e-9)
