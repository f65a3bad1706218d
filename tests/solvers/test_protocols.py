"""solvers on a pair system and a barrier of its protocols alone (toy_pair_system.py)."""

import subprocess
import sys

import numpy as np
import pytest
import torch
from toy_pair_system import ClosingSpeedBarrier, ToyPairSystem, toy_states

from solvers.filters import make_filter
from solvers.inspect import dependencies, dynamics_text, search_counterexamples, search_starts
from solvers.obstacles import ObstacleModel
from solvers.predictive_filter import PredictiveConfig
from solvers.protocols import LinearPairSystem, PairSystem
from solvers.qp_filter import FilterConfig, SafetyFilter
from solvers.symbolic import evaluate_batch, lie_derivatives


@pytest.fixture()
def toy():
    system = ToyPairSystem(num_obstacles=3)
    return system, ClosingSpeedBarrier(system).double(), toy_states(system, 16)


def test_importing_solvers_imports_no_cbfirl_and_no_studies():
    modules = "solvers.filters, solvers.inspect, solvers.symbolic, solvers.qp_filter"
    code = f"import sys, {modules}; print(sorted({{m.split('.')[0] for m in sys.modules}}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "'solvers'" in out.stdout
    assert "'cbfirl'" not in out.stdout and "'studies'" not in out.stdout


def test_the_toy_meets_the_protocols(toy):
    system, _, _ = toy
    assert isinstance(system, PairSystem) and isinstance(system, LinearPairSystem)
    assert not isinstance(object(), PairSystem)


@pytest.mark.parametrize("model", ["known", "constant-velocity"])
def test_casadi_and_torch_lie_derivatives_agree_on_the_toy(toy, model):
    system, barrier, x = toy
    obstacles = ObstacleModel(model)
    torch_form = SafetyFilter(system, barrier, lie_derivatives="torch", obstacle_model=model)
    casadi_form = SafetyFilter(system, barrier, lie_derivatives="casadi", obstacle_model=model)
    for a, b in zip(torch_form.lie_derivatives(x.numpy()), casadi_form.lie_derivatives(x.numpy()),
                    strict=True):  # fmt: skip
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    # and with the full system's f and g, by hand: L_f h = dh/dx f(x), L_g h = dh/dx g(x)
    if obstacles.uses_goal:
        h, lfh, lgh = evaluate_batch(lie_derivatives(system, barrier, method="full"), x.numpy())
        np.testing.assert_allclose(lfh, torch_form.lie_derivatives(x.numpy())[1], atol=1e-9)
        expected = 0.5 * np.ones(2) / np.sqrt(2)  # tau dp / |dp| for dp along the diagonal
        z = torch.zeros(1, system.nx, dtype=torch.float64)
        z[0, 6:8] = torch.tensor([-1.0, -1.0])  # an obstacle one diagonal away
        _, _, lgh0 = evaluate_batch(lie_derivatives(system, barrier), z.numpy())
        np.testing.assert_allclose(lgh0[0, 0], expected, atol=1e-6)


def test_the_bounded_model_subtracts_the_worst_acceleration_on_the_toy(toy):
    system, barrier, x = toy
    cv = SafetyFilter(system, barrier, obstacle_model="constant-velocity").lie_derivatives(
        x.numpy()
    )
    bounded = SafetyFilter(system, barrier, obstacle_model="bounded").lie_derivatives(x.numpy())
    z = system.bodies(x)
    _, dv = barrier.obstacle_gradients(z[:, :1].expand(-1, 3, -1), z[:, 1:])
    np.testing.assert_allclose(bounded[1], cv[1] - 2.0 * dv.norm(dim=-1).numpy(), atol=1e-9)


def test_the_qp_filter_keeps_the_cbf_condition_on_the_toy(toy):
    system, barrier, _ = toy
    x = toy_states(system, 256, seed=1)
    # a slack so dear that where an input meets the condition, the filter's does
    flt = make_filter(system, barrier, FilterConfig(alpha=1.0, slack_weight=1e8))
    u_ref = np.tile([1.0, -1.0], (len(x), 1))
    u, info = flt(x.numpy(), u_ref)
    assert u.shape == (len(x), 2) and np.all(np.abs(u) <= 1 + 1e-9)
    # the condition from the full Jacobian of h in x, another path than the filter's
    h, lfh, lgh = evaluate_batch(lie_derivatives(system, barrier, method="full"), x.numpy())

    def margin(v):
        return (lfh + np.einsum("bmu,bu->bm", lgh, v) + h).min(axis=1)

    kept = margin(u_ref) >= 0
    assert kept.any() and (~kept).any()  # both kinds of state, so both checks bite
    np.testing.assert_allclose(u[kept], u_ref[kept], atol=1e-6)  # nothing to correct
    fixed = ~kept & info["feasible"]
    assert fixed.any() and np.all(margin(u)[fixed] >= -1e-6)
    assert np.all(margin(u) >= -info["slack"] - 1e-9)  # the slack it reports is the shortfall


def test_the_differentiable_qp_filter_gives_gradients_in_the_toy_barrier(toy):
    system, barrier, x = toy
    flt = SafetyFilter(system, barrier)
    u_ref = torch.full((len(x), 2), 0.8, dtype=torch.float64, requires_grad=True)
    u = flt.differentiable(x, u_ref)
    u.sum().backward()
    assert u_ref.grad is not None and barrier.tau.grad is not None


def test_the_predictive_filter_runs_on_the_toy(toy):
    system, barrier, x = toy
    flt = make_filter(system, barrier, PredictiveConfig(horizon=4))
    u, info = flt(x.numpy(), np.zeros((len(x), 2)))
    assert u.shape == (len(x), 2) and np.all(np.isfinite(u)) and info["solved"].shape == (16,)


def test_the_inspection_reads_the_toy(toy):
    system, barrier, x = toy
    text = dynamics_text(system)
    assert "a.vx" in text["agent_f"] and "o.goal_x" in text["obstacle_f"]
    used = dependencies(system, barrier)
    assert "agent.vx" in used["Lgh"] and "obstacle.goal_x" in used["Lfh"]
    assert "obstacle.goal_x" not in used["Lgh"]
    starts, box = search_starts(system, barrier, x, 2, seed=0)
    found = search_counterexamples(system, barrier, starts, box, alpha=1.0)
    assert found["starts"] == 2
