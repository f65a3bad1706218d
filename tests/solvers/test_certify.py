"""The verifier certifies a valid barrier, refutes an invalid one, and is sound."""

import numpy as np
import pytest
import torch

from solvers import certify
from solvers.certify import Search, racecar_pair
from solvers.certify_reference import DOMAIN, braking_barrier, fitted_network
from solvers.intervals import Bounds

A = np.zeros((4, 4))
A[0, 2] = A[1, 3] = 1.0
B = np.zeros((4, 2))
B[2, 0] = B[3, 1] = 1.0
RACECAR = racecar_pair(A, B, np.full(2, 2.0), radius=0.07)
"""The racecar's pair under a constant-velocity obstacle: dp' = dv, dv' = -u, |u_i| <= 2."""
ALPHA = 5.0
EPS = 1e-12
braking_bounds, braking_torch = braking_barrier(RACECAR.radius)
"""The braking-distance barrier (solvers.certify_reference), a = c = 2, floor 0.25."""


def distance_torch(q):
    return (q[:, :2].square().sum(1) + EPS).sqrt() - RACECAR.radius


def distance_bounds(q: Bounds) -> Bounds:
    return (q[0:2].square().sum() + EPS).at_least(EPS).sqrt() - RACECAR.radius


def test_a_braking_distance_barrier_is_certified():
    r"""h = sqrt(2 a (s - r - delta) + c^2) - c + n . dv, s = |dp|, n = dp / s, is a valid CBF.

    After Wang, Ames and Egerstedt (2017), smoothed so that it is defined for every s >= 0
    (the root's argument is at least 0.25 there). R1: for s <= r, phi <= sqrt(c^2 - 2 a
    delta) - c = -1.27 and n . dv <= |dv| <= 0.71, so h < 0. R3: grad_dv h = n, so the best
    input adds u_max |n|_1 >= u_max |n|_2 = u_max (to within eps / s^2); L_f h = phi'(x)
    n . dv + (|dv|^2 - (n . dv)^2) / s >= phi' n . dv. Where h >= 0, n . dv >= -phi; if
    n . dv >= 0 then m >= u_max + alpha h > 0; else phi > 0 and L_f h >= -phi' phi =
    -a (1 - c / sqrt(2 a x + c^2)) > -a, so m > u_max - a + alpha h >= 0 with a = u_max
    and any alpha >= 0.
    """
    for condition in ("R1", "R3"):
        result = certify.certify(condition, braking_bounds, braking_torch, RACECAR, DOMAIN,
                                 alpha=ALPHA, search=Search(depth=40))  # fmt: skip
        assert result["verdict"] == "certified", certify.share_text(result)
        assert result["certified_share"] == pytest.approx(1.0)


CAPPED = {"c": 0.6, "floor": 0.01, "delta": 0.08, "cap": 0.15}
"""The braking barrier close to the collision radius (safe at rest from r + delta = 0.15),
its separating speed capped: the certified study's reference barrier."""
capped_bounds, capped_torch = braking_barrier(RACECAR.radius, **CAPPED)


def test_the_capped_braking_barrier_is_certified_on_a_wider_domain():
    r"""h = phi(s) + g(n . dv), phi = sqrt(max(2 a (s - r - delta) + c^2, floor)) - c,
    g(x) = x for x <= 0 and cap tanh(x / cap) for x > 0, is a valid CBF.

    R1: for s <= r, phi <= sqrt(max(c^2 - 2 a delta, floor)) - c = -0.4 and g <= cap =
    0.15, so h < 0 at every relative velocity. R3: where n . dv <= 0, g is the identity
    and the braking barrier's proof holds (where the floor binds phi' = 0 and h >= 0 needs
    n . dv > 0, so this case has phi above it); where n . dv > 0, every term of
    m = g' (phi' n . dv + (|dv|^2 - (n . dv)^2) / s + u_max |n|_1) + alpha h is >= 0 on
    h >= 0, since g' > 0 and phi' >= 0.
    """
    wide = (np.array([-1.3, -1.3, -0.75, -0.75]), np.array([1.4, 1.3, 0.75, 0.65]))
    for condition in ("R1", "R3"):
        result = certify.certify(condition, capped_bounds, capped_torch, RACECAR, wide,
                                 alpha=ALPHA, search=Search(depth=40))  # fmt: skip
        assert result["verdict"] == "certified", certify.share_text(result)
        assert certify.violations(result, capped_torch, RACECAR, alpha=ALPHA,
                                  points=200_000) == 0  # fmt: skip


def test_the_distance_barrier_is_refuted_with_a_counterexample():
    """h = |dp| - r has L_g h = 0: approaching fast, no input keeps it from falling."""
    result = certify.certify("R3", distance_bounds, distance_torch, RACECAR, DOMAIN,
                             alpha=ALPHA, search=Search(depth=16))  # fmt: skip
    assert result["verdict"] == "refuted" and result["refuted_share"] > 0
    q = torch.tensor(result["counterexamples"], dtype=torch.float64)
    h, m = certify.exact_margin(distance_torch, q, RACECAR, ALPHA, 0.0)
    assert ((h >= 0) & (m < 0)).all()  # each one re-evaluated: a violation
    assert certify.violations(result, distance_torch, RACECAR, alpha=ALPHA, points=200_000) == 0


