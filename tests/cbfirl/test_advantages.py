"""GAE, its normalisation and garage's linear feature baseline, against hand and transcription."""

import numpy as np
import torch

from cbfirl import advantages as adv_module
from cbfirl.advantages import (
    advantages,
    discounted_returns,
    fit_linear,
    linear_features,
    predict_linear,
)


def test_gae_by_hand():
    # T = 2, one episode, gamma = lambda = 0.5, V(s_2) = 2:
    # delta_1 = 2 + 0.5 * 2 - 1 = 2,      A_1 = 2
    # delta_0 = 1 + 0.5 * 1 - 0.5 = 1,    A_0 = 1 + 0.5 * 0.5 * 2 = 1.5
    rewards = torch.tensor([[1.0], [2.0]])
    values = torch.tensor([[0.5], [1.0]])
    adv, returns = advantages(rewards, values, torch.tensor([2.0]), 0.5, 0.5)
    torch.testing.assert_close(adv, torch.tensor([[1.5], [2.0]]))
    torch.testing.assert_close(returns, torch.tensor([[2.0], [3.0]]))


def test_gae_with_lambda_one_is_the_discounted_return_minus_the_value():
    torch.manual_seed(0)
    rewards, values, last = torch.randn(5, 3), torch.randn(5, 3), torch.randn(3)
    adv, _ = advantages(rewards, values, last, 0.9, 1.0)
    ret = last.clone()
    for t in reversed(range(5)):
        ret = rewards[t] + 0.9 * ret
        torch.testing.assert_close(adv[t], ret - values[t])


def test_discounted_returns_by_hand():
    rewards = torch.tensor([[1.0, 0.0], [2.0, 1.0]])  # T = 2, B = 2, gamma = 0.5
    torch.testing.assert_close(discounted_returns(rewards, 0.5),
                               torch.tensor([[2.0, 0.5], [2.0, 1.0]]))  # fmt: skip


def _garage_features(obs):
    """LinearFeatureBaseline._features, transcribed (garage at YY-GX/CBFIRL 16e85a1)."""
    o = np.clip(obs, -10, 10)
    al = np.arange(len(obs)).reshape(-1, 1) / 100.0
    return np.concatenate([o, o**2, al, al**2, al**3, np.ones((len(obs), 1))], axis=1)


def _garage_fit(paths, reg_coeff=1e-5):
    """LinearFeatureBaseline.fit, transcribed."""
    featmat = np.concatenate([_garage_features(p["observations"]) for p in paths])
    returns = np.concatenate([p["returns"] for p in paths])
    for _ in range(5):
        coeffs = np.linalg.lstsq(featmat.T.dot(featmat) + reg_coeff * np.identity(
            featmat.shape[1]), featmat.T.dot(returns), rcond=-1)[0]  # fmt: skip
        if not np.any(np.isnan(coeffs)):
            break
        reg_coeff *= 10
    return coeffs


def test_the_linear_baseline_is_garages():
    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(50, 6, 3, generator=gen, dtype=torch.float64) * 6  # some past +-10
    returns = torch.randn(50, 6, generator=gen, dtype=torch.float64)
    paths = [{"observations": obs[:, b].numpy(), "returns": returns[:, b].numpy()}
             for b in range(6)]  # fmt: skip
    for b in range(6):  # each episode's own time index, step t in row t
        np.testing.assert_allclose(linear_features(obs)[:, b].numpy(),
                                   _garage_features(paths[b]["observations"]))  # fmt: skip
    coeffs = fit_linear(obs, returns)
    np.testing.assert_allclose(coeffs.numpy(), _garage_fit(paths), rtol=1e-8, atol=1e-10)
    predicted = predict_linear(coeffs, obs)
    for b in range(6):
        np.testing.assert_allclose(predicted[:, b].numpy(),
                                   _garage_features(paths[b]["observations"]) @ _garage_fit(paths),
                                   rtol=1e-8, atol=1e-10)  # fmt: skip
    assert not predict_linear(None, obs).any()  # unfitted: 0, as garage's
    assert adv_module.LINEAR_REG == 1e-5
