"""Networks of the learners: MLPs, a tanh-squashed Gaussian policy, observation scaling.

The policy samples z ~ N(mu(s), sigma) and executes a = u_max tanh(z), so every action
is inside the input box and its log-probability is that of the executed action:

    log pi(a | s) = log N(z; mu, sigma) - sum_j log(u_max_j (1 - tanh(z_j)^2)).

Unsquashed (``squashed=False``, the paper's code: garage's Gaussian MLP policy) it is an
unbounded Gaussian around the same mean action, a ~ N(u_max tanh(mu(s)), u_max sigma),
whose samples may leave the box (the env clips them); its mean action, the one
evaluation executes, is the squashed policy's, so a stage that switches starts from the
same behaviour.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn

from cbfirl.io import CheckpointError


def mlp(sizes: list[int], activation: type[nn.Module] = nn.Tanh) -> nn.Sequential:
    """Linear layers of the given sizes with ``activation`` between them."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class Normalizer(nn.Module):
    """Fixed observation scaling clip((s - mean) / std, -10, 10), from demonstrations.

    The floor on std and the clip matter: a feature that is almost constant in the
    demonstrations (an obstacle's mask flag) would otherwise blow up off their support.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def fit(self, obs: torch.Tensor) -> Normalizer:
        """Set mean and std from observations [M, dim] (std floored at 0.05)."""
        self.mean.copy_(obs.mean(0))
        self.std.copy_(obs.std(0).clamp(min=0.05))
        return self

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Scaled observations."""
        return ((obs - self.mean) / self.std).clamp(-10.0, 10.0)


class GaussianPolicy(nn.Module):
    """Tanh-squashed Gaussian policy with a state-independent learned log-std.

    Parameters
    ----------
    obs_dim, act_dim
        Observation and input sizes.
    u_max
        Input bound [act_dim]; actions are u_max tanh(z).
    hidden
        Hidden layer widths.
    squashed
        Actions u_max tanh(z) (True) or the unbounded Gaussian of the module docstring.

    Attributes
    ----------
    mean_layer
        None, or (mean, x) -> mean: a layer on the unsquashed policy's mean action at the
        full states x, which the policy is then N(mean_layer(u_max tanh(mu(s)), x), sigma)
        wherever its methods are given the states (a training stage's, not saved with
        the weights; :class:`cbfirl.stages.StageHooks`).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        *,
        u_max: torch.Tensor,
        hidden: tuple[int, ...] = (64, 64),
        squashed: bool = True,
    ) -> None:
        super().__init__()
        self.squashed = squashed
        self.normalizer = Normalizer(obs_dim)
        self.mean_net = mlp([obs_dim, *hidden, act_dim])
        self.log_std = nn.Parameter(torch.full((act_dim,), -2.0))
        self.register_buffer("u_max", u_max.clone().float())
        self.mean_layer: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None

    def distribution(
        self, obs: torch.Tensor, states: torch.Tensor | None = None
    ) -> torch.distributions.Normal:
        """The pre-squash Gaussian N(mu(s), sigma), or unsquashed the policy itself.

        ``states``: the full states of the observations, for the :attr:`mean_layer`.
        """
        mu = self.mean_net(self.normalizer(obs))
        std = self.log_std.exp().expand_as(mu)
        if not self.squashed:
            mean = self.u_max * torch.tanh(mu)
            if self.mean_layer is not None and states is not None:
                mean = self.mean_layer(mean, states)
            return torch.distributions.Normal(mean, self.u_max * std)
        if self.mean_layer is not None:
            raise ValueError("a layer on the mean action needs the unsquashed policy")
        return torch.distributions.Normal(mu, std)

    def log_prob(
        self, obs: torch.Tensor, action: torch.Tensor, states: torch.Tensor | None = None
    ) -> torch.Tensor:
        """log pi(a | s) [B] of actions a (squashed: inside the input box)."""
        return self.log_prob_under(self.distribution(obs, states), action)

    def log_prob_under(
        self, dist: torch.distributions.Normal, action: torch.Tensor
    ) -> torch.Tensor:
        """log pi(a | s) [B] given the policy's :meth:`distribution` at the states s."""
        if not self.squashed:
            return dist.log_prob(action).sum(-1)
        y = (action / self.u_max).clamp(-1 + 1e-6, 1 - 1e-6)
        z = torch.atanh(y)
        return self._squashed_log_prob(dist, z)

    def _squashed_log_prob(self, dist: torch.distributions.Normal, z: torch.Tensor):
        # log(1 - tanh(z)^2) = 2 (log 2 - z - softplus(-2 z)), stable for large |z|
        log_det = 2 * (math.log(2) - z - nn.functional.softplus(-2 * z))
        return (dist.log_prob(z) - log_det - torch.log(self.u_max)).sum(-1)

    def sample(
        self, obs: torch.Tensor, *, deterministic: bool = False, states: torch.Tensor | None = None
    ):
        """A reparameterised action [B, act_dim] and its log-probability [B]."""
        dist = self.distribution(obs, states)
        z = dist.mean if deterministic else dist.rsample()
        if not self.squashed:
            return z, dist.log_prob(z).sum(-1)
        return self.u_max * torch.tanh(z), self._squashed_log_prob(dist, z)

    def act(self, obs: torch.Tensor, *, deterministic: bool = True) -> torch.Tensor:
        """Action only (the mean action by default, as in evaluation)."""
        return self.sample(obs, deterministic=deterministic)[0]


def load_weights(module: torch.nn.Module | torch.optim.Optimizer, state: dict, source: str) -> None:
    """``module.load_state_dict(state)``; weights of other sizes are a CheckpointError.

    A checkpoint records the layer sizes its weights were made with; when the two
    disagree (an edited or foreign file) torch raises mid-load, which we report as a bad
    checkpoint, ``source`` naming it. A module's weights must also be finite: one NaN in
    a barrier makes every filter condition NaN, and the filters would quietly pass the
    reference through.
    """
    if isinstance(module, torch.nn.Module):
        for name, value in state.items():
            if torch.is_tensor(value) and value.is_floating_point() and not value.isfinite().all():
                raise CheckpointError(f"cannot load {source}: its weight {name} is not finite")
    try:
        module.load_state_dict(state)
    except (RuntimeError, ValueError, KeyError) as e:
        first = str(e).strip().splitlines()
        detail = first[1].strip() if len(first) > 1 else (first[0] if first else type(e).__name__)
        raise CheckpointError(
            f"cannot load {source}: its weights do not fit the layer sizes it records ({detail})"
        ) from None


def gradient_comparison(policy: nn.Module, reg: torch.Tensor, loss: torch.Tensor) -> dict:
    """|grad reg| / |grad loss| and the cosine of the two gradients on ``policy``'s parameters.

    Read off the graph before the update's own backward pass, which it leaves as it is.
    """
    params = [p for p in policy.parameters() if p.requires_grad]

    def flat(x: torch.Tensor) -> torch.Tensor:
        grads = torch.autograd.grad(x, params, retain_graph=True, allow_unused=True)
        return torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                          for g, p in zip(grads, params, strict=True)])  # fmt: skip

    if not reg.requires_grad:  # no state counted: the term is a constant
        return {"regularizer_grad_ratio": 0.0, "regularizer_grad_cosine": 0.0}
    g_reg, g_loss = flat(reg), flat(loss)
    norms = g_reg.norm() * g_loss.norm()
    return {
        "regularizer_grad_ratio": (g_reg.norm() / g_loss.norm().clamp_min(1e-30)).item(),
        "regularizer_grad_cosine": (g_reg @ g_loss / norms).item() if norms > 0 else 0.0,
    }
