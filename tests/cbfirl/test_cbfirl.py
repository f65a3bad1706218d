import pytest
import torch

from cbfirl import airl, cbfirl
from cbfirl.barrier import Barrier
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import make_env


@pytest.fixture
def parts(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    env = make_env("racecar-8", num_envs=4)
    data = load_or_generate(DataConfig(env="racecar-8", episodes=4, heldout_episodes=2))
    torch.manual_seed(0)
    agent = airl.make_agent(env, data, airl.AIRLConfig())
    return env, data, agent, Barrier(env.system)


def test_derivative_loss_trains_the_policy_and_leaves_the_barrier_frozen(parts):
    env, data, agent, barrier = parts
    config = cbfirl.CBFIRLConfig(weight=2.0, lam=0.0, unsafe_weight=0.0)
    term = cbfirl.regularizer(barrier, env, agent, config)
    # lambda = 0: every state with h >= 0 whose next h is lower violates the condition
    states = data.states[:256]
    torch.manual_seed(1)  # the same action sample for the term and the loss itself
    loss = term({"states": states})
    assert loss.item() > 0
    loss.backward()
    assert agent.policy.mean_net[0].weight.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in barrier.parameters())
    torch.manual_seed(1)
    expected = 2.0 * cbfirl.derivative_loss(barrier, env, agent, states, 0.0)
    assert loss.item() == pytest.approx(expected.item())


def test_weight_zero_is_plain_airl(parts):
    env, _, agent, barrier = parts
    assert cbfirl.regularizer(barrier, env, agent, cbfirl.CBFIRLConfig(weight=0.0)) is None


def test_states_outside_the_safe_set_count_only_with_the_unsafe_term(parts):
    env, data, agent, barrier = parts
    with torch.no_grad():
        barrier.net[-1].bias -= 10.0  # h < 0 at every state
    states = data.states[:256]
    assert cbfirl.derivative_loss(barrier, env, agent, states, 5.0).item() == 0.0
    loss = cbfirl.derivative_loss(
        barrier, env, agent, states, 5.0, unsafe_weight=2.0, unsafe_margin=0.01
    )
    assert loss.item() > 0  # with h < 0, lambda h < 0: the policy must raise h
    loss.backward()
    assert agent.policy.mean_net[0].weight.grad.abs().sum() > 0
