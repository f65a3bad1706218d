"""A robot's pair in the verifier's coordinates agrees with the full system, for every robot."""

from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from cbfirl.barrier import Barrier
from cbfirl.barrier.pair import (
    RobotRates,
    doomed_states,
    pair_domain,
    pair_dynamics,
    pair_functions,
    pair_value,
)
from cbfirl.envs import get_setting, make_env
from cbfirl.systems import ControlAffineRobot, FullSystem
from solvers import certify
from solvers.certify import ConstantRates, Search
from solvers.config import UsageError
from solvers.obstacles import ObstacleModel

ENVS = ("racecar-8", "drone-32", "unicycle-8", "quadrotor-16")
ALPHA = 5.0


def _pair_states(env: str, count: int, seed: int = 0):
    """Random full states of an env (bodies [count, N + 1, body_dim]) with moving bodies."""
    system = make_env(env).system
    gen = torch.Generator().manual_seed(seed)
    z = torch.randn(count, system.num_bodies, system.body_dim, generator=gen, dtype=torch.float64)
    return system, z * 0.5


def _barrier(system, env):
    torch.manual_seed(0)
    return Barrier(system, collision_radius=get_setting(env).collision_radius).double()


def _full_margin(system, barrier, z, model="constant-velocity"):
    """m of pair (agent, obstacle 0) from the full system: grad h . (f_a + g_a u*, o') + ..."""
    za, zo = z[:, :1].clone().requires_grad_(True), z[:, 1:2].clone().requires_grad_(True)
    h = barrier.pairs(za, zo)[:, 0]
    ga, go = torch.autograd.grad(h.sum(), (za, zo))
    ga, go = ga[:, 0], go[:, 0]
    cv = ObstacleModel(model).drift(system, zo.detach())[:, 0]
    lf = (ga * system.agent_drift(za.detach())[:, 0]).sum(1) + (go * cv).sum(1)
    lg = torch.einsum("bn,bnm->bm", ga, system.agent_input(za.detach())[:, 0])
    u_max = torch.as_tensor(system.robot.u_max, dtype=torch.float64)
    return h.detach(), lf + (lg.abs() * u_max).sum(1) + ALPHA * h.detach()


@pytest.mark.parametrize("env", ENVS)
def test_the_pairs_margin_is_the_full_systems(env):
    """m(w) of the relative form equals L_f h + max L_g h u + alpha h of the full pair."""
    system, z = _pair_states(env, 64)
    barrier = _barrier(system, env)
    n = system.robot.n
    dyn = pair_dynamics(system, barrier, SimpleNamespace(states=z.reshape(len(z), -1).float()), 0.1)
    if isinstance(dyn.rates, RobotRates):  # the unsplit components at their box's centre
        centre = torch.as_tensor((dyn.rates.lo + dyn.rates.hi) / 2)
        keep = [j for j in range(n) if j not in dyn.rates.split]
        z[:, 0, keep] = centre[keep]
    rho = system.body_readout(z, barrier=True)
    q = rho[:, 1] - rho[:, 0]
    r = z[:, 0, list(dyn.rates.split)] if dyn.rates.dims else q[:, :0]
    w = torch.cat([q, r], 1).requires_grad_(True)
    h, m = certify.margin(pair_value(barrier), w, dyn, ALPHA, 0.0)
    h_full, m_full = _full_margin(system, barrier, z)
    torch.testing.assert_close(h.detach(), h_full)
    torch.testing.assert_close(m.detach(), m_full)


