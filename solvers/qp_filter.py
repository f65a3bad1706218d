"""The QP safety filter on a learned barrier (AIRL + QP filter, and any other policy).

For each state, with the exact Lie derivatives of :mod:`solvers.symbolic`,

    minimise    |u - u_ref|^2 + rho delta^2
    subject to  L_f h_k(x) + L_g h_k(x) u + alpha h_k(x) >= -delta   (obstacles in range)
                u_min <= u <= u_max,   delta >= 0.

The slack delta keeps every state solvable: where no admissible input meets the CBF
condition the filter still returns the least-violating bounded input (rho is large)
and flags the state infeasible; it never raises. The obstacles in range are the
``max_constraints`` nearest (8 by default); a farther obstacle has a larger
alpha h_k and its row would be slack anyway. Times are split into Lie-derivative evaluation,
QP build and solve.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np
import torch
from qpsolvers import Problem

from cbfirl.barrier import Barrier
from cbfirl.cli import ConfigError, require
from cbfirl.systems import FullSystem
from solvers.qp import available_backends, make_backend
from solvers.symbolic import compile_function, pairs_lie_function


@dataclass(frozen=True)
class FilterConfig:
    """The QP safety filter's settings (the one place their defaults live)."""

    alpha: float = 5.0
    """Class-K gain of alpha(h) = alpha h in 1/s: 5 is where the success the filter costs
    levels off (validation episodes, ``docs/experiments.md``)."""
    qp_backend: str = "qpsolvers:daqp"
    """QP backend: ``osqp``, ``cvxpy`` or ``qpsolvers:<solver>`` (daqp: the fastest in
    BENCHMARKS.md)."""
    slack_weight: float = 1e3
    """rho, the weight of the squared slack; smaller is a softer filter (1e3 as cbfpy's
    barrier rows; at 1e4 OSQP stalls on the states that need a large slack)."""
    max_constraints: int | None = 8
    """Nearest obstacles that get a CBF row (none: all). Within one step only the
    nearest can reach the boundary of the safe set (8 lie within several braking
    distances on racecar-16)."""
    feasibility_tol: float = 1e-6
    """A state is feasible when its input meets every CBF row to within this."""
    compiled: bool = False
    """Compile the Lie derivatives to C; off, as it is no faster than CasADi's virtual
    machine on these products (BENCHMARKS.md)."""

    def __post_init__(self) -> None:
        require(self, positive=("alpha", "slack_weight", "feasibility_tol"))
        if self.max_constraints is not None:
            require(self, positive=("max_constraints",))
        if self.qp_backend not in available_backends():
            raise ConfigError(
                "qp_backend",
                f"{self.qp_backend!r} unknown; installed: {', '.join(available_backends())}",
            )


