import pytest
import torch

from cbfirl import airl, cbf_loss
from cbfirl.barrier import Barrier, PositionBarrier
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import make_env
from cbfirl.nets import gradient_comparison
from solvers.config import ConfigError


@pytest.fixture
def parts(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    env = make_env("racecar-8", num_envs=4)
    data = load_or_generate(DataConfig(env="racecar-8", episodes=4, heldout_episodes=2))
    torch.manual_seed(0)
    agent = airl.make_agent(env, data, airl.AIRLConfig())
    return env, data, agent, Barrier(env.system)


def _loss(*args, **kwargs):
    return cbf_loss.derivative_loss(cbf_loss.derivative_penalties(*args, **kwargs))


def test_derivative_loss_trains_the_policy_and_leaves_the_barrier_frozen(parts):
    env, data, agent, barrier = parts
    config = cbf_loss.CBFIRLConfig(weight=2.0, alpha=0.0, unsafe_weight=0.0)
    term = cbf_loss.regularizer(barrier, env, agent.policy, config)
    # alpha = 0: every state with h >= 0 whose next h is lower violates the condition
    states = data.states[:256]
    torch.manual_seed(1)  # the same action sample for the term and the loss itself
    loss = term({"states": states})
    assert loss.item() > 0
    loss.backward()
    assert agent.policy.mean_net[0].weight.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in barrier.parameters())
    torch.manual_seed(1)
    expected = 2.0 * _loss(barrier, env, agent.policy, states, 0.0)
    assert loss.item() == pytest.approx(expected.item())


def test_weight_zero_is_plain_airl(parts):
    env, _, agent, barrier = parts
    assert (
        cbf_loss.regularizer(barrier, env, agent.policy, cbf_loss.CBFIRLConfig(weight=0.0)) is None
    )


def test_states_outside_the_safe_set_count_only_with_the_unsafe_term(parts):
    env, data, agent, barrier = parts
    with torch.no_grad():
        barrier.net[-1].bias -= 10.0  # h < 0 at every state
    states = data.states[:256]
    assert _loss(barrier, env, agent.policy, states, 5.0).item() == 0.0
    loss = _loss(barrier, env, agent.policy, states, 5.0, unsafe_weight=2.0, unsafe_margin=0.01)
    assert loss.item() > 0  # with h < 0, alpha h < 0: the policy must raise h
    loss.backward()
    assert agent.policy.mean_net[0].weight.grad.abs().sum() > 0


def test_condition_is_the_discrete_cbf_condition(parts):
    # one state by hand: c = (h(T(x, pi(x))) - h(x)) / dt + alpha h(x), penalised below 0
    env, data, agent, barrier = parts
    x = data.states[:64]
    with torch.no_grad():
        inside = barrier.h(x) >= 0
    x = x[inside][:1]
    assert len(x) == 1
    torch.manual_seed(3)
    loss = _loss(barrier, env, agent.policy, x, 2.0)
    torch.manual_seed(3)
    with torch.no_grad():
        u, _ = agent.policy.sample(env.observe(x))
        h, h_next = barrier.h(x), barrier.h(env.system.step(x, u))
        c = (h_next - h) / env.system.dt + 2.0 * h
    assert loss.item() == pytest.approx(torch.relu(-c).item(), abs=1e-6)


def test_config_rejects_values_it_cannot_take():
    with pytest.raises(ValueError, match="alpha must be non-negative"):
        cbf_loss.CBFIRLConfig(alpha=-1.0)
    with pytest.raises(ValueError, match="weight must be non-negative"):
        cbf_loss.CBFIRLConfig(weight=float("nan"))


def test_the_term_reports_whether_it_was_active(parts):
    env, data, agent, barrier = parts
    states = data.states[:256]
    term = cbf_loss.regularizer(barrier, env, agent.policy, cbf_loss.CBFIRLConfig(alpha=0.0))
    torch.manual_seed(1)
    loss = term({"states": states})
    torch.manual_seed(1)
    penalty = cbf_loss.derivative_penalties(barrier, env, agent.policy, states, 0.0)
    assert term.diagnostics["penalised_fraction"] == (penalty > 0).sum().item() / 256 > 0
    assert term.diagnostics["mean_penalty"] == pytest.approx(loss.item())
    with torch.no_grad():
        barrier.net[-1].bias -= 10.0  # no state in the safe set: eq. 4 is inactive
    term({"states": states})
    assert term.diagnostics == {"penalised_fraction": 0.0, "mean_penalty": 0.0}


