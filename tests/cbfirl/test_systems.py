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


BUILT_IN_ROBOTS = ("racecar", "drone", "unicycle", "quadrotor")


def _random_states(system, b=9, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(b, system.nx, generator=gen, dtype=torch.float64)


@pytest.mark.parametrize("robot", BUILT_IN_ROBOTS)
def test_the_one_definition_gives_torch_and_casadi_forms_that_agree(robot):
    # f, g and the Euler step of the full system (agent and obstacles) on random states
    system = make_system(robot, num_obstacles=2)
    x = _random_states(system)
    u = torch.randn(x.shape[0], system.nu, dtype=torch.float64)
    xs, us = ca.SX.sym("x", system.nx), ca.SX.sym("u", system.nu)
    f_sym, g_sym = system.f_casadi(xs), system.g_casadi(xs)
    fn = ca.Function("fg", [xs, us], [f_sym, g_sym, xs + system.dt * (f_sym + g_sym @ us)])
    f_t, g_t, step_t = system.f(x), system.g(x), system.step(x, u)
    tol = {"rtol": 1e-6, "atol": 1e-6}  # the linear robots' torch coefficients are float32
    for i in range(x.shape[0]):
        fi, gi, si = (np.asarray(v) for v in fn(x[i].numpy(), u[i].numpy()))
        np.testing.assert_allclose(fi.ravel(), f_t[i].numpy(), **tol)
        np.testing.assert_allclose(gi, g_t[i].numpy(), **tol)
        np.testing.assert_allclose(si.ravel(), step_t[i].numpy(), **tol)


def test_the_quadrotor_has_a_state_dependent_input_matrix():
    system = make_system("quadrotor", num_obstacles=1)
    g = system.g(_random_states(system, b=2))
    assert not torch.allclose(g[0], g[1])


def test_the_unicycle_readout_meets_its_inputs_through_the_heading():
    # g is constant in (x, y, theta, v), but the readout's velocity (v cos, v sin) turns
    # with theta, so what the input does to the readout (and to h) depends on the state
    system = make_system("unicycle", num_obstacles=1)
    z = _random_states(system, b=2)[:, : system.body_dim]
    jac = [torch.autograd.functional.jacobian(lambda zi: system.body_readout(zi), zi) for zi in z]
    through = [j @ system.agent_input(zi) for j, zi in zip(jac, z, strict=True)]
    assert not torch.allclose(through[0], through[1])


def test_the_generic_full_system_equals_the_linear_fast_path():
    from cbfirl.systems import FullSystem, LinearFullSystem

    for robot in ("racecar", "drone"):
        fast = make_system(robot, num_obstacles=3)
        generic = FullSystem(ROBOTS[robot], num_obstacles=3)
        assert isinstance(fast, LinearFullSystem)
        x, u = _random_states(fast).float(), torch.randn(9, fast.nu)
        torch.testing.assert_close(generic.f(x), fast.f(x), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(generic.g(x), fast.g(x))
        torch.testing.assert_close(generic.step(x, u), fast.step(x, u), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(generic.nominal(x), fast.nominal(x), rtol=1e-5, atol=1e-5)


def test_the_default_lqr_linearises_with_casadi_as_python_control_expects():
    import control

    r = ROBOTS["quadrotor"]
    a, b = r.linearisation
    # at hover only the tilt couples into vx: d vx' / d theta = 2 * hover thrust = gravity
    assert a[2, 4] == pytest.approx(r.gravity)
    k, _, _ = control.lqr(a, b, r.lqr_q, r.lqr_r)
    np.testing.assert_allclose(r.K, k, rtol=1e-9)
    assert np.linalg.eigvals(a - b @ r.K).real.max() < 0


@pytest.mark.parametrize("robot", BUILT_IN_ROBOTS)
def test_an_obstacle_of_every_robot_reaches_its_goal_by_its_nominal_controller(robot):
    system = make_system(robot, num_obstacles=1)
    z = torch.zeros(1, system.num_bodies, system.body_dim, dtype=torch.float64)
    goal = torch.tensor([0.6, -0.4, 0.3][: system.robot.dim], dtype=torch.float64)
    z[0, 1, system.robot.n :] = goal
    x = z.reshape(1, -1)
    for _ in range(int(20 / system.dt)):
        x = system.step(x, torch.zeros(1, system.nu, dtype=torch.float64))
    assert (system.positions(x)[0, 1] - goal).norm() < 0.06


def test_the_unicycle_controller_is_bounded_and_turns_towards_the_goal():
    system = make_system("unicycle", num_obstacles=1)
    x = 3 * _random_states(system, b=256).float()
    u = system.nominal(x)
    assert (u.abs() <= system.u_max + 1e-6).all()
    # at rest facing +x with the goal straight to the left: turn left
    z = torch.zeros(1, system.num_bodies, system.body_dim)
    z[0, 0, 5] = 1.0
    u = system.nominal(z.reshape(1, -1))[0]
    assert u[1] > 0


def _robot(**changes):
    from dataclasses import replace

    return replace(ROBOTS["unicycle"], name="test-robot", **changes)


class _WrongG(type(ROBOTS["unicycle"])):
    def dynamics(self, s, ops):
        f, g = super().dynamics(s, ops)
        return f, g[:3]


class _NonFinite(type(ROBOTS["unicycle"])):
    def dynamics(self, s, ops):
        f, g = super().dynamics(s, ops)
        return [f[0] / 0.0 * s[0], *f[1:]], g


class _Wild(type(ROBOTS["unicycle"])):
    def controller(self, s, goal, ops):
        return [10.0 + 0 * s[0], 0 * s[0]]


@pytest.mark.parametrize(
    "robot,message",
    [
        (_robot(dim=5), r"dim = 5 must be within 1..n = 4"),
        (_robot(dt=0.0), r"dt must be a positive number"),
        (_robot(u_max=np.array([1.0, -1.0])), r"u_max must be a vector of positive numbers"),
        (_WrongG(**{**vars(_robot())}), r"g must be 4 rows of 2 inputs, got shape \(3, 2\)"),
        (_NonFinite(**{**vars(_robot())}), r"f or g is not finite"),
        (_Wild(**{**vars(_robot())}), r"nominal controller commands .* outside the bounds"),
    ],
)
def test_a_bad_robot_is_refused_in_one_line_naming_what_is_wrong(robot, message):
    from cbfirl.systems import register_robot

    with pytest.raises(ValueError, match=message) as info:
        register_robot(robot)
    assert "\n" not in str(info.value) and "test-robot" in str(info.value)
    assert "test-robot" not in ROBOTS
