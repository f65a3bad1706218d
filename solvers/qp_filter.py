"""The QP safety filter on a learned barrier (AIRL + QP filter, and any other policy).

The rows of the CBF-QP (:mod:`solvers.cbf_qp`) are a pair barrier's, one per obstacle in
range, with the exact Lie derivatives of :mod:`solvers.symbolic` (or torch autograd):

    minimise    |u - u_ref|^2 + rho delta^2
    subject to  L_f h_k(x) + L_g h_k(x) u + alpha h_k(x) >= -delta   (obstacles in range)
                u_min <= u <= u_max,   delta >= 0.

L_f h is of the obstacle model of ``obstacle_model`` (:mod:`solvers.obstacles`): the
obstacles' known drift by default, or only what a sensor gives, their positions and
velocities now (``constant-velocity``), with the robust term -a_max |dh/dv_o| of the worst
acceleration (``bounded``).

The slack delta keeps every state solvable: where no admissible input meets the CBF
condition the filter still returns the least-violating bounded input (rho is large)
and flags the state infeasible; it never raises. The obstacles in range are the
``max_constraints`` nearest (8 by default); a farther obstacle has a larger
alpha h_k and its row would be slack anyway. Times are split into Lie-derivative evaluation,
QP build and solve.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar, Literal

import casadi as ca
import numpy as np
import torch

from solvers.cbf_qp import CBFQP
from solvers.config import ConfigError, require
from solvers.obstacles import (
    ACCELERATION_FLAGS,
    DEFAULT_ACCELERATION,
    ObstacleModel,
    ObstacleModelName,
)
from solvers.protocols import PairBarrier, PairSystem
from solvers.qp import check_backend
from solvers.symbolic import compile_function, pairs_lie_function


@dataclass(frozen=True)
class FilterConfig:
    """The QP safety filter's settings (the one place their defaults live)."""

    alpha: float = 5.0
    """Class-K gain of alpha(h) = alpha h in 1/s: 5 is where the success the filter costs
    levels off (validation episodes, ``docs/experiments.md``)."""
    qp_backend: str = "goldfarb-idnani"
    """QP backend: ``goldfarb-idnani``, ``proxqp-batch``, ``daqp``, ``osqp``, ``cvxpy`` or
    ``qpsolvers:<solver>``; the vectorised dual active-set method is the fastest and
    agrees with DAQP on the study's states (docs/experiments.md)."""
    slack_weight: float = 1e3
    """rho, the weight of the squared slack; smaller is a softer filter (1e3 as cbfpy's
    barrier rows; at 1e4 OSQP stalls on the states that need a large slack)."""
    qp_threads: int = 1
    """Threads of a backend that solves its batch in parallel (``proxqp-batch``); one, as
    every study runs one process per core."""
    max_constraints: int | None = 8
    """Nearest obstacles that get a CBF row (none: all). Within one step only the
    nearest can reach the boundary of the safe set (8 lie within several braking
    distances on racecar-16)."""
    feasibility_tol: float = 1e-6
    """A state is feasible when its input meets every CBF row to within this."""
    lie_derivatives: Literal["casadi", "torch"] = "torch"
    """How L_f h and L_g h are computed, both exact: ``torch`` (autograd of the network,
    the faster) or ``casadi`` (the barrier embedded in CasADi, one evaluation over all
    the batch's agent-obstacle pairs; they agree to rounding)."""
    compiled: bool = False
    """Compile CasADi's Lie derivatives to C; off, as it is no faster than CasADi's
    virtual machine on these products (BENCHMARKS.md)."""
    obstacle_model: ObstacleModelName = "known"
    """What L_f h assumes of the obstacles (:mod:`solvers.obstacles`): ``known`` (their
    drift to their goals, the oracle every result before it used), ``constant-velocity``
    or ``bounded`` (the worst acceleration up to ``obstacle_acceleration``)."""
    obstacle_acceleration: float = DEFAULT_ACCELERATION
    """a_max of the ``bounded`` model, map units per s^2 (the agent's own input bound)."""
    FLAG_NEEDS: ClassVar[dict] = ACCELERATION_FLAGS
    """The flag of the bound is refused with a model that does not read it."""

    def __post_init__(self) -> None:
        require(self, positive=("alpha", "slack_weight", "feasibility_tol", "qp_threads"))
        ObstacleModel(self.obstacle_model, self.obstacle_acceleration)  # checks both
        if self.obstacle_model == "bounded" and self.lie_derivatives == "casadi":
            raise ConfigError(
                "lie_derivatives", "must be torch for the bounded obstacle model (its worst case"
                " takes the barrier's gradient in the obstacle's velocity)"
            )  # fmt: skip
        if self.max_constraints is not None:
            require(self, positive=("max_constraints",))
        if (problem := check_backend(self.qp_backend)) is not None:
            raise ConfigError("qp_backend", problem)