def test_gradient_comparison_is_the_ratio_and_cosine_of_the_two_gradients():
    net = torch.nn.Linear(3, 1)
    x = torch.randn(16, 3)
    loss, reg = net(x).square().mean(), 3.0 * net(x).mean()
    out = gradient_comparison(net, reg, loss)
    g = [
        torch.cat([t.reshape(-1) for t in torch.autograd.grad(y, list(net.parameters()))])
        for y in (net(x).square().mean(), 3.0 * net(x).mean())
    ]
    assert out["regularizer_grad_ratio"] == pytest.approx((g[1].norm() / g[0].norm()).item())
    cosine = (g[0] @ g[1] / (g[0].norm() * g[1].norm())).item()
    assert out["regularizer_grad_cosine"] == pytest.approx(cosine)
    assert all(p.grad is None for p in net.parameters())  # the update's own backward untouched


def test_ppo_update_records_the_loss_diagnostics(parts):
    env, data, agent, barrier = parts
    config = airl.AIRLConfig(steps_per_iteration=400, minibatch=100, ppo_epochs=1)
    env = make_env("racecar-8", num_envs=4)
    term = cbf_loss.regularizer(barrier, env, agent.policy, cbf_loss.CBFIRLConfig(alpha=0.0))
    m = airl.iterate(agent, env, data, config, torch.Generator().manual_seed(0), term)
    for key in ("derivative_penalised_fraction", "derivative_mean_penalty",
                "regularizer_grad_ratio", "regularizer_grad_cosine"):  # fmt: skip
        assert key in m and m[key] == m[key]  # present and not NaN
    assert 0 <= m["derivative_penalised_fraction"] <= 1
    assert -1 <= m["regularizer_grad_cosine"] <= 1


def _centred(barrier, states):
    """The barrier shifted so that about half of ``states`` are in its safe set."""
    with torch.no_grad():
        barrier.net[-1].bias -= barrier.h(states).median()
    return barrier


def test_the_look_ahead_holds_the_action_for_k_steps(parts):
    env, data, agent, barrier = parts
    x = data.states[:32]
    u = torch.randn(32, 2)
    c = cbf_loss.condition(barrier, env, x, u, 0.5, steps=2)
    x2 = env.system.step(env.system.step(x, u), u)
    with torch.no_grad():
        h, h2 = barrier.h(x), barrier.h(x2)
    torch.testing.assert_close(c, (h2 - h) / (2 * env.system.dt) + 0.5 * h)


def test_the_look_ahead_condition_has_the_gradient_of_finite_differences(parts):
    env, data, _, barrier = parts
    barrier = _centred(barrier, data.states[:64]).double()
    x = data.states[:6].double()
    u = torch.randn(6, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda u: cbf_loss.condition(barrier, env, x, u, 0.5, steps=2), (u,), eps=1e-6, atol=1e-5
    )


def test_the_authors_penalties_each_active_where_their_condition_fails(parts):
    env, data, agent, barrier = parts
    states = data.states[:512]
    barrier = _centred(barrier, states)
    torch.manual_seed(5)
    penalty = cbf_loss.authors_penalties(barrier, env, agent.policy, states)
    torch.manual_seed(5)
    with torch.no_grad():
        u, _ = agent.policy.sample(env.observe(states))
        h = barrier.h(states)
        d = 2 * env.system.dt * cbf_loss.condition(barrier, env, states, u, 0.5, steps=2)
    inside = h >= 0
    cases = {
        "safe, violated": inside & (d < 0),
        "safe, held": inside & (d >= 0),
        "unsafe, short of the margin": ~inside & (d < 1e-3),
        "unsafe, rising enough": ~inside & (d >= 1e-3),
    }
    assert all(m.any() for m in cases.values()), {k: int(m.sum()) for k, m in cases.items()}
    expected = torch.where(inside, torch.relu(-d), 2.0 * torch.relu(1e-3 - d))
    torch.testing.assert_close(penalty.detach(), expected)
    assert (penalty[cases["safe, held"] | cases["unsafe, rising enough"]] == 0).all()
    assert (penalty[cases["safe, violated"] | cases["unsafe, short of the margin"]] > 0).all()
    penalty.mean().backward()  # every state counts, and the policy gets the gradient
    assert agent.policy.mean_net[0].weight.grad.abs().sum() > 0


def test_one_step_authors_form_is_equation_4_times_dt(parts):
    env, data, agent, barrier = parts
    states = data.states[:256]
    barrier = _centred(barrier, states)
    torch.manual_seed(2)
    ours = cbf_loss.derivative_penalties(barrier, env, agent.policy, states, 5.0, unsafe_weight=1.0)
    torch.manual_seed(2)
    theirs = cbf_loss.authors_penalties(
        barrier, env, agent.policy, states, steps=1, gain=5.0, unsafe_weight=0.0
    )
    with torch.no_grad():
        inside = barrier.h(states) >= 0
    torch.testing.assert_close(theirs[inside], env.system.dt * ours[inside])


