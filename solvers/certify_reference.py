r"""Reference barriers of the verifier: a valid CBF of the double integrator's pair, and a network.

The braking-distance barrier, after Wang, Ames and Egerstedt (2017), smoothed so that it is
defined for every s >= 0,

    h(q) = sqrt(2 a (s - r - delta) + c^2) - c + n . dv,   s = |dp|, n = dp / s,
    delta = (c^2 - floor) / (2 a) - r   (the root's argument at least ``floor`` at s = 0),

is a valid CBF of the pair dp' = dv, dv' = -u, |u_i| <= a, for every alpha >= 0 (its proof
is the docstring of ``tests/solvers/test_certify.py``'s known-answer test). A tanh network of
the learned barrier's form fitted to it (:func:`fitted_network`) asks how much of that
validity the verifier's interval bounds can prove of a network: the verifier's completeness,
apart from whether a trained barrier is valid.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from solvers.certify import network_barrier
from solvers.intervals import Bounds, cat

EPS = 1e-12
"""The distance's smoothing, sqrt(|dp|^2 + eps), as the learned barrier's."""
DOMAIN = (np.array([-1.5, -1.5, -0.5, -0.5]), np.array([1.5, 1.5, 0.5, 0.5]))
"""The racecar pair's box the braking barrier's proof is written for (|dv| <= 0.71)."""
VELOCITY_SCALE = 0.53
"""What :func:`fitted_network`'s features divide the relative velocity by (positions by
the collision radius), as the learned barrier scales its inputs."""


def braking_barrier(radius: float, *, brake: float = 2.0, c: float = 2.0, floor: float = 0.25,
                    delta: float | None = None,
                    cap: float | None = None) -> tuple[Callable, Callable]:  # fmt: skip
    """The braking-distance barrier's bounds over boxes and its values at points q [P, 4].

    ``delta`` None: the offset at which the root's argument is ``floor`` at s = 0 (the
    module's); a smaller one keeps the root at ``floor`` near s = 0 (phi' = 0 there).
    ``cap``: the separating speed n . dv enters as cap tanh(n . dv / cap) where positive, so
    that R1 holds with a small offset: h <= phi(r) + cap on the collision set, and where
    capped L_g h only shrinks while L_f h and alpha h stay >= 0 (the proof's first case).
    """
    delta = (c * c - floor) / (2 * brake) - radius if delta is None else delta

    def h(q: torch.Tensor) -> torch.Tensor:
        s = (q[:, :2].square().sum(1) + EPS).sqrt()
        phi = (2 * brake * (s - radius - delta) + c * c).clamp(min=floor).sqrt() - c
        closing = (q[:, :2] * q[:, 2:4]).sum(1) / s
        if cap is None:
            return phi + closing
        return phi + torch.where(closing > 0, cap * torch.tanh(closing / cap), closing)

    def bounds(q: Bounds) -> Bounds:
        s = (q[0:2].square().sum() + EPS).at_least(EPS).sqrt()
        shifted = (s - (radius + delta)).scale(torch.tensor([2 * brake], dtype=torch.float64))
        phi = (shifted + c * c).floored(floor).sqrt() - c
        n = (q[0:2] * cat([s.reciprocal(), s.reciprocal()])).within(-1.0, 1.0)
        closing = (n * q[2:4]).sum()
        return phi + (closing if cap is None else closing.capped(cap))

    return bounds, h


def fitted_network(h_fn: Callable, domain: tuple[np.ndarray, np.ndarray], radius: float, *,
                   steps: int = 1500, seed: int = 0) -> tuple[Callable, Callable]:  # fmt: skip
    """A 32x32 tanh network on the learned barrier's features fitted to ``h_fn``.

    Its inputs q scaled by 1 / radius (positions) and 1 / :data:`VELOCITY_SCALE`
    (velocities), and (|dp| - r) / r; least squares on uniform samples of ``domain``, by
    Adam. Returns its bounds and its values.
    """
    scale = torch.tensor([1 / radius, 1 / radius, 1 / VELOCITY_SCALE, 1 / VELOCITY_SCALE],
                         dtype=torch.float64)  # fmt: skip
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(5, 32), torch.nn.Tanh(), torch.nn.Linear(32, 32),
                              torch.nn.Tanh(), torch.nn.Linear(32, 1)).double()  # fmt: skip

    def features(q):
        s = (q[:, :2].square().sum(1, keepdim=True) + EPS).sqrt()
        return torch.cat([q * scale, (s - radius) / radius], 1)

    fit(lambda q: net(features(q)).squeeze(1), net.parameters(), h_fn, domain, steps=steps,
        generator=gen)  # fmt: skip
    layers = [(m.weight.detach(), m.bias.detach()) for m in net if isinstance(m, torch.nn.Linear)]
    bounds = network_barrier(layers, scale, radius, slice(0, 2))
    return bounds, lambda q: net(features(q)).squeeze(1)


def fit(model: Callable, parameters, h_fn: Callable, domain: tuple[np.ndarray, np.ndarray], *,
        steps: int, generator: torch.Generator, samples: int = 4096,
        lr: float = 3e-3) -> float:  # fmt: skip
    """Fit ``model`` to ``h_fn`` by least squares; the last step's loss.

    Adam on fresh uniform draws of ``domain`` at each step, in float64.
    """
    lo, hi = (torch.as_tensor(v, dtype=torch.float64) for v in domain)
    opt = torch.optim.Adam(parameters, lr=lr)
    for _ in range(steps):
        q = lo + (hi - lo) * torch.rand(samples, len(lo), generator=generator, dtype=torch.float64)
        loss = (model(q) - h_fn(q)).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return float(loss.detach())