def test_the_bounded_model_costs_the_certificate_its_robust_term():
    """At a_max = 2 the braking barrier (built for u_max alone) no longer holds: a_max |n|_1."""
    result = certify.certify("R3", braking_bounds, braking_torch, RACECAR, DOMAIN, alpha=ALPHA,
                             a_max=2.0, search=Search(depth=20))  # fmt: skip
    assert result["verdict"] == "refuted"


@pytest.fixture(scope="module")
def network():
    """A tanh network of the learned barrier's form fitted to the braking barrier."""
    return fitted_network(braking_torch, DOMAIN, RACECAR.radius)


def test_a_network_fitted_to_the_valid_barrier_is_certified_or_refuted_consistently(network):
    bounds, h = network
    for condition in ("R1", "R3"):
        result = certify.certify(condition, bounds, h, RACECAR, DOMAIN, alpha=ALPHA,
                                 search=Search(depth=40, max_boxes=300_000))  # fmt: skip
        q = torch.tensor(result["counterexamples"], dtype=torch.float64).reshape(-1, 4)
        if len(q):  # a refutation is of the network itself, never of the bounds
            assert certify._violated(condition, h, q, RACECAR, ALPHA, 0.0).all()
        assert certify.violations(result, h, RACECAR, alpha=ALPHA, points=200_000) == 0
        shares = ("certified_share", "refuted_share", "undecided_share")
        assert sum(result[k] for k in shares) == pytest.approx(1.0)
        if condition == "R1":  # its values' bounds are tight; R3's gradients' less so
            assert result["verdict"] == "certified", certify.share_text(result)


@pytest.mark.slow
def test_the_fitted_network_is_certified_and_millions_of_samples_find_no_violation(network):
    """R3 of the network fitted to the valid barrier is proven on the whole domain."""
    bounds, h = network
    result = certify.certify("R3", bounds, h, RACECAR, DOMAIN, alpha=ALPHA,
                             search=Search(depth=40, max_boxes=1_500_000))  # fmt: skip
    assert result["verdict"] == "certified", certify.share_text(result)
    assert certify.violations(result, h, RACECAR, alpha=ALPHA, points=3_000_000) == 0


def test_a_bound_loosened_the_wrong_way_is_caught(monkeypatch):
    """The soundness check can fail: with m's lower bound's sign flipped it finds violations."""
    honest = certify.margin_bounds
    monkeypatch.setattr(certify, "margin_bounds", lambda *args: -honest(*args))
    result = certify.certify("R3", distance_bounds, distance_torch, RACECAR, DOMAIN, alpha=ALPHA,
                             search=Search(depth=12))  # fmt: skip
    assert certify.violations(result, distance_torch, RACECAR, alpha=ALPHA, points=200_000) > 0


def test_a_mean_value_bound_of_h_taken_the_wrong_way_is_caught(monkeypatch):
    """With h's mean-value spread subtracted from its upper end, R1 certifies collision states."""
    honest = certify.value_bounds

    def narrowed(h, at_centre, lo, hi):
        h_lo, h_hi = honest(h, at_centre, lo, hi)
        return h_lo, torch.minimum(h_hi, 2 * at_centre.hi[:, 0] - h_hi)

    def inner(q):  # |dp| - r / 2: h >= 0 on the ring r / 2 <= |dp| <= r, an R1 violation
        return distance_torch(q) + RACECAR.radius / 2

    def inner_bounds(q: Bounds) -> Bounds:
        return distance_bounds(q) + RACECAR.radius / 2

    search = Search(depth=16)
    honest_result = certify.certify("R1", inner_bounds, inner, RACECAR, DOMAIN, alpha=ALPHA,
                                    search=search)  # fmt: skip
    assert honest_result["verdict"] == "refuted"
    assert certify.violations(honest_result, inner, RACECAR, alpha=ALPHA, points=200_000) == 0
    monkeypatch.setattr(certify, "value_bounds", narrowed)
    result = certify.certify("R1", inner_bounds, inner, RACECAR, DOMAIN, alpha=ALPHA,
                             search=search)  # fmt: skip
    assert certify.violations(result, inner, RACECAR, alpha=ALPHA, points=200_000) > 0


def test_the_value_bounds_contain_every_value_and_are_no_wider_than_the_intervals():
    rng = torch.Generator().manual_seed(2)
    lo = torch.rand(512, 4, generator=rng, dtype=torch.float64) * 2 - 1
    hi = lo + torch.rand(512, 4, generator=rng, dtype=torch.float64) * 0.2
    centre = (lo + hi) / 2
    b = braking_bounds(Bounds.of_box(lo, hi))
    h_lo, h_hi = certify.value_bounds(b, braking_bounds(Bounds.of_box(centre, centre)), lo, hi)
    assert ((h_lo >= b.lo[:, 0]) & (h_hi <= b.hi[:, 0])).all()
    assert ((h_lo > b.lo[:, 0]) | (h_hi < b.hi[:, 0])).float().mean() > 0.5  # tighter, mostly
    q = lo + (hi - lo) * torch.rand(200, *lo.shape, generator=rng, dtype=torch.float64)
    h = braking_torch(q.reshape(-1, 4)).reshape(200, -1)
    assert ((h_lo <= h) & (h <= h_hi)).all()


