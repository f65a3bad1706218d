"""An exact dual active-set solver (Goldfarb and Idnani, 1983) vectorised over a batch.

For the filter's QPs (n = nu + 1 <= 4 variables, diagonal P, a few rows), the cost of a
solver is its per-problem overhead; this one solves the whole batch in NumPy array
operations, one active-set change per iteration for every problem at once.

With y = sqrt(P) x the problem is the projection of y0 = -q / sqrt(P) onto the polytope
{A y <= b} of the rows [G; box] (each scaled to unit norm). From y = y0 and no active
row, each iteration takes the most violated row p and, with N the active rows and
K = N N',

    r = K^-1 N a_p,   z = a_p - N' r   (the part of a_p the active rows leave free),
    t = min(t_full, t_partial),   t_full = (a_p' y - b_p) / z' z,
    t_partial = min over active j with r_j > 0 of lambda_j / r_j,
    y <- y - t z,   lambda_N <- lambda_N - t r,   lambda_p <- lambda_p + t,

adding p on a full step and dropping the blocking row j on a partial one; the duals stay
non-negative, so when no row is violated y is the exact optimum. After a partial step
the same row p is pursued (its dual is already positive) until it is added. A row that the active
ones span (z = 0) with nothing to drop proves the problem infeasible.
"""

from __future__ import annotations

import numpy as np
import torch

from solvers.qp.problem import BatchProblem, BatchSolution, WholeBatch


class GoldfarbIdnaniBackend(WholeBatch):
    """The vectorised dual active-set method of the module docstring (diagonal P only).

    Parameters
    ----------
    num_vars, num_constraints, threads
        The common backend signature (the method needs none of them).
    tol
        A row counts as violated above this distance (rows have unit norm).
    """

    name = "goldfarb-idnani"

    def __init__(
        self, *, num_vars: int = 0, num_constraints: int = 0, threads: int = 1, tol: float = 1e-12
    ) -> None:
        self.tol = tol

    def solve_batch(self, batch: BatchProblem) -> BatchSolution:
        """Solve every problem of the batch; ``active`` holds the active rows."""
        data = (torch.from_numpy(v) for v in (batch.q, batch.G, batch.h))
        y0, a, b, scale = (t.numpy() for t in projection(batch.P, batch.lb, batch.ub, *data))
        y, active, found = project(y0, a, b, self.tol)
        return BatchSolution(x=y / scale, found=found, active=active)


def projection(P: np.ndarray, lb: np.ndarray, ub: np.ndarray, q, G, h):
    """The problems minimise 1/2 x'Px + q'x, Gx <= h, lb <= x <= ub as projections.

    Returns y0 [B, n], the unit rows A [B, m + k, n] and b [B, m + k] of [G; box] in
    y = scale x, and scale = sqrt(diag P) [n], for q, G, h torch tensors (P, lb, ub
    shared NumPy arrays): differentiable in q, G and h. A zero row stays zero: satisfied,
    or (b < 0) a proof of infeasibility.
    """
    p_diag = np.diag(P)
    if np.count_nonzero(P - np.diag(p_diag)) or (p_diag <= 0).any():
        raise ValueError("the goldfarb-idnani backend takes a positive diagonal P only")
    scale = np.sqrt(p_diag)
    eye, upper, lower = np.eye(len(scale)), np.isfinite(ub), np.isfinite(lb)
    box_a = torch.as_tensor(np.concatenate([eye[upper], -eye[lower]]), dtype=q.dtype)
    box_b = np.concatenate([scale[upper] * ub[upper], -scale[lower] * lb[lower]])
    size, s = q.shape[0], torch.as_tensor(scale, dtype=q.dtype)
    a = torch.cat([G / s, box_a.expand(size, -1, -1)], dim=1)
    b = torch.cat([h, torch.as_tensor(box_b, dtype=q.dtype).expand(size, -1)], dim=1)
    norm = torch.linalg.vector_norm(a, dim=2)
    norm = torch.where(norm > 0, norm, torch.ones_like(norm))
    return -q / s, a / norm[..., None], b / norm, s


