import numpy as np
import pytest
import torch

from cbfirl.barrier import Barrier, BarrierConfig, barrier_of_env
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import make_env
from cbfirl.policies import FilteredPolicy
from cbfirl.rollout import rollout
from solvers import predictive_filter
from solvers.config import ConfigError
from solvers.predictive_filter import PARTS, STAGES, PredictiveConfig, PredictiveFilter
from solvers.qp_filter import SafetyFilter


@pytest.fixture(scope="module")
def scene(nominal_scene):
    env, x, u_ref = nominal_scene("racecar-16", 12)
    return env, Barrier(env.system).double(), x, u_ref


def test_the_predicted_paths_are_the_envs(scene):
    env, barrier, x, _ = scene
    flt = PredictiveFilter(env.system, barrier, PredictiveConfig(horizon=6))
    plan = np.random.default_rng(0).uniform(-2, 2, size=(len(x), 6 * env.system.nu))
    z0, obstacles = flt.prediction.paths(x)
    agent = flt.prediction.agent_path(z0, plan)
    state = torch.tensor(x)
    for k in range(6):
        state = env.system.step(state, torch.tensor(plan[:, 2 * k : 2 * k + 2]))
        bodies = env.system.bodies(state).numpy()
        # to the env's float32 constants (the system keeps its matrices in float32)
        np.testing.assert_allclose(agent[:, k + 1], bodies[:, 0], rtol=1e-6, atol=1e-8)
        # the obstacles' known drift: each nearest obstacle where the env moves it
        for b in range(len(x)):
            for j in range(flt.m):
                assert np.isclose(bodies[b, 1:], obstacles[b, k + 1, j]).all(axis=1).any()


def test_the_plan_keeps_the_condition_along_its_path(learned, nominal_scene):
    env, x, u_ref = nominal_scene("racecar-8", 12)
    flt = PredictiveFilter(env.system, learned.double(), PredictiveConfig())
    plans, stats = flt.plan(x, u_ref)
    assert stats["found"].all()
    assert (np.abs(plans) <= 2.0 + 1e-9).all()
    np.testing.assert_allclose(flt.residual(x, plans), stats["residual"], atol=1e-12)
    feasible = stats["residual"] <= flt.config.feasibility_tol
    # where u_ref held is safe it passes; elsewhere the SQP finds a plan that keeps the
    # (nonlinear) condition along its path, or none within the bounds, on a state or two
    held = stats["start"] < 0
    assert held.any() and (~held & feasible).any()
    np.testing.assert_allclose(plans[held], np.clip(np.tile(u_ref, 10), -2, 2)[held])
    assert feasible.sum() >= 0.75 * len(x)


def test_a_call_splits_its_time_by_part_and_says_which_states_it_planned_for(
    learned, nominal_scene
):
    env, x, u_ref = nominal_scene("racecar-8", 12)
    config = PredictiveConfig()
    _, info = PredictiveFilter(env.system, learned.double(), config)(x, u_ref)
    parts, stages = info["parts_s"], info["stages_s"]
    assert tuple(parts) == PARTS and min(parts.values()) >= 0
    assert tuple(stages) == STAGES and min(stages.values()) >= 0
    total = info["lie_s"] + info["build_s"] + info["solve_s"]
    assert sum(parts.values()) == pytest.approx(total) == sum(stages.values())
    assert info["lie_s"] == parts["linearise"] and info["solve_s"] == parts["solve"]
    # refined: where u_ref held fails its check along its own path, as plan() decides
    held = np.clip(np.tile(u_ref, config.horizon), -2, 2)
    check = PredictiveFilter(env.system, learned.double(), config).residual(x, held)
    np.testing.assert_array_equal(info["refined"], check > config.feasibility_tol)
    assert info["refined"].any() and not info["refined"].all()


