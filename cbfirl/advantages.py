r"""Advantages of a batch of full episodes: GAE, their normalisation, and garage's linear baseline.

A batch is [T, B]: B episodes of T steps each, step t of every episode in row t (episodes
are truncated at the horizon, not terminated). GAE with a baseline V,

    delta_t = r_t + gamma V(s_{t+1}) - V(s_t),    A_t = delta_t + gamma lambda A_{t+1},

with V the value network (ours, bootstrapped at the horizon) or garage's
``LinearFeatureBaseline`` (the authors', YY-GX/CBFIRL at 16e85a1:
src/garage/np/baselines/linear_feature_baseline.py, used by train_trpo_cbf.py:216), a
ridge regression of the discounted returns on

    phi(s, t) = [o, o^2, t / 100, (t / 100)^2, (t / 100)^3, 1],   o = clip(s, -10, 10),

fitted by least squares on (phi' phi + reg I) c = phi' R with reg 1e-5, raised tenfold up to
five times while c has a NaN; garage predicts each batch's values with the fit of the batch
before (0 before the first fit) and pads them with 0 after the last step, so that a path's
tail does not bootstrap (irl_npo_comb.py:280-285, :564-593).
"""

from __future__ import annotations

import torch

LINEAR_REG = 1e-5
"""garage's ``reg_coeff`` of the linear baseline."""


def advantages(rewards, values, last_value, gamma: float, gae_lambda: float):
    """GAE over [T, B] with V(s_T) = ``last_value``: the advantages A and the returns A + V."""
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_value - values[t]
        running = delta + gamma * gae_lambda * running
        adv[t] = running
        next_value = values[t]
    return adv, adv + values


def normalised_advantages(adv: torch.Tensor, how: str) -> torch.Tensor:
    """TRPO's advantages [T * B] from GAE's [T, B]: (A - mean) / std, over all or per step.

    ``per-step``: the moments over the B episodes at each time step, the population std
    (garage's ``center_advs`` on its [episodes, T] advantages, ``tf.nn.moments`` on axis 0).
    """
    if how == "per-step":
        centred = adv - adv.mean(1, keepdim=True)
        return (centred / (adv.std(1, keepdim=True, correction=0) + 1e-8)).flatten(0, 1)
    flat = adv.flatten(0, 1)
    return (flat - flat.mean()) / (flat.std() + 1e-8)


def discounted_returns(rewards: torch.Tensor, gamma: float) -> torch.Tensor:
    """R_t = sum_{k >= t} gamma^(k - t) r_k over [T, B], each episode's own (no bootstrap)."""
    out = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def linear_features(obs: torch.Tensor) -> torch.Tensor:
    """phi [T, B, 2 d + 4] of observations [T, B, d], row t being step t of its episode."""
    o = obs.double().clamp(-10.0, 10.0)
    t = torch.arange(obs.shape[0], dtype=torch.float64)[:, None, None].expand(*obs.shape[:2], 1)
    t = t / 100.0
    return torch.cat([o, o**2, t, t**2, t**3, torch.ones_like(t)], -1)


def fit_linear(obs: torch.Tensor, returns: torch.Tensor) -> torch.Tensor:
    """The coefficients c [2 d + 4] of garage's ridge fit of ``returns`` [T, B] on phi."""
    phi = linear_features(obs).flatten(0, 1)
    target = returns.double().flatten()
    reg = LINEAR_REG
    for _ in range(5):
        gram = phi.T @ phi + reg * torch.eye(phi.shape[1], dtype=torch.float64)
        coeffs = torch.linalg.lstsq(gram, phi.T @ target, driver="gelsd").solution
        if not coeffs.isnan().any():
            break
        reg *= 10
    return coeffs


def predict_linear(coeffs: torch.Tensor | None, obs: torch.Tensor) -> torch.Tensor:
    """V [T, B] of the linear baseline (0 before its first fit, as garage's)."""
    if coeffs is None:
        return obs.new_zeros(obs.shape[:2])
    return (linear_features(obs) @ coeffs).to(obs.dtype)