def active_set_solution(y0, a, b, active):
    """y = y0 - N' (N N')^-1 (N y0 - b_N) on the active rows N of a [B, m, n] (torch).

    The solution of the projection with the active set ``active`` [B, n] (row indices,
    -1 empty) held fixed, as a differentiable function of y0, a and b: where the active
    set is locally constant (strict complementarity) it is the QP's solution, and its
    derivative is the QP's.
    """
    occupied = torch.as_tensor(active >= 0)
    index = torch.as_tensor(np.maximum(active, 0))
    rows = torch.arange(a.shape[0])[:, None]
    n_rows = a[rows, index] * occupied[..., None]
    n_b = b[rows, index] * occupied
    gram = n_rows @ n_rows.transpose(1, 2) + torch.diag_embed((~occupied).to(a.dtype))
    rhs = (n_rows @ y0[..., None])[..., 0] - n_b
    # active rows that are (nearly) parallel, as two obstacles' rows can be, make N N'
    # singular in its precision; the projection onto their plane is not: there, the
    # least-norm multipliers, in float64 (each set solved apart, since a singular solve's
    # graph would carry inf into every gradient)
    singular = torch.linalg.solve_ex(gram.detach(), rhs.detach())[1] > 0
    lam = torch.zeros_like(rhs)
    lam[~singular] = torch.linalg.solve(gram[~singular], rhs[~singular])
    if singular.any():
        g, r = gram[singular].double(), rhs[singular].double()
        lam[singular] = (torch.linalg.pinv(g) @ r[..., None])[..., 0].to(lam.dtype)
    lam = lam * occupied
    return y0 - (n_rows.transpose(1, 2) @ lam[..., None])[..., 0]


def _pursued_row(a, y, b, active, pending, tol):
    """The row each problem pursues, its violation, and whether the problem is solved.

    The pending row of a partial step, else the most violated inactive one; a problem
    with no pending row and no row violated beyond ``tol`` is optimal.
    """
    idx, n = np.arange(len(a)), active.shape[1]
    viol = np.einsum("wmn,wn->wm", a, y) - b
    occupied = active >= 0
    viol[idx[:, None].repeat(n, 1)[occupied], active[occupied]] = -np.inf
    p = np.where(pending >= 0, pending, viol.argmax(1))
    worst = viol[idx, p]
    return p, worst, (pending < 0) & (worst <= tol)


def project(y0, a, b, tol, max_iter: int | None = None):
    """Goldfarb-Idnani iterations (module docstring) for y0 [B, n] and unit rows a, b."""
    size, rows, n = a.shape
    y = y0.copy()
    lam = np.zeros((size, rows))
    active = np.full((size, n), -1)
    done = np.zeros(size, dtype=bool)
    found = np.zeros(size, dtype=bool)
    # after a partial step the same row is pursued until it is added (its dual is positive)
    pending = np.full(size, -1)
    for _ in range(max_iter or 4 * (rows + n)):
        work = np.flatnonzero(~done)
        if not len(work):
            break
        act = active[work]
        p, worst, optimal = _pursued_row(a[work], y[work], b[work], act, pending[work], tol)
        done[work[optimal]] = found[work[optimal]] = True
        keep = ~optimal
        if not keep.any():
            continue
        # the few rows the step needs are read from a itself, not from a second copy of
        # every working problem's rows (the two copies were about a sixth of a solve)
        work, act, p, worst = (v[keep] for v in (work, act, p, worst))
        idx = np.arange(len(work))
        occupied = act >= 0
        n_rows = a[work[:, None], np.maximum(act, 0)] * occupied[..., None]  # [w, n, n]
        ap = a[work, p]
        gram = n_rows @ n_rows.transpose(0, 2, 1) + np.eye(n) * ~occupied[:, None, :]
        r = np.linalg.solve(gram, (n_rows @ ap[..., None]))[..., 0] * occupied
        z = ap - np.einsum("wkn,wk->wn", n_rows, r)
        zz = (z * z).sum(1)
        # a row the active ones span (z = 0), or a full active set, cannot be added
        addable = (zz > 1e-14) & (~occupied).any(1)
        t_full = np.where(addable, worst / np.maximum(zz, 1e-300), np.inf)
        lam_act = np.where(occupied, lam[work[:, None], np.maximum(act, 0)], 0.0)
        ratio = np.where(occupied & (r > 1e-14), lam_act / np.where(r > 1e-14, r, 1.0), np.inf)
        t_partial, blocking = ratio.min(1), ratio.argmin(1)
        t = np.minimum(t_full, t_partial)
        infeasible = np.isinf(t)
        done[work[infeasible]] = True  # found stays False
        ok = ~infeasible
        work, act, p, r, z, t, lam_act = (v[ok] for v in (work, act, p, r, z, t, lam_act))
        t_full, blocking, occupied = t_full[ok], blocking[ok], occupied[ok]
        idx = np.arange(len(work))
        y[work] -= t[:, None] * z
        lam_act = lam_act - t[:, None] * r
        lam[work[:, None].repeat(n, 1)[occupied], act[occupied]] = lam_act[occupied]
        lam[work, p] += t
        full = t_full <= t  # a full step adds p; a partial one drops the blocking row
        slot = np.where(full, (~occupied).argmax(1), blocking)
        dropped = act[idx, slot]
        gone = ~full
        lam[work[gone], dropped[gone]] = 0.0
        act[idx, slot] = np.where(full, p, -1)
        active[work] = act
        pending[work] = np.where(full, -1, p)
    return y, active, found