class SafetyFilter:
    """CBF-QP safety filter on barrier ``barrier`` for the full system ``system``.

    Parameters
    ----------
    system
        The full system.
    barrier
        The (trained) barrier h_w.
    alpha, backend, slack_weight, qp_threads, max_constraints, feasibility_tol, lie_derivatives,
    compiled, obstacle_model, obstacle_acceleration
        As the fields of :class:`FilterConfig` (``backend`` is its ``qp_backend``),
        whose defaults they take.
    cache_dir
        Where ``compiled`` functions are kept (:func:`solvers.symbolic.compile_function`).

    The filter uses the barrier's weights as they are when it is built (torch Lie
    derivatives) or first filters a batch of a size (CasADi); :meth:`differentiable`
    uses the live barrier, so that its parameters receive gradients.
    """

    def __init__(
        self,
        system: PairSystem,
        barrier: PairBarrier,
        *,
        alpha: float = FilterConfig.alpha,
        backend: str = FilterConfig.qp_backend,
        slack_weight: float = FilterConfig.slack_weight,
        qp_threads: int = FilterConfig.qp_threads,
        max_constraints: int | None = FilterConfig.max_constraints,
        feasibility_tol: float = FilterConfig.feasibility_tol,
        lie_derivatives: str = FilterConfig.lie_derivatives,
        compiled: bool = FilterConfig.compiled,
        obstacle_model: str = FilterConfig.obstacle_model,
        obstacle_acceleration: float = FilterConfig.obstacle_acceleration,
        cache_dir: Path | None = None,
    ) -> None:
        # checks every value (a ConfigError is a ValueError)
        self.config = FilterConfig(
            alpha=alpha,
            qp_backend=backend,
            slack_weight=slack_weight,
            qp_threads=qp_threads,
            max_constraints=max_constraints,
            feasibility_tol=feasibility_tol,
            lie_derivatives=lie_derivatives,
            compiled=compiled,
            obstacle_model=obstacle_model,
            obstacle_acceleration=obstacle_acceleration,
        )
        self.obstacles = ObstacleModel(obstacle_model, obstacle_acceleration)
        self.system, self.barrier, self.cache_dir = system, barrier, cache_dir
        # the Lie derivatives see the weights as they are now, in double precision (as the
        # CasADi embedding does); a copy, so that no parameter is created anew
        self._barrier64 = copy.deepcopy(barrier).double().eval()
        self.m = min(max_constraints or system.num_obstacles, system.num_obstacles)
        self.qp = CBFQP(
            u_max=system.robot.u_max, num_rows=self.m, alpha=alpha, slack_weight=slack_weight,
            feasibility_tol=feasibility_tol, backend=backend, threads=qp_threads,
        )  # fmt: skip
        self.backend_name = backend
        self._lie_functions: dict[int, ca.Function] = {}

    @property
    def alpha(self) -> float:
        """The class-K gain of the CBF rows (its CBF-QP's)."""
        return self.qp.alpha

    @property
    def slack_weight(self) -> float:
        """rho, the slack's weight (its CBF-QP's)."""
        return self.qp.slack_weight

    @classmethod
    def from_config(
        cls,
        system: PairSystem,
        barrier: PairBarrier,
        config: FilterConfig,
        *,
        cache_dir: Path | None = None,
    ) -> SafetyFilter:
        """The filter of ``config`` (:class:`solvers.filters.Filter`)."""
        options = asdict(config)
        options["backend"] = options.pop("qp_backend")
        return cls(system, barrier, **options, cache_dir=cache_dir)

    def nearest(self, x: np.ndarray) -> np.ndarray:
        """Indices [B, M] of each state's M nearest obstacles (all, in order, when M = N)."""
        system, b = self.system, x.shape[0]
        if self.m == system.num_obstacles:
            return np.broadcast_to(np.arange(self.m), (b, self.m))
        z = x.reshape(b, system.num_bodies, system.body_dim)
        pos = system.robot.pos
        d2 = ((z[:, 1:, pos] - z[:, :1, pos]) ** 2).sum(-1)
        return np.argsort(d2, axis=1)[:, : self.m]

    def nearest_pairs(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Agent and obstacle bodies [B, M, body_dim] of each state's M nearest obstacles."""
        z = x.reshape(x.shape[0], self.system.num_bodies, self.system.body_dim)
        zo = np.take_along_axis(z[:, 1:], self.nearest(x)[..., None], 1)
        return np.broadcast_to(z[:, :1], zo.shape), zo

    def lie_derivatives(self, x: np.ndarray):
        """h, L_f h [B, M] and L_g h [B, M, nu] on the M nearest obstacles of each state."""
        za, zo = self.nearest_pairs(x)
        b, m, nb = zo.shape
        if self.config.lie_derivatives == "torch":
            h, lfh, lgh = self._barrier64.pair_lie_derivatives(
                torch.tensor(za.reshape(-1, nb)),
                torch.tensor(zo.reshape(-1, nb)),
                obstacles=self.obstacles,
            )
            nu = self.system.nu
            return h.numpy().reshape(b, m), lfh.numpy().reshape(b, m), lgh.numpy().reshape(b, m, nu)
        pairs = b * m
        if pairs not in self._lie_functions:
            # one function over all pairs of the batch: each layer is one matrix product
            fn = pairs_lie_function(self.system, self.barrier, pairs, obstacles=self.obstacles)
            self._lie_functions[pairs] = (
                compile_function(fn, self.cache_dir) if self.config.compiled else fn
            )
        h, lfh, lgh = self._lie_functions[pairs](za.reshape(-1, nb).T, zo.reshape(-1, nb).T)
        h = np.asarray(h).reshape(b, m)
        lfh = np.asarray(lfh).reshape(b, m)
        lgh = np.asarray(lgh).T.reshape(b, m, self.system.nu)
        return h, lfh, lgh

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
        xs, us = filter_inputs(self.system, x, u_ref)
        t0 = time.perf_counter()
        h, lfh, lgh = self.lie_derivatives(xs)
        t_lie = time.perf_counter() - t0
        u, info = self.qp.solve(us, h, lfh, lgh)
        return filter_output(u, u_ref), {**info, "lie_s": t_lie}

    def differentiable(self, x: torch.Tensor, u_ref: torch.Tensor) -> torch.Tensor:
        """The filtered input [B, nu] as a torch function of u_ref, x and the barrier.

        The rows are the torch Lie derivatives of the live barrier
        (:meth:`solvers.protocols.PairBarrier.pair_lie_derivatives`, with their graph),
        and the QP's solution is a torch function of them and u_ref
        (:meth:`solvers.cbf_qp.CBFQP.differentiable`), exact wherever the active set is
        locally constant. This is what lets a policy be trained with the filter in the loop.
        """
        system, nb = self.system, self.system.body_dim
        dtype = next(self.barrier.parameters()).dtype
        x, u_ref = x.to(dtype), u_ref.to(dtype)
        # the pairs of the nearest obstacles, gathered from x so that the gradient reaches it
        near = np.array(self.nearest(x.detach().numpy()))  # writable: as_tensor warns on a view
        bodies = system.bodies(x)
        zo_t = torch.gather(bodies[:, 1:], 1, torch.as_tensor(near)[..., None].expand(-1, -1, nb))
        za_t = bodies[:, :1].expand_as(zo_t)
        b, m = near.shape
        h, lfh, lgh = self.barrier.pair_lie_derivatives(
            za_t.reshape(-1, nb), zo_t.reshape(-1, nb), create_graph=True,
            obstacles=self.obstacles,
        )  # fmt: skip
        h, lfh, lgh = h.reshape(b, m), lfh.reshape(b, m), lgh.reshape(b, m, -1)
        return self.qp.differentiable(u_ref, h, lfh, lgh)

def filter_inputs(system: PairSystem, x, u_ref) -> tuple[np.ndarray, np.ndarray]:
    """A filter's states [B, nx] and reference inputs [B, nu] as float64 arrays, checked."""
    xs, us = _as_array(x, "x"), _as_array(u_ref, "u_ref")
    if xs.ndim != 2 or xs.shape[1] != system.nx:
        raise ValueError(f"x must have shape (B, {system.nx}), got {xs.shape}")
    if us.shape != (xs.shape[0], system.nu):
        raise ValueError(f"u_ref must have shape ({xs.shape[0]}, {system.nu}), got {us.shape}")
    return xs, us


def filter_output(u: np.ndarray, u_ref):
    """A filter's inputs ``u`` in the type of ``u_ref``: torch in, torch out, never integer.

    A float tensor comes back in its precision, any other tensor (an integer or bool
    ``u_ref``) in torch's default float, since rounding a filtered input would undo it.
    """
    if not isinstance(u_ref, torch.Tensor):
        return u
    dtype = u_ref.dtype if u_ref.is_floating_point() else torch.get_default_dtype()
    return torch.as_tensor(u, dtype=dtype)


def _as_array(a, name: str) -> np.ndarray:
    arr = a.detach().double().numpy() if isinstance(a, torch.Tensor) else np.asarray(a, float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr
