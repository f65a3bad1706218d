r"""The CBF-QP over rows: the input nearest u_ref that keeps every given row's CBF condition.

For each state b of a batch, with K rows of a barrier's value and Lie derivatives,

    minimise    |u - u_ref|^2 + rho delta^2
    subject to  L_f h_k + L_g h_k u + alpha h_k >= -delta     (k = 1..K)
                -u_max <= u <= u_max,   delta >= 0.

The slack delta keeps every state solvable; where no admissible input meets a row, the
least-violating bounded input is taken and the state reported infeasible. Where the rows
come from is the caller's: the QP filter's are a pair barrier's on the nearest obstacles
(:mod:`solvers.qp_filter`), a researcher's may be any set of barriers. The slack enters
scaled, y = [u, sqrt(rho) delta], so that P = 2 I: the same QP, far better conditioned
for first-order solvers such as OSQP.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from solvers.qp import BatchProblem, make_backend
from solvers.qp.goldfarb_idnani import active_set_solution, project, projection


class CBFQP:
    """The CBF-QP of the module docstring for ``num_rows`` rows and inputs within ``u_max``.

    ``backend`` names the QP backend (:mod:`solvers.qp`), ``threads`` its threads;
    ``feasibility_tol`` is the slack below which a state counts as feasible.
    """

    def __init__(
        self, *, u_max: np.ndarray, num_rows: int, alpha: float, slack_weight: float,
        feasibility_tol: float, backend: str, threads: int = 1,
    ) -> None:  # fmt: skip
        nu = len(u_max)
        self.alpha, self.slack_weight = float(alpha), float(slack_weight)
        self.feasibility_tol = feasibility_tol
        self.backend = make_backend(backend, num_vars=nu + 1, num_constraints=num_rows,
                                    threads=threads)  # fmt: skip
        self._P = 2.0 * np.eye(nu + 1)
        self._slack_scale = 1.0 / np.sqrt(self.slack_weight)
        self._lb = np.r_[-np.asarray(u_max, float), 0.0]
        self._ub = np.r_[np.asarray(u_max, float), np.inf]

    def qp_data(self, u_ref, h, lfh, lgh):
        """q [B, n], G [B, K, n] and h [B, K] of the batch's QPs (torch, differentiable).

        The variables are [u, sqrt(rho) delta] and the CBF rows
        -L_g h_k u - delta <= L_f h_k + alpha h_k.
        """
        b, m = h.shape
        slack = torch.full((b, m, 1), -self._slack_scale, dtype=h.dtype)
        q = torch.cat([-2.0 * u_ref, torch.zeros(b, 1, dtype=h.dtype)], dim=1)
        return q, torch.cat([-lgh, slack], dim=2), lfh + self.alpha * h

    def problems(self, u_ref: np.ndarray, h, lfh, lgh) -> BatchProblem:
        """The batch's QPs in the backends' form (:meth:`qp_data`)."""
        data = self.qp_data(*(torch.from_numpy(v) for v in (u_ref, h, lfh, lgh)))
        q, g, rhs = (v.numpy() for v in data)
        return BatchProblem(P=self._P, q=q, G=g, h=rhs, lb=self._lb, ub=self._ub)

    def solve(self, u_ref: np.ndarray, h, lfh, lgh) -> tuple[np.ndarray, dict]:
        """The filtered inputs [B, nu] of rows h, L_f h [B, K], L_g h [B, K, nu], and their info.

        ``info`` per state: ``feasible``, ``slack`` (what the input still needs, whatever
        the backend's own tolerance), ``h`` (the least row), ``intervention``, ``solved``;
        and the seconds ``build_s``, ``solve_s``.
        """
        t1 = time.perf_counter()
        batch = self.problems(u_ref, h, lfh, lgh)
        t2 = time.perf_counter()
        sol = self.backend.solve_batch(batch)
        solved = sol.found
        # should the solver fail despite the slack, fall back to the bounded reference
        u = np.clip(np.where(solved[:, None], sol.x[:, :-1], u_ref), self._lb[:-1], self._ub[:-1])
        margin = lfh + np.einsum("bmu,bu->bm", lgh, u) + self.alpha * h
        slack = np.maximum(-margin.min(axis=1), 0.0)
        return u, {
            "feasible": slack <= self.feasibility_tol, "slack": slack, "h": h.min(axis=1),
            "intervention": np.linalg.norm(u - u_ref, axis=1), "solved": solved,
            "build_s": t2 - t1, "solve_s": time.perf_counter() - t2,
        }  # fmt: skip

    def differentiable(self, u_ref: torch.Tensor, h, lfh, lgh) -> torch.Tensor:
        """The filtered inputs [B, nu] as a torch function of u_ref and the rows.

        The QP is solved without gradients by the vectorised dual active-set method, whose
        active rows N fix the solution locally; it is then recomputed as

            y = y0 - N' (N N')^-1 (N y0 - b_N),    y = sqrt(2) [u, sqrt(rho) delta],

        (:func:`solvers.qp.goldfarb_idnani.active_set_solution`), so that autograd gives
        the exact derivative wherever the active set is locally constant.
        """
        y0, rows, rhs, scale = projection(
            self._P, self._lb, self._ub, *self.qp_data(u_ref, h, lfh, lgh)
        )
        _, active, found = project(
            y0.detach().numpy(), rows.detach().numpy(), rhs.detach().numpy(), 1e-12
        )
        if not found.all():
            raise RuntimeError("the dual active-set method failed on a filter QP")
        y = active_set_solution(y0, rows, rhs, active)
        return (y / scale)[:, : u_ref.shape[1]]