@pytest.mark.parametrize("env", ("racecar-8", "drone-32"))
def test_the_known_models_pair_is_the_full_systems(env):
    """Under the known model (the obstacle on its LQR towards its goal), r = s_a - P g_o."""
    system, z = _pair_states(env, 64)
    barrier = _barrier(system, env)
    data = SimpleNamespace(states=z.reshape(len(z), -1).float())
    dyn = pair_dynamics(system, barrier, data, 0.1, known=True)
    n = system.robot.n
    r = z[:, 0, :n] - z[:, 1, n:] @ torch.as_tensor(system.robot.P.T)
    w = torch.cat([z[:, 1, :n] - z[:, 0, :n], r], 1).requires_grad_(True)
    _, m = certify.margin(pair_value(barrier), w, dyn, ALPHA, 0.0)
    torch.testing.assert_close(m.detach(), _full_margin(system, barrier, z, "known")[1])
    domain = pair_domain(system, data, 0.1, dyn)
    assert len(domain[0]) == 2 * n
    if env == "racecar-8":  # sound there too: h raised by 6.0, R3 certified somewhere
        with torch.no_grad():
            barrier.net[-1].bias.fill_(6.0)
        bounds, h = pair_functions(system, barrier)
        result = certify.certify("R3", bounds, h, dyn, domain, alpha=ALPHA,
                                 search=Search(depth=30, max_boxes=20_000))  # fmt: skip
        assert result["certified_share"] > 0, certify.share_text(result)
        assert certify.violations(result, h, dyn, alpha=ALPHA, points=100_000) == 0
    unicycle, _ = _pair_states("unicycle-8", 2)
    with pytest.raises(UsageError, match="--certify-model known: robot unicycle"):
        pair_dynamics(unicycle, _barrier(unicycle, "unicycle-8"), known=True)


def test_each_robot_gets_the_pair_it_has():
    """The racecar's pair is q' = A q - B u; the drone's rates vary with its tilt, the
    unicycle's with its heading and speed, the quadrotor's with its attitude and rate."""
    found = {}
    for env in ENVS:
        system, z = _pair_states(env, 16)
        dyn = pair_dynamics(system, _barrier(system, env),
                            SimpleNamespace(states=z.reshape(len(z), -1).float()))  # fmt: skip
        names = system.robot.state_names
        found[env] = None if isinstance(dyn.rates, ConstantRates) else tuple(
            names[j] for j in dyn.rates.split)  # fmt: skip
    assert found == {"racecar-8": None, "drone-32": ("s6", "s7"),
                     "unicycle-8": ("theta", "v"), "quadrotor-16": ("theta", "omega")}  # fmt: skip


@pytest.mark.parametrize("env", ("drone-32", "unicycle-8", "quadrotor-16"))
def test_the_rates_bounds_hold_every_rate_in_their_box(env):
    system, z = _pair_states(env, 32)
    dyn = pair_dynamics(system, _barrier(system, env),
                        SimpleNamespace(states=z.reshape(len(z), -1).float()))  # fmt: skip
    rates = dyn.rates
    gen = torch.Generator().manual_seed(2)
    lo = torch.as_tensor(rates.lo)[list(rates.split)]
    hi = torch.as_tensor(rates.hi)[list(rates.split)]
    b_lo = lo + (hi - lo) * torch.rand(128, rates.dims, generator=gen, dtype=torch.float64)
    b_hi = b_lo + (hi - b_lo) * torch.rand(128, rates.dims, generator=gen, dtype=torch.float64)
    d_lo, d_hi, g_lo, g_hi = rates.bounds(b_lo, b_hi)
    for _ in range(10):
        r = b_lo + (b_hi - b_lo) * torch.rand(128, rates.dims, generator=gen, dtype=torch.float64)
        d, g = rates.at(r)
        assert ((d_lo <= d) & (d <= d_hi)).all() and ((g_lo <= g) & (g <= g_hi)).all()


def test_the_unicycles_certified_boxes_hold_no_violation():
    """Soundness on a nonlinear robot: no sample inside a certified box violates R1 or R3.

    (h lowered by 1 for R1 and raised by 2 for R3, so that each is certified somewhere
    within a small budget: a random network's gradient bounds over 6-D boxes are loose.)
    """
    system, z = _pair_states("unicycle-8", 256)
    z[:, :, 3] = z[:, :, 3].abs()  # speeds
    data = SimpleNamespace(states=z.reshape(len(z), -1).float())
    barrier = _barrier(system, "unicycle-8")
    dyn = pair_dynamics(system, barrier, data, 0.1)
    domain = pair_domain(system, data, 0.1, dyn)
    assert len(domain[0]) == 6  # q (4) and the agent's heading and speed
    for condition, raised in (("R1", -1.0), ("R3", 2.0)):
        with torch.no_grad():
            barrier.net[-1].bias.fill_(raised)
        bounds, h = pair_functions(system, barrier)
        result = certify.certify(condition, bounds, h, dyn, domain, alpha=ALPHA,
                                 search=Search(depth=30, max_boxes=20_000))  # fmt: skip
        assert result["certified_share"] > 0, certify.share_text(result)
        assert certify.violations(result, h, dyn, alpha=ALPHA, points=100_000) == 0
        if condition == "R1":  # h reads q alone: R1 never splits the agent's heading or speed
            r_lo, r_hi = (np.asarray(d)[dyn.nq :] for d in domain)
            for lo, hi in result["boxes"].values():
                assert (lo[:, dyn.nq :] == r_lo).all() and (hi[:, dyn.nq :] == r_hi).all()


