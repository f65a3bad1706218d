import casadi as ca
import numpy as np
import pytest
import torch

from cbfirl.systems import ROBOTS, make_system


def test_racecar_lqr_gain_matches_reference():
    # Q = I, R = I on the double integrator gives MACBF's K = [I, sqrt(3) I]
    k = ROBOTS["racecar"].K
    expected = np.hstack([np.eye(2), np.sqrt(3) * np.eye(2)])
    np.testing.assert_allclose(k, expected, atol=1e-9)


@pytest.mark.parametrize("robot", ["racecar", "drone"])
def test_lqr_closed_loop_is_stable(robot):
    r = ROBOTS[robot]
    eig = np.linalg.eigvals(r.A - r.B @ r.K)
    assert eig.real.max() < 0


@pytest.mark.parametrize("robot,n_obs", [("racecar", 3), ("drone", 2)])
def test_torch_and_casadi_forms_agree(robot, n_obs):
    system = make_system(robot, num_obstacles=n_obs)
    x = torch.randn(7, system.nx, dtype=torch.float64)
    xs = ca.SX.sym("x", system.nx)
    f = ca.Function("f", [xs], [system.f_casadi(xs), system.g_casadi(xs)])
    f_t = system.f(x.float()).double()
    g_t = system.g(x.float()).double()
    for i in range(x.shape[0]):
        fi, gi = f(x[i].numpy())
        np.testing.assert_allclose(np.asarray(fi).ravel(), f_t[i].numpy(), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(gi), g_t[i].numpy(), atol=0)


def test_euler_step_is_x_plus_dt_xdot():
    system = make_system("racecar", num_obstacles=2)
    x = torch.randn(5, system.nx)
    u = torch.randn(5, system.nu)
    xdot = system.f(x) + (system.g(x) @ u.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(system.step(x, u), x + system.dt * xdot)


def test_racecar_step_by_hand():
    system = make_system("racecar", num_obstacles=1)
    x = torch.zeros(1, system.nx)
    x[0, :6] = torch.tensor([0.1, 0.2, 0.3, -0.4, 1.0, 1.0])  # agent [p, v, goal]
    u = torch.tensor([[1.0, -2.0]])
    nxt = system.step(x, u)[0, :6]
    torch.testing.assert_close(nxt, torch.tensor([0.13, 0.16, 0.4, -0.6, 1.0, 1.0]))


def test_obstacles_track_their_goal():
    system = make_system("racecar", num_obstacles=1)
    x = torch.zeros(1, system.nx)
    x[0, 6:12] = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.5, -0.5])
    for _ in range(300):
        x = system.step(x, torch.zeros(1, 2))
    torch.testing.assert_close(system.positions(x)[0, 1], torch.tensor([0.5, -0.5]))


def test_step_is_differentiable_in_the_input():
    system = make_system("drone", num_obstacles=2)
    x = torch.randn(3, system.nx)
    u = torch.zeros(3, system.nu, requires_grad=True)
    system.step(system.step(x, u), torch.zeros(3, system.nu)).sum().backward()
    assert u.grad is not None and u.grad.abs().sum() > 0


def test_nominal_respects_bounds():
    system = make_system("drone", num_obstacles=1)
    x = 100 * torch.randn(50, system.nx)
    u = system.nominal(x)
    assert (u.abs() <= system.u_max).all()


def test_unknown_robot_names_the_valid_ones():
    with pytest.raises(ValueError, match="racecar, drone"):
        make_system("boat", num_obstacles=1)