@pytest.mark.parametrize("options", [{}, {"warm_iterations": 1, "start_iterations": 1}])
@pytest.mark.parametrize("env_name", ["racecar-8", "racecar-16", "drone-32"])
def test_daqp_and_the_dense_reference_solve_choose_the_same_first_input(
    nominal_scene, env_name, options
):
    """The fast path (DAQP) against the reference (the exact vectorised dual active-set
    method) on the same QPs: the defaults, and the options that trade answers for time
    (the multi-start on the first call, the warm start after)."""
    env, x, u_ref = nominal_scene(env_name, 24)
    barrier = Barrier(env.system).double()
    with torch.no_grad():
        barrier.net[-1].bias += 0.2  # h > 0 at a few states; most are refined
    fast = PredictiveFilter(env.system, barrier, PredictiveConfig(**options))
    reference = PredictiveFilter(
        env.system, barrier, PredictiveConfig(qp_backend="goldfarb-idnani", **options)
    )
    for _ in range(2):
        u, info = fast(x, u_ref)
        u_dense, info_dense = reference(x, u_ref)
        assert info["refined"].any()
        np.testing.assert_array_equal(info["refined"], info_dense["refined"])
        np.testing.assert_allclose(u, u_dense, atol=1e-6, rtol=0)
        np.testing.assert_allclose(info["residual"], info_dense["residual"], atol=1e-8)


def test_the_warm_start_settles_a_state_once_it_keeps_the_condition_and_makes_way(
    learned, nominal_scene
):
    env, x, u_ref = nominal_scene("racecar-8", 12)
    flt = PredictiveFilter(env.system, learned.double(), PredictiveConfig(warm_iterations=1))
    _, first = flt.plan(x, u_ref)
    assert first["stages"]["warm"] == 0  # no plan yet to start from: the multi-start
    plans, second = flt.plan(x, u_ref)
    refined = second["refined"]
    warm = second["warm"]
    assert warm.any() and (refined & warm == warm).all() and (second["start"][warm] == 1).all()
    assert second["stages"]["warm"] > 0
    # what the warm start settled keeps the condition (or violates it no more than the
    # plan it continues) and ends nearer the goal
    bound = np.maximum(first["residual"], flt.config.feasibility_tol)
    assert (second["residual"][warm] <= bound[warm]).all()
    z0, _ = flt.prediction.paths(x)
    goal, pos = z0[:, env.system.robot.n :], env.system.robot.pos
    final = flt.prediction.agent_path(z0, plans)[:, -1, pos]
    nearer = np.linalg.norm(final - goal, axis=1) < np.linalg.norm(z0[:, pos] - goal, axis=1)
    assert nearer[warm].all()
    # without it (the default), every refined state goes through the multi-start
    cold = PredictiveFilter(env.system, learned.double(), PredictiveConfig())
    cold.plan(x, u_ref)
    assert cold.plan(x, u_ref)[1]["stages"]["warm"] == 0


@pytest.mark.parametrize("options", [{}, {"warm_iterations": 1}])
def test_a_batch_refined_in_chunks_gets_the_plans_of_one_pass(
    learned, nominal_scene, monkeypatch, options
):
    env, x, u_ref = nominal_scene("racecar-8", 24)
    config = PredictiveConfig(**options)
    one_pass = PredictiveFilter(env.system, learned.double(), config)
    chunked = PredictiveFilter(env.system, learned.double(), config)
    for _ in range(2):  # the second call tries the warm start, where it is on
        whole, stats = one_pass.plan(x, u_ref)
        with monkeypatch.context() as m:
            m.setattr(predictive_filter, "REFINE_CHUNK", 5)
            parts, chunk_stats = chunked.plan(x, u_ref)
        assert stats["refined"].sum() > 5  # more refined states than a chunk
        np.testing.assert_allclose(parts, whole, atol=1e-6)
        np.testing.assert_array_equal(chunk_stats["start"], stats["start"])


