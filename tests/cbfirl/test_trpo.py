import pytest
import torch

from cbfirl.nets import GaussianPolicy
from cbfirl.trpo import TRPOConfig, conjugate_gradient, gaussian_fisher, trpo_step


def test_conjugate_gradient_solves_a_positive_definite_system():
    gen = torch.Generator().manual_seed(0)
    m = torch.randn(12, 12, generator=gen, dtype=torch.float64)
    a = m @ m.T + torch.eye(12, dtype=torch.float64)
    b = torch.randn(12, generator=gen, dtype=torch.float64)
    x = conjugate_gradient(lambda v: a @ v, b, iterations=12)
    torch.testing.assert_close(x, torch.linalg.solve(a, b))


def _problem(seed=0, weight=0.0):
    """A small policy-gradient problem: a batch sampled from a policy, with advantages."""
    torch.manual_seed(seed)
    policy = GaussianPolicy(4, 2, u_max=torch.ones(2), hidden=(16, 16))
    policy.log_std.data.fill_(0.0)
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(512, 4, generator=gen)
    with torch.no_grad():
        old = policy.distribution(obs)
        old = torch.distributions.Normal(old.mean.clone(), old.stddev.clone())
        actions, log_pi_old = policy.sample(obs)
    adv = actions[:, 0] - actions[:, 1] + 0.1 * torch.randn(512, generator=gen)

    def loss(dist=None):
        dist = policy.distribution(obs) if dist is None else dist
        ratio = (policy.log_prob_under(dist, actions) - log_pi_old).exp()
        return -(ratio * adv).mean() + weight * dist.mean[:, 0].square().mean()

    def distribution():
        return policy.distribution(obs)

    def kl():  # from the sampling policy, which every step below starts from
        return torch.distributions.kl_divergence(old, distribution()).sum(-1).mean()

    return policy, loss, distribution, kl


@pytest.mark.parametrize("squashed", [True, False])
def test_the_fisher_product_is_the_hessian_of_the_kl(squashed):
    policy, _, distribution, _ = _problem()
    policy.squashed = squashed
    params = list(policy.parameters())
    now = distribution()
    old = torch.distributions.Normal(now.mean.detach(), now.stddev.detach())
    kl = torch.distributions.kl_divergence(old, distribution()).sum(-1).mean()
    grad = torch.cat([g.reshape(-1) for g in torch.autograd.grad(kl, params, create_graph=True)])
    v = torch.randn(grad.numel(), generator=torch.Generator().manual_seed(1))
    hessian_v = torch.cat([g.reshape(-1) for g in torch.autograd.grad(grad @ v, params)])
    fisher_v = gaussian_fisher(distribution(), params, damping=0.0)(v)
    assert hessian_v.norm() > 1.0  # a real curvature, not zeros on both sides
    torch.testing.assert_close(fisher_v, hessian_v, rtol=1e-4, atol=1e-5)
    damped = gaussian_fisher(distribution(), params, damping=0.5)(v)
    torch.testing.assert_close(damped, fisher_v + 0.5 * v)


@pytest.mark.parametrize("weight", [0.0, 1000.0])
def test_a_step_improves_the_objective_within_the_kl_bound(weight):
    config = TRPOConfig(max_kl=0.01)
    policy, loss, distribution, kl = _problem(weight=weight)
    before = loss().item()
    stats = trpo_step(policy, loss, distribution, config)
    assert stats["step_fraction"] > 0  # a step was taken...
    assert stats["loss_after"] < before and loss().item() == pytest.approx(stats["loss_after"])
    assert stats["kl"] <= config.max_kl and kl().item() == pytest.approx(stats["kl"])
    # the step length comes from the KL, not from the regulariser's weight
    assert stats["kl"] > 0.1 * config.max_kl


def test_a_smaller_trust_region_takes_a_smaller_step():
    small, large = (_problem() for _ in range(2))
    trpo_step(*small[:3], TRPOConfig(max_kl=1e-4))
    trpo_step(*large[:3], TRPOConfig(max_kl=1e-2))
    assert small[3]().item() <= 1e-4 < large[3]().item() <= 1e-2


def test_without_an_improving_step_the_policy_stays():
    policy, _, distribution, _ = _problem()
    before = [p.detach().clone() for p in policy.parameters()]

    def flat(dist):  # an objective with no descent direction
        return sum((p * 0).sum() for p in policy.parameters())

    stats = trpo_step(policy, flat, distribution, TRPOConfig())
    assert stats["step_fraction"] == 0.0 and stats["loss_after"] == stats["loss_before"]
    for p, q in zip(policy.parameters(), before, strict=True):
        assert torch.equal(p, q)


def test_same_problem_same_step():
    a, b = _problem(seed=3), _problem(seed=3)
    trpo_step(*a[:3], TRPOConfig())
    trpo_step(*b[:3], TRPOConfig())
    for p, q in zip(a[0].parameters(), b[0].parameters(), strict=True):
        assert torch.equal(p, q)


@pytest.mark.parametrize(
    ("field", "value"),
    [("max_kl", 0.0), ("max_kl", float("nan")), ("backtrack_ratio", 1.5), ("cg_iterations", 0)],
)
def test_config_refuses_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        TRPOConfig(**{field: value})