@pytest.mark.parametrize(("steps", "reached"), [(2, [False, False, True]), (3, [True] * 3)])
def test_the_drone_inputs_that_reach_a_position_barrier_through_the_look_ahead(steps, reached):
    # position is three integrators from the tilt inputs u0, u1 and two from u2: the
    # two-step look-ahead of the authors' loss reaches only u2, three steps reach all
    env = make_env("drone-32", num_envs=16, seed=0)
    env.reset()
    torch.manual_seed(0)
    barrier = PositionBarrier(env.system, observation_radius=8.6, top_k=12).double()
    x = env.state.double()
    u = torch.zeros(16, 3, dtype=torch.float64, requires_grad=True)
    c = cbf_loss.condition(barrier, env, x, u, 0.5, steps=steps)
    (grad,) = torch.autograd.grad(c.sum(), u)
    assert (grad.abs().sum(0) > 0).tolist() == reached


@pytest.mark.parametrize(("replacement", "drawn"), [(False, 16), (True, 64)])
def test_the_authors_states_are_drawn_with_replacement_when_asked(
    parts, monkeypatch, replacement, drawn
):
    env, data, agent, barrier = parts
    seen = []

    def spy(barrier, env, policy, states, **kw):
        seen.append(states)
        return states.new_zeros(states.shape[0])

    monkeypatch.setattr(cbf_loss, "authors_penalties", spy)
    config = cbf_loss.CBFIRLConfig(loss="authors", weight=1.0, states=64, replacement=replacement)
    term = cbf_loss.regularizer(barrier, env, agent.policy, config)
    minibatch = data.states[:16]
    term({"states": minibatch})
    (states,) = seen
    assert states.shape[0] == drawn  # without replacement at most the minibatch's 16
    rows = (states[:, None] == minibatch[None]).all(-1)
    assert rows.any(-1).all()  # every drawn state is one of the minibatch's
    if replacement:
        assert (rows.sum(0) > 1).any()  # 64 from 16: some drawn twice


def test_the_recorded_look_ahead_moves_the_obstacles_as_the_authors_do(parts):
    """The agent: k Euler steps holding u; the obstacles: the recorded next state, then at
    its velocity (comb_core.py:546-583), by hand on the racecar with dt = 0.1."""
    env, data, _, _ = parts
    system = env.system
    x = data.states[:1].clone()
    x_next = data.states[1:2].clone()
    u = torch.tensor([[1.0, -0.5]])
    ahead = cbf_loss.recorded_ahead(env, x, u, x_next, steps=2)
    z, z_next, z_ahead = (system.bodies(t)[0] for t in (x, x_next, ahead))
    p, v = z[0, :2], z[0, 2:4]
    p1, v1 = p + 0.1 * v, v + 0.1 * u[0]
    torch.testing.assert_close(z_ahead[0, :2], p1 + 0.1 * v1)
    torch.testing.assert_close(z_ahead[0, 2:4], v1 + 0.1 * u[0])
    torch.testing.assert_close(z_ahead[1:, :2], z_next[1:, :2] + 0.1 * z_next[1:, 2:4])
    torch.testing.assert_close(z_ahead[1:, 2:], z_next[1:, 2:])  # velocity and goal held


def test_the_authors_padding_zeroes_the_next_state_of_each_paths_last_step(parts, monkeypatch):
    env, data, agent, barrier = parts
    seen = []

    def spy(barrier, env, policy, states, *, next_states=None, **kw):
        seen.append(next_states)
        return states.new_zeros(states.shape[0])

    monkeypatch.setattr(cbf_loss, "authors_penalties", spy)
    rows = {"states": data.states[:4], "next_states": data.states[4:8],
            "last": torch.tensor([False, True, False, True])}  # fmt: skip
    for pad in (False, True):
        config = cbf_loss.CBFIRLConfig(loss="authors", lookahead_obstacles="recorded",
                                       pad_last=pad)  # fmt: skip
        cbf_loss.regularizer(barrier, env, agent.policy, config)(rows)
    unpadded, padded = seen
    assert torch.equal(unpadded, data.states[4:8])
    assert torch.equal(padded[[0, 2]], data.states[[4, 6]]) and not padded[[1, 3]].any()
    with pytest.raises(ConfigError, match="pad_last"):
        cbf_loss.CBFIRLConfig(loss="authors", pad_last=True)
    with pytest.raises(ConfigError, match="lookahead_obstacles"):
        cbf_loss.CBFIRLConfig(lookahead_obstacles="recorded")


def test_a_batch_records_each_steps_next_state_and_its_paths_end(parts):
    env, data, agent, _ = parts
    batch = airl.collect(env, agent.policy, torch.Generator().manual_seed(0))
    assert torch.equal(batch["next_states"][:-1], batch["states"][1:])
    assert torch.equal(batch["next_states"][-1], env.state)
    assert batch["last"][-1].all() and not batch["last"][:-1].any()