def test_a_safe_reference_passes_unchanged(scene):
    env, _, x, u_ref = scene
    barrier = Barrier(env.system).double()
    with torch.no_grad():
        barrier.net[-1].bias += 1e3  # every condition holds along u_ref's own path
    u, info = PredictiveFilter(env.system, barrier, PredictiveConfig())(x, u_ref)
    np.testing.assert_allclose(u, np.clip(u_ref, -2, 2), atol=1e-6)
    assert info["feasible"].all() and info["solved"].all()


def test_an_empty_batch_and_integer_or_bool_inputs(scene):
    env, barrier, x, u_ref = scene
    flt = PredictiveFilter(env.system, barrier, PredictiveConfig())
    u, info = flt(x[:0], u_ref[:0])
    assert u.shape == (0, env.system.nu) and info["feasible"].shape == (0,)
    for dtype in (torch.long, torch.bool):  # like the QP filter: never rounded to the type
        ref = torch.ones(3, env.system.nu, dtype=dtype)
        u, _ = flt(torch.from_numpy(x[:3]), ref)
        assert u.dtype == torch.get_default_dtype()
        flt.reset()
        as_float, _ = flt(torch.from_numpy(x[:3]), ref.to(torch.get_default_dtype()))
        torch.testing.assert_close(u, as_float)
        flt.reset()


