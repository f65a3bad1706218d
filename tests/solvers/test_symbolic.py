import numpy as np
import pytest
import torch

from cbfirl.barrier import Barrier, PositionBarrier
from cbfirl.envs import BUILT_IN, make_env
from solvers.symbolic import compiler_available, evaluate_batch, lie_derivatives


def _states(name, b=6, steps=15, seed=0):
    env = make_env(name, num_envs=b, seed=seed)
    env.reset()
    for _ in range(steps):
        env.step(env.system.nominal(env.state) + 0.5 * torch.randn(b, env.system.nu))
    return env, env.state.double()


def _torch_lie(env, barrier, x):
    x = x.clone().requires_grad_(True)
    h = barrier(x)
    f, g = env.system.f(x.detach()), env.system.g(x.detach())
    lf, lg = [], []
    for k in range(h.shape[1]):
        (grad,) = torch.autograd.grad(h[:, k].sum(), x, retain_graph=True)
        lf.append((grad * f).sum(-1))
        lg.append(torch.einsum("bi,biu->bu", grad, g))
    return h.detach(), torch.stack(lf, 1), torch.stack(lg, 1)


@pytest.mark.parametrize("name", BUILT_IN)
@pytest.mark.parametrize("method", ["mapped", "full"])
def test_lie_derivatives_match_torch_autograd(name, method):
    torch.manual_seed(1)
    env, x = _states(name)
    barrier = Barrier(env.system).double()
    fn = lie_derivatives(env.system, barrier, method=method, compiled=False)
    h, lfh, lgh = evaluate_batch(fn, x.numpy())
    th, tlf, tlg = _torch_lie(env, barrier, x)
    np.testing.assert_allclose(h, th.numpy(), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(lfh, tlf.numpy(), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(lgh, tlg.numpy(), rtol=1e-6, atol=1e-9)
    assert np.abs(lgh).max() > 0  # velocities reach h, so the input reaches it too


@pytest.mark.parametrize("name", BUILT_IN)
def test_lie_derivatives_match_central_differences(name):
    torch.manual_seed(2)
    env, x = _states(name, b=3)
    sys_ = env.system
    barrier = Barrier(sys_).double()
    fn = lie_derivatives(sys_, barrier, compiled=False)
    h, lfh, lgh = evaluate_batch(fn, x.numpy())
    eps = 1e-6
    with torch.no_grad():
        f, g = sys_.f(x), sys_.g(x)  # [B, nx], [B, nx, nu] at these states
        # L_f h = d/dt h(x + t f(x)) at t = 0; L_g h e_j = d/dt h(x + t g(x) e_j)
        hp, hm = barrier(x + eps * f).numpy(), barrier(x - eps * f).numpy()
        np.testing.assert_allclose(lfh, (hp - hm) / (2 * eps), rtol=1e-4, atol=1e-6)
        for j in range(sys_.nu):
            gj = g[..., j]
            d = (barrier(x + eps * gj) - barrier(x - eps * gj)).numpy() / (2 * eps)
            np.testing.assert_allclose(lgh[..., j], d, rtol=1e-4, atol=1e-6)


@pytest.mark.skipif(not compiler_available(), reason="no C compiler")
def test_compiled_equals_interpreted(tmp_path):
    torch.manual_seed(3)
    env, x = _states("racecar-8", b=4)
    barrier = Barrier(env.system).double()
    a = evaluate_batch(lie_derivatives(env.system, barrier, compiled=False), x.numpy())
    fn = lie_derivatives(env.system, barrier, compiled=True, cache_dir=tmp_path)
    for u, v in zip(a, evaluate_batch(fn, x.numpy()), strict=True):
        np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-12)
    (library,) = (tmp_path / "casadi").glob("*.so")  # kept in the cache it was given
    again = lie_derivatives(env.system, barrier, compiled=True, cache_dir=tmp_path)
    np.testing.assert_allclose(evaluate_batch(again, x.numpy())[0], a[0], rtol=1e-12)
    assert list((tmp_path / "casadi").glob("*.so")) == [library]  # found, not compiled anew
    elsewhere = lie_derivatives(env.system, barrier, compiled=True)  # no cache: a temporary one
    np.testing.assert_allclose(evaluate_batch(elsewhere, x.numpy())[0], a[0], rtol=1e-12)


def test_unknown_method():
    env = make_env("racecar-8")
    with pytest.raises(ValueError, match="mapped, full"):
        lie_derivatives(env.system, Barrier(env.system), method="fd")


def test_only_the_relative_state_barrier_embeds_in_casadi():
    system = make_env("racecar-8").system
    with pytest.raises(TypeError, match="has no CasADi form"):
        lie_derivatives(system, PositionBarrier(system))


@pytest.mark.parametrize("name", ["unicycle-8", "quadrotor-16"])
def test_a_barrier_of_ones_own_gets_casadi_lie_derivatives_from_its_casadi_form(
    name, closing_speed
):
    env, x = _states(name)
    torch_only, with_casadi = closing_speed
    barrier = with_casadi(env.system)
    assert barrier.has_casadi_form and not torch_only(env.system).has_casadi_form
    h, lfh, lgh = evaluate_batch(lie_derivatives(env.system, barrier, compiled=False), x.numpy())
    th, tlf, tlg = _torch_lie(env, barrier, x)
    np.testing.assert_allclose(h, th.numpy(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(lfh, tlf.numpy(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(lgh, tlg.numpy(), rtol=1e-9, atol=1e-9)
    assert np.abs(lgh).max() > 0


def test_a_barrier_of_ones_own_without_a_casadi_form_is_refused_by_casadi_alone(closing_speed):
    from solvers.qp_filter import SafetyFilter

    env, x = _states("unicycle-8")
    barrier = closing_speed[0](env.system)
    with pytest.raises(TypeError, match="ClosingSpeed has no CasADi form"):
        lie_derivatives(env.system, barrier)
    u_ref = env.system.nominal(env.state).double().numpy()
    u, info = SafetyFilter(env.system, barrier, lie_derivatives="torch")(x.numpy(), u_ref)
    assert info["solved"].all() and np.isfinite(u).all()
