"""CasADi models of the full systems and exact Lie derivatives of a learned barrier.

The drift and input matrix come from the robot's one definition, as the torch form does
(:meth:`solvers.protocols.PairSystem.f_casadi`). The barrier gives its CasADi form
(:meth:`solvers.protocols.PairBarrier.pairs_casadi`; a learned network embeds its torch
weights as they are), and CasADi's algorithmic
differentiation gives, for every obstacle k,

    L_f h_k(x) = dh_k/dx . f(x),        L_g h_k(x) = dh_k/dx . g(x),

exactly (never by finite differences). h_k depends on x only through the agent and
obstacle k, so the fast form is one agent-obstacle function, differentiated once and
mapped over the N obstacles; ``method="full"`` differentiates the stacked h(x) in the
full state instead and serves as the reference. With ``compiled=True`` the function is
generated as C, compiled with ``-O3`` and loaded back, cached by the hash of its source;
off by default, as it is no faster than CasADi's virtual machine on these dense
products (BENCHMARKS.md).
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

from solvers.obstacles import KNOWN, ObstacleModel
from solvers.protocols import PairBarrier, PairSystem


def barrier_expression(barrier: PairBarrier, z_agent, z_obstacle):
    """h of agent-obstacle pairs as a CasADi expression (the barrier's own CasADi form).

    ``z_agent`` and ``z_obstacle`` are [nb, M] (one pair per column); the result is
    [1, M]. A learned network embeds its weights as they are.
    """
    if not barrier.has_casadi_form:
        raise TypeError(
            f"a {type(barrier).__name__} has no CasADi form (pairs_casadi); use the torch "
            "Lie derivatives (FilterConfig.lie_derivatives='torch')"
        )
    return barrier.pairs_casadi(z_agent, z_obstacle)


def pairs_lie_function(
    system: PairSystem, barrier: PairBarrier, pairs: int, *, obstacles: ObstacleModel = KNOWN
) -> ca.Function:
    """(Z_agent, Z_obstacle) [nb, M] -> (h, L_f h [1, M], L_g h [nu, M]) for M pairs.

    h_k depends on column k alone, so one reverse sweep of sum_k h_k yields every
    pair's gradient (column k of each result is dh_k / dz). L_f h is of the obstacle
    model ``obstacles``, the known or the constant-velocity one (the bounded model's worst
    case is torch's, :meth:`solvers.protocols.PairBarrier.pair_lie_derivatives`).
    """
    if obstacles.robust:
        raise ValueError("the bounded obstacle model's Lie derivatives are torch's")
    nb = system.body_dim
    za, zo = ca.MX.sym("z_agent", nb, pairs), ca.MX.sym("z_obstacle", nb, pairs)
    h = barrier_expression(barrier, za, zo)
    ga, go = ca.gradient(ca.sum2(h), za), ca.gradient(ca.sum2(h), zo)
    # the linear robots' sparse coefficients keep the structural dependencies exact
    # (solvers.inspect reads them)
    fa, fo = system.agent_drift_casadi(za), obstacles.drift_casadi(system, zo)
    lfh = ca.sum1(ga * fa) + ca.sum1(go * fo)
    lgh = system.input_gradient_casadi(ga, za)
    return ca.Function("barrier_pairs_lie", [za, zo], [h, lfh, lgh])


def pairs_gradient_function(barrier: PairBarrier, body_dim: int, pairs: int) -> ca.Function:
    """(Z_agent, Z_obstacle) [nb, M] -> (h [1, M], dh/dz_agent [nb, M]) for M pairs.

    The linearisation of h along a planned path (:mod:`solvers.predictive_filter`): one
    reverse sweep of sum_k h_k, as in :func:`pairs_lie_function`.
    """
    za, zo = ca.MX.sym("z_agent", body_dim, pairs), ca.MX.sym("z_obstacle", body_dim, pairs)
    h = barrier_expression(barrier, za, zo)
    return ca.Function("barrier_pairs_gradient", [za, zo], [h, ca.gradient(ca.sum2(h), za)])


def _mapped(system: PairSystem, barrier: PairBarrier) -> ca.Function:
    nb, n_obs = system.body_dim, system.num_obstacles
    x = ca.MX.sym("x", system.nx)
    pairs = pairs_lie_function(system, barrier, n_obs)
    h, lfh, lgh = pairs(ca.repmat(x[:nb], 1, n_obs), ca.reshape(x[nb:], nb, n_obs))
    return ca.Function("barrier_lie", [x], [h.T, lfh.T, lgh.T], ["x"], ["h", "Lfh", "Lgh"])


def _full(system: PairSystem, barrier: PairBarrier) -> ca.Function:
    nb = system.body_dim
    x = ca.MX.sym("x", system.nx)
    h = ca.vertcat(
        *[
            barrier_expression(barrier, x[:nb], x[(k + 1) * nb : (k + 2) * nb])
            for k in range(system.num_obstacles)
        ]
    )
    dh = ca.jacobian(h, x)
    return ca.Function(
        "barrier_lie_full",
        [x],
        [h, ca.mtimes(dh, system.f_casadi(x)), ca.mtimes(dh, system.g_casadi(x))],
        ["x"],
        ["h", "Lfh", "Lgh"],
    )


def compiler_available() -> bool:
    """Whether a C compiler (``cc``) is on PATH for CasADi code generation."""
    return shutil.which(os.environ.get("CC", "cc")) is not None


@functools.cache
def _process_folder() -> Path:
    """A temporary folder for the libraries of a process that was given no cache."""
    return Path(tempfile.mkdtemp(prefix="solvers-casadi-"))


def compile_function(fn: ca.Function, cache_dir: Path | None = None) -> ca.Function:
    """Generate C for ``fn``, compile it with -O3 and load it.

    The library is kept in ``cache_dir / "casadi"`` under the hash of its source, so that
    another process finds it (None: a temporary folder of this process alone).
    """
    cache = (cache_dir or _process_folder()) / "casadi"
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{fn.name()}.c"
        gen = ca.CodeGenerator(src.name, {"with_header": False})
        gen.add(fn)
        gen.generate(f"{tmp}/")
        lib = cache / f"{fn.name()}-{hashlib.sha256(src.read_bytes()).hexdigest()[:16]}.so"
        if not lib.exists():
            part = lib.with_suffix(f".{os.getpid()}.tmp")
            cc = os.environ.get("CC", "cc")
            subprocess.run(
                [cc, "-O3", "-march=native", "-fPIC", "-shared", str(src), "-o", str(part), "-lm"],
                check=True,
                capture_output=True,
            )
            part.replace(lib)
    return ca.external(fn.name(), str(lib))


def lie_derivatives(
    system: PairSystem,
    barrier: PairBarrier,
    *,
    method: str = "mapped",
    compiled: bool = False,
    cache_dir: Path | None = None,
) -> ca.Function:
    """Exact Lie derivatives of the barrier: x [nx] -> (h [N], L_f h [N], L_g h [N, nu]).

    Parameters
    ----------
    system
        The full system (agent and obstacles).
    barrier
        The barrier whose weights are embedded.
    method
        ``"mapped"`` (one agent-obstacle function mapped over obstacles) or ``"full"``
        (the Jacobian of all of h in the full state; the reference).
    compiled
        Generate and compile C code (:func:`compile_function`; off: CasADi's virtual
        machine, as fast on these dense products).
    cache_dir
        Where the compiled library is kept (:func:`compile_function`).
    """
    builders = {"mapped": _mapped, "full": _full}
    if method not in builders:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(builders)}")
    fn = builders[method](system, barrier)
    return compile_function(fn, cache_dir) if compiled else fn


def evaluate_batch(fn: ca.Function, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Evaluate a :func:`lie_derivatives` function on B states x [B, nx].

    Returns h [B, N], L_f h [B, N] and L_g h [B, N, nu].
    """
    x = np.asarray(x, dtype=float)
    b = x.shape[0]
    h, lfh, lgh = fn.map(b)(x.T)
    n_obs = h.shape[0]
    nu = lgh.shape[1] // b
    return (
        np.asarray(h).T,
        np.asarray(lfh).T,
        np.asarray(lgh).reshape(n_obs, b, nu).transpose(1, 0, 2),
    )