def test_torch_and_casadi_linearise_the_barrier_alike(scene):
    env, barrier, x, u_ref = scene
    out = {}
    for way in ("torch", "casadi"):
        flt = PredictiveFilter(env.system, barrier, PredictiveConfig(gradients=way))
        z0, obstacles = flt.prediction.paths(x)
        pred = flt.prediction
        out[way] = pred.barrier_along(pred.agent_path(z0, np.tile(u_ref, 10)), obstacles)
    for a, b in zip(out["torch"], out["casadi"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """A barrier trained (briefly) on racecar-8's state sets, for scenes of its env."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CBFIRL_CACHE", str(tmp_path_factory.mktemp("cache")))
        torch.manual_seed(0)
        data = load_or_generate(DataConfig(env="racecar-8", episodes=30))
        return barrier_of_env("racecar-8", data, config=BarrierConfig(steps=1000))


def _gap(env, offsets, gap=0.10):
    """The agent at rest before two obstacles at rest whose gap the barrier closes."""
    system, nb = env.system, env.system.body_dim
    x = torch.zeros(len(offsets), system.nx)
    for i, off in enumerate(offsets):
        z = x[i].view(system.num_bodies, nb)
        z[0, :2], z[0, 4:] = torch.tensor([0.2, 0.5 + off]), torch.tensor([0.85, 0.5])
        for j, dy in ((1, gap / 2), (2, -gap / 2)):
            z[j, :2] = z[j, 4:] = torch.tensor([0.5, 0.5 + dy])
        for j in range(3, system.num_bodies):  # the others out of the way, at rest
            z[j, :2] = z[j, 4:] = torch.tensor([0.05 + 0.15 * (j - 3), 0.95])
    return x


@pytest.mark.parametrize("alpha", [1.0, 2.0, 5.0])
def test_where_the_qp_filter_deadlocks_the_predictive_filter_goes_round(learned, alpha):
    offsets = [0.0, 0.02, 0.05]
    env = make_env("racecar-8", num_envs=len(offsets))
    x0, system = _gap(env, offsets), env.system
    qp = rollout(
        env, FilteredPolicy(system.nominal, SafetyFilter(system, learned)), x0, record=True
    )
    speed = system.bodies(qp.states)[:, :, 0, system.robot.vel].norm(dim=-1)
    # it holds the agent near rest before the gap for 3 s or more; whether it then slides
    # past within the episode depends on the platform's rounding in the briefly trained
    # barrier (it did on one CPU and not on another), so the goal is asked of it below
    # only against the predictive filter's
    assert ((speed < 0.05).sum(0) >= 30).all()
    predictive = PredictiveFilter(system, learned, PredictiveConfig(alpha=alpha))
    guarded = FilteredPolicy(system.nominal, predictive)
    r = rollout(env, guarded, x0, record=True)
    assert r.success.all() and (r.contacts == 0).all()
    # it goes round without the stall: the goal in every episode, before the QP filter's
    # (where the QP filter reaches it at all)
    qp_steps = torch.where(qp.success, qp.steps_to_goal, env.horizon + 1)
    assert (r.steps_to_goal + 20 <= qp_steps).all(), (r.steps_to_goal, qp.steps_to_goal)
    # at every step the plan kept the condition on the barrier itself along its path
    assert guarded.stats()["states"] == 3 * env.horizon and guarded.stats()["infeasible"] == 0


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon", 0),
        ("alpha", -1.0),
        ("later_weight", -0.5),
        ("gradients", "jax"),
        ("warm_iterations", -1),
        ("qp_backend", "gurobi"),
    ],  # fmt: skip
)
def test_config_refuses_bad_values(field, value):
    with pytest.raises(ConfigError, match=field):
        PredictiveConfig(**{field: value})


def test_an_alpha_past_one_over_dt_is_refused(scene):
    env, barrier, *_ = scene
    with pytest.raises(ValueError, match="alpha"):
        PredictiveFilter(env.system, barrier, PredictiveConfig(alpha=11.0))


def test_the_linearised_path_equals_the_linear_one_where_the_robot_is_linear(scene):
    env, barrier, x, u_ref = scene
    linear = PredictiveFilter(env.system, barrier, PredictiveConfig())
    generic = PredictiveFilter(env.system, barrier, PredictiveConfig())
    generic.prediction.linear = False  # the nonlinear robots' path: rollouts, Jacobians
    u_linear, info_linear = linear(x, u_ref)
    u_generic, info_generic = generic(x, u_ref)
    np.testing.assert_allclose(u_generic, u_linear, atol=1e-9)
    np.testing.assert_allclose(info_generic["residual"], info_linear["residual"], atol=1e-9)


@pytest.mark.parametrize("name", ["unicycle-8", "quadrotor-16"])
def test_a_nonlinear_robots_predicted_paths_are_the_envs_and_gamma_its_derivative(
    nominal_scene, name
):
    env, x, _ = nominal_scene(name, 6)
    system, n = env.system, 6
    flt = PredictiveFilter(system, Barrier(system).double(), PredictiveConfig(horizon=n))
    assert not flt.linear
    rng = np.random.default_rng(0)
    plan = rng.uniform(-1, 1, size=(len(x), n * system.nu)) * np.tile(system.robot.u_max, n)
    z0, obstacles = flt.prediction.paths(x)
    agent, gamma = flt.prediction.nonlinear_path(z0, plan, jacobian=True)
    state = torch.tensor(x)
    for k in range(n):
        state = system.step(state, torch.tensor(plan[:, k * system.nu : (k + 1) * system.nu]))
        bodies = system.bodies(state).numpy()
        np.testing.assert_allclose(agent[:, k + 1], bodies[:, 0], rtol=1e-12, atol=1e-12)
        for b in range(len(x)):
            for j in range(flt.m):
                assert np.isclose(bodies[b, 1:], obstacles[b, k + 1, j]).all(axis=1).any()
    d, eps = rng.normal(size=plan.shape), 1e-6
    path = flt.prediction.agent_path
    central = (path(z0, plan + eps * d) - path(z0, plan - eps * d)) / (2 * eps)
    np.testing.assert_allclose(np.einsum("bkiu,bu->bki", gamma, d), central, atol=1e-7)


@pytest.mark.parametrize("name", ["unicycle-8", "quadrotor-16"])
def test_the_plan_keeps_the_condition_along_a_nonlinear_robots_path(
    nominal_scene, closing_speed, name
):
    env, x, u_ref = nominal_scene(name, 16)
    barrier = closing_speed[0](env.system).double()
    flt = PredictiveFilter(env.system, barrier, PredictiveConfig())
    plans, stats = flt.plan(x, u_ref)
    assert stats["found"].all()
    assert (np.abs(plans) <= np.tile(env.system.robot.u_max, 10) + 1e-9).all()
    np.testing.assert_allclose(flt.residual(x, plans), stats["residual"], atol=1e-12)
    refined = stats["start"] >= 0
    held = flt.residual(x, np.clip(np.tile(u_ref, 10), -flt.sqp.u_max, flt.sqp.u_max))
    # where u_ref held breaks the condition, the SQP's plan breaks it less
    assert refined.any()
    assert (stats["residual"][refined] <= held[refined] + 1e-9).all()
    assert (stats["residual"][refined] < held[refined] - 1e-6).any()


@pytest.mark.parametrize("name", ["racecar-8", "unicycle-8", "drone-32"])
def test_the_oracle_free_models_plan_without_the_obstacles_goals(
    nominal_scene, closing_speed, name
):
    env, x, u_ref = nominal_scene(name, 16)
    barrier = closing_speed[0](env.system).double()
    z = env.system.bodies(torch.tensor(x)).clone()
    n = env.system.robot.n
    z[:, 1:, n:] += torch.from_numpy(
        np.random.default_rng(0).uniform(-0.5, 0.5, (16, z.shape[1] - 1, z.shape[2] - n))
    )
    moved = z.reshape(x.shape).numpy()

    def first_inputs(model, states):  # a filter of its own: a call warm-starts the next
        config = PredictiveConfig(obstacle_model=model)
        return PredictiveFilter(env.system, barrier, config)(states, u_ref)[0]

    for model in ("constant-velocity", "bounded"):
        u = first_inputs(model, x)
        assert np.abs(u - u_ref).max() > 1e-3  # it acts, so that the goals could tell
        np.testing.assert_array_equal(first_inputs(model, moved), u)
    assert np.abs(first_inputs("known", x) - first_inputs("known", moved)).max() > 1e-3


def test_the_bounded_plan_keeps_the_condition_on_the_tube(learned, nominal_scene):
    env, x, u_ref = nominal_scene("racecar-8", 12)
    barrier = learned.double()
    # a small bound: the tube's radius a t^2 / 2 is 0.125 after the horizon's 1 s (at 2,
    # the racecar's input bound, it is 1, the map's side, and no plan keeps it)
    config = PredictiveConfig(obstacle_model="bounded", obstacle_acceleration=0.25)
    flt = PredictiveFilter(env.system, barrier, config)
    plans, stats = flt.plan(x, u_ref)
    z0, obstacles = flt.prediction.paths(x)
    agent = flt.prediction.agent_path(z0, plans)
    # the worst case on the tube lowers h below its value on the constant-velocity path
    worst, _ = flt.prediction.barrier_along(agent, obstacles, gradient=False)
    cv = PredictiveFilter(env.system, barrier, PredictiveConfig(obstacle_model="constant-velocity"))
    centre, _ = cv.prediction.barrier_along(agent, obstacles, gradient=False)
    np.testing.assert_array_equal(worst[:, 0], centre[:, 0])  # no tube at the start
    assert (worst[:, 1:] < centre[:, 1:]).all()
    np.testing.assert_allclose(flt.residual(x, plans), stats["residual"], atol=1e-12)
    kept = stats["residual"] <= config.feasibility_tol
    assert kept.sum() >= 3
    # a plan that keeps the condition on the tube keeps it on the path at its centre
    assert (cv.residual(x, plans)[kept] <= config.feasibility_tol).all()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("max_constraints", 2.5, "must be an integer"),
        ("horizon", True, "must be an integer"),
        ("detour_angle", float("nan"), "must be a finite number"),
        ("detour_angle", float("inf"), "must be a finite number"),
    ],
)
def test_config_refuses_values_that_would_fail_at_call_time(field, value, message):
    with pytest.raises(ConfigError, match=f"{field} {message}"):
        PredictiveConfig(**{field: value})