def test_a_readout_velocity_that_is_not_the_positions_rate_is_refused(fast_readout_env):
    system = make_env(fast_readout_env).system
    with pytest.raises(UsageError, match="readout velocity is not its position's rate"):
        pair_dynamics(system, Barrier(system, collision_radius=0.07))


@dataclass(frozen=True, kw_only=True)
class _DragCar(ControlAffineRobot):
    """p' = v, v' = u - c |v| v: nonlinear rates, a square root of a sum of products."""

    def dynamics(self, s, ops):
        speed = ops.sqrt(s[2] * s[2] + s[3] * s[3] + 1e-9)
        return [s[2], s[3], -2 * speed * s[2], -2 * speed * s[3]], [
            [0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]  # fmt: skip


def test_a_users_nonlinear_robot_gets_its_pair_and_sound_rates():
    """A drag car written as a user would: r is its velocity, the rates' bounds hold, and
    the pair's margin is the full system's."""
    robot = _DragCar(name="drag", state_names=("px", "py", "vx", "vy"), dt=0.1,
                     u_max=np.array([2.0, 2.0]), dim=2)  # fmt: skip
    system = FullSystem(robot, num_obstacles=2)
    z = torch.randn(64, 3, system.body_dim, generator=torch.Generator().manual_seed(4),
                    dtype=torch.float64) * 0.5  # fmt: skip
    barrier = Barrier(system, collision_radius=0.07).double()
    dyn = pair_dynamics(system, barrier, SimpleNamespace(states=z.reshape(64, -1).float()))
    assert dyn.rates.split == (2, 3)
    lo, hi = (torch.as_tensor(v)[2:] for v in (dyn.rates.lo, dyn.rates.hi))
    mid = (lo + hi) / 2
    d_lo, d_hi, g_lo, g_hi = dyn.rates.bounds(torch.stack([lo, mid]), torch.stack([mid, hi]))
    for _ in range(20):
        t = torch.rand(2, 2, dtype=torch.float64)
        r = torch.stack([lo + (mid - lo) * t[0], mid + (hi - mid) * t[1]])
        d, g = dyn.rates.at(r)
        assert ((d_lo <= d) & (d <= d_hi)).all() and ((g_lo <= g) & (g <= g_hi)).all()
    rho = system.body_readout(z, barrier=True)
    w = torch.cat([rho[:, 1] - rho[:, 0], z[:, 0, 2:4]], 1).requires_grad_(True)
    h, m = certify.margin(pair_value(barrier), w, dyn, ALPHA, 0.0)
    torch.testing.assert_close(m.detach(), _full_margin(system, barrier, z)[1])


def test_a_state_with_a_doomed_pair_is_counted_and_other_robots_get_none():
    system, z = _pair_states("racecar-8", 3)
    z[:, :, :2] = torch.arange(9, dtype=torch.float64).reshape(1, 9, 1) * 0.3  # far apart
    z[:, :, 2:4] = 0.0
    z[0, 3, :4] = z[0, 0, :4] + torch.tensor([0.1, 0.0, -1.0, 0.0], dtype=torch.float64)
    dyn = pair_dynamics(system, _barrier(system, "racecar-8"))
    assert doomed_states(system, dyn, z.reshape(3, -1)) == 1  # head-on, close and fast
    system, z = _pair_states("unicycle-8", 3)
    dyn = pair_dynamics(system, _barrier(system, "unicycle-8"))
    assert doomed_states(system, dyn, z.reshape(3, -1)) is None
