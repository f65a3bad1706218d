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
    with pytest.raises(ValueError, match="installed: goldfarb-idnani, daqp, osqp, cvxpy"):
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


@pytest.mark.parametrize("model", ["known", "bounded"])
def test_differentiable_filter_equals_the_filter(trained_scene, model):
    env, barrier, x, u_ref = trained_scene
    flt = SafetyFilter(env.system, barrier, backend="goldfarb-idnani", obstacle_model=model)
    u, info = flt(x.numpy(), u_ref.numpy())
    assert (info["intervention"] > 1e-3).any()  # the filter acts on some of these states
    np.testing.assert_allclose(flt.differentiable(x, u_ref).detach().numpy(), u, atol=1e-9)


@pytest.mark.parametrize("model", ["known", "bounded"])
def test_differentiable_filter_gradients_match_finite_differences(trained_scene, model):
    env, barrier, x, u_ref = trained_scene
    flt = SafetyFilter(env.system, barrier, backend="goldfarb-idnani", obstacle_model=model)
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


def _other_goals(env, x: np.ndarray) -> np.ndarray:
    """The states x with every obstacle's goal moved (its body and velocity kept)."""
    z = env.system.bodies(torch.tensor(x)).clone()
    n = env.system.robot.n
    shift = np.random.default_rng(0).uniform(-0.5, 0.5, z[:, 1:, n:].shape)
    z[:, 1:, n:] += torch.from_numpy(shift)
    return z.reshape(x.shape).numpy()


@pytest.mark.parametrize("name", ["racecar-8", "unicycle-8", "drone-32"])
def test_the_oracle_free_models_use_no_obstacle_goal(nominal_scene, closing_speed, name):
    env, x, u_ref = nominal_scene(name, 32)
    barrier = closing_speed[0](env.system).double()
    moved = _other_goals(env, x)
    for model in ("constant-velocity", "bounded"):
        flt = SafetyFilter(env.system, barrier, obstacle_model=model)
        u, info = flt(x, u_ref)
        assert (info["intervention"] > 1e-3).any()  # it acts, so that the goals could tell
        np.testing.assert_array_equal(flt(moved, u_ref)[0], u)
    # the oracle reads them: the same change moves its inputs
    known = SafetyFilter(env.system, barrier)
    assert np.abs(known(x, u_ref)[0] - known(moved, u_ref)[0]).max() > 1e-3


def test_the_bounded_filter_keeps_the_condition_for_the_worst_obstacle_acceleration(
    closing_speed,
):
    # the agent, at the origin, drives at two obstacles ahead that move about; six far off
    env = make_env("racecar-8", num_envs=64)
    system, nb = env.system, env.system.body_dim
    rng = np.random.default_rng(1)
    z = np.zeros((64, system.num_bodies, nb))
    z[:, 0, 2:4] = rng.uniform(0.3, 0.8, (64, 1)) * [1.0, 0.0] + rng.uniform(-0.2, 0.2, (64, 2))
    z[:, 1:3, 0:2] = rng.uniform(0.3, 0.5, (64, 2, 1)) * [[1.0, 0.2], [0.9, -0.4]]
    z[:, 3:, 0:2] = rng.uniform(3.0, 5.0, (64, 6, 2))
    z[:, 1:, 2:4] = rng.uniform(-0.3, 0.3, (64, 8, 2))
    z[:, :, 4:] = rng.uniform(0.0, 1.0, (64, system.num_bodies, 2))
    x = z.reshape(64, -1)
    u_ref = np.tile([1.0, 0.0], (64, 1))
    barrier = closing_speed[0](system).double()
    a_max = 2.0
    flt = SafetyFilter(system, barrier, obstacle_model="bounded", obstacle_acceleration=a_max)
    u, info = flt(x, u_ref)
    assert (info["intervention"] > 1e-2).sum() >= 32
    # dh_k/dt for the constant-velocity drift plus an obstacle acceleration a, by autograd
    # of h_k alone: its minimum over |a| <= a_max is at a = -a_max dh/dv_o / |dh/dv_o|
    za = torch.tensor(z[:, :1]).expand(-1, 8, -1).reshape(-1, nb).requires_grad_(True)
    zo = torch.tensor(z[:, 1:]).reshape(-1, nb).requires_grad_(True)
    h = barrier.pairs(za, zo)
    ga, go = torch.autograd.grad(h.sum(), (za, zo))
    ua = torch.tensor(u).repeat_interleave(8, 0)
    agent = (ga * system.agent_rate(za.detach(), ua)).sum(-1)
    coast = (go[:, 0:2] * zo.detach()[:, 2:4]).sum(-1)
    dv = go[:, 2:4]
    angles = torch.linspace(0, 2 * np.pi, 73)
    a = a_max * torch.stack([angles.cos(), angles.sin()], -1)  # [A, 2], every direction
    worst = torch.cat([(-a_max * dv / dv.norm(dim=-1, keepdim=True)).unsqueeze(0),
                       a.unsqueeze(1).expand(-1, len(dv), -1)])  # fmt: skip
    rate = agent + coast + (dv * worst).sum(-1)  # [1 + A, pairs]
    margin = (rate + flt.alpha * h.detach()).reshape(-1, 64, 8)
    # every obstacle is among the 8 in range, so every row is the filter's: each holds,
    # to the filter's slack delta, for every acceleration
    slack = torch.from_numpy(info["slack"])
    assert (margin >= -slack[:, None] - 1e-6).all()
    assert (margin[0] <= -slack[:, None] + 1e-6).any(-1).sum() >= 32  # the worst case binds
    # the constant-velocity filter's inputs break it on some of the same states
    cv, cv_info = SafetyFilter(system, barrier, obstacle_model="constant-velocity")(x, u_ref)
    ua = torch.tensor(cv).repeat_interleave(8, 0)
    agent = (ga * system.agent_rate(za.detach(), ua)).sum(-1)
    worst_cv = (agent + coast + (dv * worst[0]).sum(-1) + flt.alpha * h.detach()).reshape(64, 8)
    assert (worst_cv < -torch.from_numpy(cv_info["slack"])[:, None] - 0.1).any()


def test_the_bounded_model_needs_torchs_lie_derivatives(scene):
    env, barrier, _, _ = scene
    with pytest.raises(ValueError, match="must be torch"):
        SafetyFilter(env.system, barrier, obstacle_model="bounded", lie_derivatives="casadi")
    with pytest.raises(ValueError, match="obstacle_model"):
        SafetyFilter(env.system, barrier, obstacle_model="psychic")