class SafetyFilter:
    """CBF-QP safety filter on barrier ``barrier`` for the full system ``system``.

    Parameters
    ----------
    system
        The full system.
    barrier
        The (trained) barrier h_w.
    alpha, backend, slack_weight, max_constraints, feasibility_tol, compiled
        As the fields of :class:`FilterConfig` (``backend`` is its ``qp_backend``),
        whose defaults they take.
    """

    def __init__(
        self,
        system: FullSystem,
        barrier: Barrier,
        *,
        alpha: float = FilterConfig.alpha,
        backend: str = FilterConfig.qp_backend,
        slack_weight: float = FilterConfig.slack_weight,
        max_constraints: int | None = FilterConfig.max_constraints,
        feasibility_tol: float = FilterConfig.feasibility_tol,
        compiled: bool = FilterConfig.compiled,
    ) -> None:
        # checks every value (a ConfigError is a ValueError)
        self.config = FilterConfig(
            alpha=alpha,
            qp_backend=backend,
            slack_weight=slack_weight,
            max_constraints=max_constraints,
            feasibility_tol=feasibility_tol,
            compiled=compiled,
        )
        self.system, self.barrier = system, barrier
        self.alpha, self.slack_weight = float(alpha), float(slack_weight)
        self.feasibility_tol = feasibility_tol
        self.m = min(max_constraints or system.num_obstacles, system.num_obstacles)
        self.backend_name = backend
        self.backend = make_backend(backend, num_vars=system.nu + 1, num_constraints=self.m)
        pairs = pairs_lie_function(system, barrier, self.m)
        self._pairs = compile_function(pairs) if compiled else pairs
        self._maps: dict[int, ca.Function] = {}
        nu = system.nu
        # the slack enters scaled, s = sqrt(rho) delta, so that P = 2 I: the same QP, far
        # better conditioned for first-order solvers such as OSQP
        self._P = 2.0 * np.eye(nu + 1)
        self._slack_scale = 1.0 / np.sqrt(self.slack_weight)
        self._lb = np.r_[system.robot.u_max * -1.0, 0.0]
        self._ub = np.r_[system.robot.u_max, np.inf]

    @classmethod
    def from_config(cls, system: FullSystem, barrier: Barrier, config: FilterConfig):
        """The filter of ``config``."""
        options = asdict(config)
        options["backend"] = options.pop("qp_backend")
        return cls(system, barrier, **options)

    def lie_derivatives(self, x: np.ndarray):
        """h, L_f h [B, M] and L_g h [B, M, nu] on the M nearest obstacles of each state."""
        system, m = self.system, self.m
        b, nb = x.shape[0], system.body_dim
        z = x.reshape(b, system.num_bodies, nb)
        pos = system.robot.pos
        d2 = ((z[:, 1:, pos] - z[:, :1, pos]) ** 2).sum(-1)
        near = np.argsort(d2, axis=1)[:, :m] if m < system.num_obstacles else None
        zo = z[:, 1:] if near is None else np.take_along_axis(z[:, 1:], near[..., None], 1)
        za = np.broadcast_to(z[:, :1], zo.shape)
        if b not in self._maps:
            self._maps[b] = self._pairs.map(b)
        h, lfh, lgh = self._maps[b](za.reshape(-1, nb).T, zo.reshape(-1, nb).T)
        h = np.asarray(h).reshape(b, m)
        lfh = np.asarray(lfh).reshape(b, m)
        lgh = np.asarray(lgh).T.reshape(b, m, system.nu)
        return h, lfh, lgh

    def problems(self, u_ref: np.ndarray, h: np.ndarray, lfh: np.ndarray, lgh: np.ndarray):
        """The QPs of a batch in the backends' form (variables [u, sqrt(rho) delta]).

        The CBF rows -L_g h_k u - delta <= L_f h_k + alpha h_k are built for the whole
        batch at once; each problem holds views into them.
        """
        b, m = h.shape
        g = np.concatenate([-lgh, np.full((b, m, 1), -self._slack_scale)], axis=2)
        rhs = lfh + self.alpha * h
        q = np.concatenate([-2.0 * u_ref, np.zeros((b, 1))], axis=1)
        return [
            Problem(P=self._P, q=q[i], G=g[i], h=rhs[i], lb=self._lb, ub=self._ub) for i in range(b)
        ]

    def __call__(self, x, u_ref):
        """Filter inputs ``u_ref`` [B, nu] at full states ``x`` [B, nx].

        Returns
        -------
        u, info
            ``u`` like ``u_ref`` (torch in, torch out); ``info`` holds per state
            ``feasible``, ``slack``, ``h`` (min over obstacles), ``intervention``
            (|u - u_ref|) and ``solved`` (backend success), and the batch's times in
            seconds ``lie_s``, ``build_s``, ``solve_s``.
        """
        as_torch = isinstance(u_ref, torch.Tensor)
        xs = _as_array(x, "x")
        us = _as_array(u_ref, "u_ref")
        system = self.system
        if xs.ndim != 2 or xs.shape[1] != system.nx:
            raise ValueError(f"x must have shape (B, {system.nx}), got {xs.shape}")
        if us.shape != (xs.shape[0], system.nu):
            raise ValueError(f"u_ref must have shape ({xs.shape[0]}, {system.nu}), got {us.shape}")
        t0 = time.perf_counter()
        h, lfh, lgh = self.lie_derivatives(xs)
        t_lie = time.perf_counter() - t0
        b = xs.shape[0]
        t1 = time.perf_counter()
        problems = self.problems(us, h, lfh, lgh)
        t2 = time.perf_counter()
        u = np.empty_like(us)
        solved = np.empty(b, dtype=bool)
        for i, qp in enumerate(problems):
            sol = self.backend.solve(qp, key=i)
            solved[i] = sol.found
            # should the solver fail despite the slack, fall back to the bounded reference
            u_qp = sol.x[:-1] if sol.found else us[i]
            u[i] = np.clip(u_qp, self._lb[:-1], self._ub[:-1])
        # the slack each input needs, whatever the backend's own tolerance on it
        margin = lfh + np.einsum("bmu,bu->bm", lgh, u) + self.alpha * h
        slack = np.maximum(-margin.min(axis=1), 0.0)
        info = {
            "feasible": slack <= self.feasibility_tol,
            "slack": slack,
            "h": h.min(axis=1),
            "intervention": np.linalg.norm(u - us, axis=1),
            "solved": solved,
            "lie_s": t_lie,
            "build_s": t2 - t1,
            "solve_s": time.perf_counter() - t2,
        }
        return (torch.as_tensor(u, dtype=u_ref.dtype) if as_torch else u), info


def _as_array(a, name: str) -> np.ndarray:
    arr = a.detach().double().numpy() if isinstance(a, torch.Tensor) else np.asarray(a, float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr
