import numpy as np
import pytest
import torch

from cbfirl.barrier import Barrier, BarrierConfig, train_barrier
from cbfirl.data import dangerous_states
from cbfirl.envs import make_env
from solvers.qp import Problem, available_backends, make_backend
from solvers.qp_filter import SafetyFilter

BACKENDS = [
    "osqp",
    "cvxpy",
    "goldfarb-idnani",
    "proxqp-batch",
    "daqp",
    *[
        b
        for b in available_backends()
        if b.startswith("qpsolvers:")
        and b.split(":")[1] in ("daqp", "proxqp", "quadprog", "clarabel")
    ],
]


@pytest.fixture(scope="module")
def scene(nominal_scene):
    env, x, u_ref = nominal_scene("racecar-16", 24)
    return env, Barrier(env.system).double(), x, u_ref


@pytest.fixture(scope="module")
def reference_inputs(scene):
    env, barrier, x, u_ref = scene
    return SafetyFilter(env.system, barrier, backend="cvxpy", compiled=False)(x, u_ref)[0]


@pytest.mark.parametrize("name", BACKENDS)
def test_backends_agree_and_respect_constraints(scene, reference_inputs, name):
    env, barrier, x, u_ref = scene
    flt = SafetyFilter(env.system, barrier, backend=name, compiled=False)
    u, info = flt(x, u_ref)
    assert info["solved"].all()
    assert (np.abs(u) <= env.system.robot.u_max + 1e-7).all()
    h, lfh, lgh = flt.lie_derivatives(x)
    margin = lfh + np.einsum("bmu,bu->bm", lgh, u) + flt.alpha * h
    feas = info["feasible"]
    assert (margin[feas] >= -1e-6).all()
    np.testing.assert_allclose(u, reference_inputs, atol=1e-5)


def test_safe_reference_passes_unchanged(scene):
    env, _, x, u_ref = scene
    barrier = Barrier(env.system).double()
    with torch.no_grad():
        barrier.net[-1].bias += 1e3  # far inside the safe set: every row holds at u_ref
    u, info = SafetyFilter(env.system, barrier, compiled=False)(x, u_ref)
    np.testing.assert_allclose(u, u_ref, atol=1e-6)
    assert info["feasible"].all() and np.allclose(info["intervention"], 0, atol=1e-6)


def test_infeasible_state_gives_least_violating_bounded_input(scene):
    env, barrier, x, u_ref = scene
    with torch.no_grad():
        barrier = Barrier(env.system).double()
        barrier.net[-1].bias -= 5.0  # h < 0 everywhere: no input can satisfy the CBF
    for name in ("osqp", "qpsolvers:daqp", "cvxpy"):
        flt = SafetyFilter(env.system, barrier, backend=name, compiled=False)
        u, info = flt(x[:4], u_ref[:4])
        assert not info["feasible"].any()
        assert (info["slack"] > 0).all()
        assert (np.abs(u) <= env.system.robot.u_max + 1e-7).all()
        # least violating: u maximises the worst row's L_g h u within the bounds
        h, lfh, lgh = flt.lie_derivatives(x[:4])
        worst = lfh + np.einsum("bmu,bu->bm", lgh, u) + flt.alpha * h
        corners = np.array([[a, b] for a in (-2.0, 2.0) for b in (-2.0, 2.0)])
        for i in range(4):
            best = max((lfh[i] + lgh[i] @ c + flt.alpha * h[i]).min() for c in corners)
            assert worst[i].min() >= best - 1e-4, (name, i)


def test_softer_slack_weight_intervenes_less_and_needs_more_slack(scene):
    env, _, x, u_ref = scene
    barrier = Barrier(env.system).double()
    with torch.no_grad():
        barrier.net[-1].bias -= 5.0  # every state needs slack, so rho decides the input
    soft, hard = (
        SafetyFilter(env.system, barrier, slack_weight=rho, compiled=False)(x, u_ref)[1]
        for rho in (1.0, 1e3)
    )
    assert (soft["intervention"] <= hard["intervention"] + 1e-6).all()
    assert (soft["slack"] >= hard["slack"] - 1e-6).all()
    assert soft["intervention"].sum() < hard["intervention"].sum()


def test_torch_in_torch_out(scene):
    env, barrier, x, u_ref = scene
    flt = SafetyFilter(env.system, barrier, compiled=False)
    u, _ = flt(torch.from_numpy(x).float(), torch.from_numpy(u_ref).float())
    assert isinstance(u, torch.Tensor) and u.dtype == torch.float32


def test_bad_input(scene):
    env, barrier, x, u_ref = scene
    with pytest.raises(ValueError, match="installed: osqp, cvxpy"):
        SafetyFilter(env.system, barrier, backend="gurobi")
    flt = SafetyFilter(env.system, barrier, compiled=False)
    with pytest.raises(ValueError, match="x must have shape"):
        flt(x[:, :-1], u_ref)
    with pytest.raises(ValueError, match="u_ref must have shape"):
        flt(x, u_ref[:3])
    bad = u_ref.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        flt(x, bad)


@pytest.mark.parametrize("name", BACKENDS)
def test_backend_on_a_textbook_qp(name):
    # min (y0 - 1)^2 + (y1 - 1)^2  s.t.  y0 + y1 <= 1,  0 <= y <= 1  ->  y = (0.5, 0.5)
    qp = Problem(
        P=2 * np.eye(2),
        q=np.array([-2.0, -2.0]),
        G=np.ones((1, 2)),
        h=np.array([1.0]),
        lb=np.zeros(2),
        ub=np.ones(2),
    )
    sol = make_backend(name, num_vars=2, num_constraints=1).solve(qp)
    assert sol.found
    np.testing.assert_allclose(sol.x, [0.5, 0.5], atol=1e-6)


