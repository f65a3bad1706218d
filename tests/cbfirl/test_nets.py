import math

import torch
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution

from cbfirl.nets import GaussianPolicy


def _reference(policy, obs):
    base = policy.distribution(obs)
    transforms = [TanhTransform(cache_size=1), AffineTransform(0.0, policy.u_max)]
    return TransformedDistribution(Normal(base.mean, base.stddev), transforms)


def test_squashed_log_prob_matches_torch_transformed_distribution():
    torch.manual_seed(0)
    policy = GaussianPolicy(5, 3, u_max=torch.tensor([2.0, 1.0, 0.5]), hidden=(16,))
    with torch.no_grad():
        policy.log_std.fill_(-0.5)
    obs = torch.randn(64, 5)
    with torch.no_grad():
        action, log_pi = policy.sample(obs)
        reference = _reference(policy, obs).log_prob(action).sum(-1)
        torch.testing.assert_close(log_pi, reference, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(policy.log_prob(obs, action), reference, rtol=1e-3, atol=1e-3)


def test_actions_stay_inside_the_box():
    torch.manual_seed(1)
    u_max = torch.tensor([2.0, 0.5])
    policy = GaussianPolicy(4, 2, u_max=u_max)
    with torch.no_grad():
        policy.log_std.fill_(2.0)  # wide: many samples far in the tails
        action, log_pi = policy.sample(torch.randn(1000, 4))
    assert (action.abs() <= u_max).all() and torch.isfinite(log_pi).all()


def test_the_unbounded_gaussian_keeps_the_mean_action_and_may_leave_the_box():
    torch.manual_seed(2)
    u_max = torch.tensor([2.0, 0.5])
    squashed = GaussianPolicy(4, 2, u_max=u_max, hidden=(8,))
    gaussian = GaussianPolicy(4, 2, u_max=u_max, hidden=(8,), squashed=False)
    gaussian.load_state_dict(squashed.state_dict())
    with torch.no_grad():
        gaussian.log_std.fill_(0.5)
        squashed.log_std.fill_(0.5)
    obs = 3 * torch.randn(512, 4)
    with torch.no_grad():
        torch.testing.assert_close(gaussian.act(obs), squashed.act(obs))  # the same mean
        action, log_pi = gaussian.sample(obs)
        mu = squashed.mean_net(squashed.normalizer(obs))
        reference = Normal(u_max * torch.tanh(mu), u_max * math.exp(0.5))
        torch.testing.assert_close(log_pi, reference.log_prob(action).sum(-1))
        torch.testing.assert_close(gaussian.log_prob(obs, action), log_pi)
    assert (action.abs() > u_max).any()  # unbounded: the env clips these