@pytest.mark.parametrize("barrier", ["braking", "capped"])
def test_interval_bounds_contain_every_value_and_gradient(barrier):
    """The capped one's boxes reach the floor and both sides of the cap's kink."""
    bounds, value = {"braking": (braking_bounds, braking_torch),
                     "capped": (capped_bounds, capped_torch)}[barrier]  # fmt: skip
    rng = torch.Generator().manual_seed(1)
    lo = torch.rand(256, 4, generator=rng, dtype=torch.float64) * 2 - 1
    hi = lo + torch.rand(256, 4, generator=rng, dtype=torch.float64) * 0.3
    # and small boxes where the floor binds (s < 0.06), off the origin
    angle = torch.rand(64, generator=rng, dtype=torch.float64) * 2 * torch.pi
    near = torch.stack([angle.cos(), angle.sin()], 1) * (0.02 + 0.03 * torch.rand(64, 1,
                       generator=rng, dtype=torch.float64))  # fmt: skip
    speed = torch.rand(64, 2, generator=rng, dtype=torch.float64) - 0.5
    lo = torch.cat([lo, torch.cat([near, speed], 1)])
    hi = torch.cat([hi, lo[-64:] + 0.005])
    b = bounds(Bounds.of_box(lo, hi))
    for _ in range(20):
        q = (lo + (hi - lo) * torch.rand(len(lo), 4, generator=rng, dtype=torch.float64))
        q.requires_grad_(True)
        h = value(q)
        (g,) = torch.autograd.grad(h.sum(), q)
        assert ((b.lo[:, 0] <= h) & (h <= b.hi[:, 0])).all()
        assert ((b.glo[:, 0] <= g) & (g <= b.ghi[:, 0])).all()


def test_sin_and_cos_bounds_contain_every_value_and_derivative():
    """Boxes narrow and wide (past a whole turn), on both sides of 0, with peaks inside."""
    rng = torch.Generator().manual_seed(3)
    lo = torch.rand(512, 1, generator=rng, dtype=torch.float64) * 20 - 10
    hi = lo + torch.rand(512, 1, generator=rng, dtype=torch.float64) ** 3 * 8
    box = Bounds.of_box(lo, hi)
    for name, derivative in (("sin", torch.cos), ("cos", lambda x: -torch.sin(x))):
        b = getattr(box, name)()
        x = lo + (hi - lo) * torch.linspace(0, 1, 401, dtype=torch.float64)  # [512, 401]
        value, slope = getattr(torch, name)(x), derivative(x)
        assert ((b.lo <= value) & (value <= b.hi)).all()
        assert ((b.glo[:, :, 0] <= slope) & (slope <= b.ghi[:, :, 0])).all()
        # tight: the sampled extremes are within the grid's spacing of the bounds
        assert (b.hi[:, 0] - value.max(1).values).max() < 1e-3
        assert (value.min(1).values - b.lo[:, 0]).max() < 1e-3


def test_a_doomed_pair_collides_under_every_input_tried_and_the_others_are_not_doomed():
    q = torch.tensor([[0.1, 0.0, -1.0, 0.0],    # head-on, close and fast: doomed
                      [0.1, 0.0, 1.0, 0.0],     # moving apart
                      [1.0, 1.0, -0.1, -0.1]],  # far and slow
                     dtype=torch.float64)  # fmt: skip
    assert certify.doomed(q, RACECAR).tolist() == [True, False, False]
    gen = torch.Generator().manual_seed(5)
    start = torch.rand(20_000, 4, generator=gen, dtype=torch.float64) * 0.6 - 0.3
    found = certify.doomed(start, RACECAR)
    assert found.any() and not found.all()
    x = start[found].repeat(50, 1)  # every doomed pair under 50 random piecewise inputs
    hit = torch.zeros(len(x), dtype=torch.bool)
    dt = 1e-3
    for k in range(1000):
        if k % 50 == 0:
            u = (torch.rand(len(x), 2, generator=gen, dtype=torch.float64) * 2 - 1) * 2.0
        hit |= x[:, :2].norm(dim=1) <= RACECAR.radius
        x = torch.cat([x[:, :2] + dt * x[:, 2:] - 0.5 * dt**2 * u, x[:, 2:] - dt * u], 1)
    assert hit.all()


def test_the_doomed_test_is_only_for_a_double_integrators_pair():
    other = certify.PairDynamics(RACECAR.A, certify.ConstantRates(2 * B), RACECAR.u_max,
                                 RACECAR.pos, RACECAR.vel, RACECAR.radius)  # fmt: skip
    assert certify.doomed(torch.zeros(1, 4, dtype=torch.float64), other) is None