def test_lie_derivatives_by_torch_equal_casadi(scene):
    env, barrier, x, _ = scene
    a = SafetyFilter(env.system, barrier, lie_derivatives="casadi").lie_derivatives(x)
    b = SafetyFilter(env.system, barrier, lie_derivatives="torch").lie_derivatives(x)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-9, atol=1e-12)


@pytest.fixture(scope="module")
def trained_scene():
    # a barrier that separates contact from free space, so that the filter acts on some states
    torch.manual_seed(0)
    env = make_env("racecar-8", num_envs=64, seed=4)
    env.reset()
    frames = []
    for _ in range(30):
        env.step(env.system.nominal(env.state))
        frames.append(env.state)
    frames = torch.cat(frames)
    danger = dangerous_states(
        env, frames, 2048, approach_time=1.0, generator=torch.Generator().manual_seed(0)
    )
    barrier = train_barrier(
        env.system, env.setting.collision_radius, frames, danger,
        config=BarrierConfig(steps=300, hidden=(16, 16)),
    ).double()  # fmt: skip
    x = frames[::7].double()
    return env, barrier, x, env.system.nominal(x).double()


def test_differentiable_filter_equals_the_filter(trained_scene):
    env, barrier, x, u_ref = trained_scene
    flt = SafetyFilter(env.system, barrier, backend="goldfarb-idnani")
    u, info = flt(x.numpy(), u_ref.numpy())
    assert (info["intervention"] > 1e-3).any()  # the filter acts on some of these states
    np.testing.assert_allclose(flt.differentiable(x, u_ref).detach().numpy(), u, atol=1e-9)


def test_differentiable_filter_gradients_match_finite_differences(trained_scene):
    env, barrier, x, u_ref = trained_scene
    flt = SafetyFilter(env.system, barrier, backend="goldfarb-idnani")
    w = torch.randn(x.shape[0], env.system.nu, dtype=torch.float64)
    u = u_ref.clone().requires_grad_(True)
    (flt.differentiable(x, u) * w).sum().backward()
    eps = 1e-6

    def loss(ur):
        return (flt.differentiable(x, ur) * w).sum(1).detach()

    for j in range(env.system.nu):
        e = torch.zeros_like(u_ref)
        e[:, j] = eps
        fd = (loss(u_ref + e) - loss(u_ref - e)) / (2 * eps)
        torch.testing.assert_close(u.grad[:, j], fd, atol=1e-6, rtol=1e-5)
    # and in a parameter of the barrier
    weight = barrier.net[0].weight
    barrier.zero_grad()
    (flt.differentiable(x, u_ref) * w).sum().backward()
    grad = weight.grad[0, 0].item()
    with torch.no_grad():
        weight[0, 0] += eps
        up = loss(u_ref).sum().item()
        weight[0, 0] -= 2 * eps
        down = loss(u_ref).sum().item()
        weight[0, 0] += eps
    assert grad != 0.0
    assert grad == pytest.approx((up - down) / (2 * eps), rel=1e-4, abs=1e-7)


def test_proxqp_batch_threads_change_nothing_but_speed(scene):
    env, barrier, x, u_ref = scene
    one, _ = SafetyFilter(env.system, barrier, backend="proxqp-batch", qp_threads=1)(x, u_ref)
    two, _ = SafetyFilter(env.system, barrier, backend="proxqp-batch", qp_threads=2)(x, u_ref)
    np.testing.assert_allclose(one, two, atol=1e-9)
    with pytest.raises(ValueError, match="qp_threads must be positive"):
        SafetyFilter(env.system, barrier, qp_threads=0)


def test_an_empty_batch_and_integer_inputs(scene):
    env, barrier, x, u_ref = scene
    flt = SafetyFilter(env.system, barrier)
    u, info = flt(x[:0], u_ref[:0])
    assert u.shape == (0, env.system.nu) and info["feasible"].shape == (0,)
    u, _ = flt(torch.from_numpy(x[:3]), torch.zeros(3, env.system.nu, dtype=torch.long))
    assert u.dtype == torch.get_default_dtype()  # never truncated to integers


@pytest.mark.parametrize(
    ("option", "value"),
    [("max_constraints", -1), ("max_constraints", 0), ("alpha", float("nan")),
     ("alpha", float("inf")), ("slack_weight", float("nan")), ("feasibility_tol", float("nan"))],
)  # fmt: skip
def test_parameters_it_cannot_take_are_refused(scene, option, value):
    env, barrier, _, _ = scene
    with pytest.raises(ValueError, match=f"{option} must be positive"):
        SafetyFilter(env.system, barrier, **{option: value})


@pytest.mark.parametrize("name", ["unicycle-8", "quadrotor-16"])
@pytest.mark.parametrize("lie", ["torch", "casadi"])
def test_the_filter_keeps_the_cbf_condition_on_the_nonlinear_robots(nominal_scene, name, lie):
    # L_g h(x) depends on the state here (the unicycle's heading, the quadrotor's tilt)
    env, x, u_ref = nominal_scene(name, 24)
    barrier = Barrier(env.system).double()
    flt = SafetyFilter(env.system, barrier, lie_derivatives=lie, compiled=False)
    u, info = flt(x, u_ref)
    assert info["solved"].all()
    assert (np.abs(u) <= env.system.robot.u_max + 1e-7).all()
    h, lfh, lgh = flt.lie_derivatives(x)
    margin = lfh + np.einsum("bmu,bu->bm", lgh, u) + flt.alpha * h
    assert (margin.min(axis=1) >= -info["slack"] - 1e-6).all()  # >= -delta, every row
    assert (margin[info["feasible"]] >= -1e-6).all()
    assert (info["intervention"] > 1e-3).any()  # it acts on some states, not all pass
