r"""A sound verifier of a pair barrier's CBF conditions, by branch and bound over boxes.

For one agent-obstacle pair in relative readout coordinates q = rho_o - rho_a (the
obstacle's readout minus the agent's: position, velocity, then what else the barrier
reads), under an obstacle model that moves the obstacle's position at its velocity and
holds the rest (``constant-velocity``, and ``bounded`` with its robust term), the pair's
dynamics are

    q' = A q + d(r) + G(r) u,

A moving q's position at q's velocity, and d, G the negated rates of the agent's readout
(beyond its position, whose rate is its velocity), functions of some of the agent's state
components r (:class:`AgentRates`; none for the racecar, whose pair is q' = A q - B u).
Under the ``known`` model of a linear robot the obstacle follows its own controller
towards its goal: A = A - B K and d = -B K r, r the agent's state less the obstacle goal's
reference (:class:`LinearRates`).
Over a box D of w = (q, r) the verifier proves or refutes

- **R1** (unsafe excluded): h(q) < 0 wherever |q_pos| <= r_c, the collision radius;
- **R3** (forward invariance), wherever h(q) >= 0:

      m(w) = L_f h + max_{|u_j| <= u_max_j} L_g h u + alpha h - a_max |dh/dv_o|_1
           = grad h . (A q + d(r)) + sum_j u_max_j |(G(r)' grad h)_j| + alpha h
             - a_max |grad_v h|_1 >= 0,

  the last term for the ``bounded`` model only (the obstacle's acceleration up to a_max
  per axis; dh/dv_o = dh/dq_v).

Bounds of h and of its gradient over a box come from interval arithmetic in forward mode
(:mod:`solvers.intervals`), in float64 with every result widened outward, so that
rounding cannot make a false certificate; h's are tightened by its mean-value form about
the box's centre (:func:`value_bounds`), and m's term alpha h is bounded below by
alpha max(h_lo, 0), since R3 asks for m >= 0 only where h >= 0. A box is *certified* when
the bounds prove the condition on all of it (or that it holds vacuously: no collision
state for R1, h < 0 throughout for R3), *refuted* when a point of it, evaluated with the
barrier itself, violates the condition (a counterexample), and split in two otherwise
(along the side where h's bounds spread most, :func:`_split`), until
:attr:`Search.depth`; what is left is *undecided*. The
result lists every box, so that a certificate can be checked by sampling inside it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import BinaryIO, Protocol

import numpy as np
import torch

from solvers.intervals import ROUNDING, Bounds, cat, product, widen

CONDITIONS = ("R1", "R3")
MEANINGS = {"R1": "unsafe excluded, h < 0 where |q_pos| <= r",
            "R3": "forward invariance, m >= 0 where h >= 0"}  # fmt: skip
"""What each condition asks, in a line."""


def network_barrier(layers, scale, radius: float, pos: slice, epsilon: float = 1e-12):
    """The bounds of a tanh network on phi(q) = [q * scale, (|q_pos| - r) / r].

    ``layers``: [(W, b)] of its linear layers, tanh between them (float64 tensors); the
    features are those of :class:`cbfirl.barrier.Barrier` (|q_pos| as sqrt(|q_pos|^2 + eps)).
    q is the first ``len(scale)`` coordinates of a box (the rest are the agent's, r).
    """

    def bounds(w: Bounds) -> Bounds:
        q = w[0 : len(scale)]
        # a sum of squares is >= 0 exactly, so that the argument is >= epsilon
        dist = (q[pos].square().sum() + epsilon).at_least(epsilon).sqrt()
        a = cat([q.scale(scale), (dist - radius).scale(torch.tensor([1 / radius]).double())])
        for i, (w, b) in enumerate(layers):
            a = a.linear(w, b)
            if i + 1 < len(layers):
                a = a.tanh()
        return a

    return bounds


class AgentRates(Protocol):
    """d(r) and G(r) of a pair's q' = A q + d(r) + G(r) u: bounds over boxes, values at points.

    G is [nq, m] where it is constant, else [B, nq, m]; d is None where it is 0.
    """

    dims: int
    """The agent's components r in a box of w = (q, r), after q's."""

    def bounds(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple:
        """(d_lo, d_hi, G_lo, G_hi) over boxes of r [B, dims] (G_lo is G_hi where exact)."""
        ...

    def at(self, r: torch.Tensor) -> tuple:
        """(d, G) at points r [P, dims]."""
        ...


@dataclass(frozen=True)
class ConstantRates:
    """d = 0 and G = -B, in q alone.

    The pair of a linear robot whose obstacle moves as the robot's own drift does without
    input (the racecar: dp' = dv, dv' = -u).
    """

    B: np.ndarray
    dims: int = 0

    def bounds(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple:
        """No d, and G exact."""
        g = -torch.as_tensor(self.B, dtype=torch.float64)
        return None, None, g, g

    def at(self, r: torch.Tensor) -> tuple:
        """No d, and G."""
        return None, -torch.as_tensor(self.B, dtype=r.dtype)


@dataclass(frozen=True)
class LinearRates:
    """d = D r and G = -B: a linear pair whose r enters linearly.

    An obstacle on its own linear controller towards its goal (the ``known`` model,
    :mod:`cbfirl.barrier.pair`).
    """

    D: np.ndarray
    """[nq, dims]."""
    B: np.ndarray

    @property
    def dims(self) -> int:
        """r's components."""
        return self.D.shape[1]

    def bounds(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple:
        """D r over the boxes in centre-radius form, widened; G exact."""
        d = torch.as_tensor(self.D, dtype=torch.float64)
        c, r = (lo + hi) / 2, (hi - lo) / 2
        value, width = c @ d.T, r @ d.abs().T
        width = width + ROUNDING * (c.abs() @ d.abs().T + width)
        g = -torch.as_tensor(self.B, dtype=torch.float64)
        return *widen(value - width, value + width), g, g

    def at(self, r: torch.Tensor) -> tuple:
        """D r and G."""
        return r @ torch.as_tensor(self.D, dtype=r.dtype).T, -torch.as_tensor(self.B, dtype=r.dtype)


@dataclass(frozen=True)
class PairDynamics:
    """q' = A q + d(r) + G(r) u with |u_j| <= u_max_j: a robot's pair in relative coordinates."""

    A: np.ndarray
    """The relative readout's own rate [nq, nq]: its position moves at its velocity."""
    rates: AgentRates
    """d and G: the agent's readout rates beyond its position, negated."""
    u_max: np.ndarray
    pos: slice
    """The position's components of q."""
    vel: slice
    """The velocity's components of q (the obstacle's, for the ``bounded`` model's term)."""
    radius: float
    """The collision radius r."""

    @property
    def nq(self) -> int:
        """The relative readout's components (the barrier's input)."""
        return len(self.A)


def racecar_pair(A: np.ndarray, B: np.ndarray, u_max, radius: float) -> PairDynamics:
    """q' = A q - B u of a double integrator s = (p, v) of ``len(u_max)`` axes."""
    d = len(u_max)
    return PairDynamics(A, ConstantRates(B), np.asarray(u_max), slice(0, d), slice(d, 2 * d),
                        radius)  # fmt: skip


@dataclass(frozen=True)
class Search:
    """The branch and bound's budget."""

    depth: int = 30
    """Splits of a box at most (each halves one side): 2^depth boxes would tile D."""
    max_boxes: int = 400_000
    """Boxes explored at most, per condition."""
    batch: int = 8192
    """Boxes bounded at once."""
    samples: int = 4
    """Random points of each box evaluated exactly, beside its centre, for a counterexample."""
    seed: int = 0
    """The random points' seed."""


def margin_bounds(h: Bounds, q: Bounds, dyn: PairDynamics, alpha: float, a_max: float,
                  h_lo: torch.Tensor) -> torch.Tensor:  # fmt: skip
    """A lower bound of m over the part of each box where h >= 0 [B], term by term.

    m is :func:`margin`'s; each of its terms is bounded from the boxes of w = (q, r), of
    grad h and of d(r), G(r); ``h_lo``: h's lower bound (:func:`value_bounds`), its term
    alpha h at least 0 where R3 asks for m >= 0.
    """
    nq = dyn.nq
    A = torch.as_tensor(dyn.A, dtype=torch.float64)
    u_max = torch.as_tensor(dyn.u_max, dtype=torch.float64)
    glo, ghi = h.glo[:, 0, :nq], h.ghi[:, 0, :nq]  # [B, nq]
    d_lo, d_hi, g_lo, g_hi = dyn.rates.bounds(q.lo[:, nq:], q.hi[:, nq:])
    drift = q[0:nq].linear(A)  # A q over the box
    drift_lo, drift_hi = (drift.lo, drift.hi) if d_lo is None else widen(
        drift.lo + d_lo, drift.hi + d_hi)  # fmt: skip
    lf_terms = product(glo, ghi, drift_lo, drift_hi)[0]  # [B, nq]
    lf_lo = lf_terms.sum(1)
    gc, gr = (glo + ghi) / 2, (ghi - glo) / 2  # L_g h = G' grad h, centre-radius
    if g_lo is g_hi:  # G exact: its products with the gradient's centre and radius
        lg_c, lg_r = _times(gc, g_lo), _times(gr, g_lo.abs())
    else:  # (gc +- gr)(Gc +- Gr) within gc Gc +- (|gc| Gr + gr |Gc| + gr Gr)
        big_c, big_r = (g_lo + g_hi) / 2, (g_hi - g_lo) / 2
        lg_c = _times(gc, big_c)
        lg_r = _times(gc.abs(), big_r) + _times(gr, big_c.abs()) + _times(gr, big_r)
        lg_r = lg_r + ROUNDING * (_times(gc.abs(), big_c.abs()) + lg_r)
    lg_abs_lo = torch.clamp((lg_c.abs() - lg_r), min=0)
    # only where h >= 0 does m matter, and there alpha h >= alpha max(h_lo, 0)
    terms = [lf_lo, (u_max * lg_abs_lo).sum(1), alpha * torch.clamp(h_lo, min=0),
             -a_max * _speed_term(h, dyn)]  # fmt: skip
    # rounding relative to the terms' magnitudes (they may cancel), as in the layers
    scale = lf_terms.abs().sum(1) + sum(t.abs() for t in terms)
    return sum(terms) - ROUNDING * (scale + 1)


def slope_bound(h: Bounds) -> torch.Tensor:
    """max |d_i h| over each box [B, n]: the larger end of each gradient interval."""
    return torch.maximum(h.glo[:, 0].abs(), h.ghi[:, 0].abs())


def _speed_term(h: Bounds, dyn: PairDynamics) -> torch.Tensor:
    """An upper bound of |dh/dv_o|_1 = |grad_v h|_1 over each box (the bounded model's)."""
    return slope_bound(h)[:, dyn.vel].sum(1)


def value_bounds(h: Bounds, at_centre: Bounds, lo: torch.Tensor, hi: torch.Tensor) -> tuple:
    """h's bounds over each box: its intervals', tightened by the mean-value form.

    h(w) = h(c) + grad h(xi) . (w - c) for some xi in the box, so
    |h(w) - h(c)| <= sum_i max |d_i h| rad_i, with the box's centre c and radius rad.
    """
    rad = torch.maximum(hi - (lo + hi) / 2, (lo + hi) / 2 - lo)
    spread = (slope_bound(h) * rad).sum(1)
    spread = spread + ROUNDING * (spread + 1)
    return (torch.maximum(h.lo[:, 0], at_centre.lo[:, 0] - spread),
            torch.minimum(h.hi[:, 0], at_centre.hi[:, 0] + spread))


def _times(g: torch.Tensor, big: torch.Tensor) -> torch.Tensor:
    """g [B, nq] times G [nq, m] or [B, nq, m]: [B, m]."""
    return g @ big if big.dim() == 2 else torch.einsum("bn,bnm->bm", g, big)


def margin(h_fn: Callable, q: torch.Tensor, dyn: PairDynamics, alpha: float, a_max: float, *,
           create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """h and m at points w = (q, r) [P, nq + dims] (autograd): the one formula of m.

    ``q`` must ask for its gradient; with ``create_graph`` both stay differentiable (in q
    and in the barrier's weights: the retraining's R3 loss, the descent's objective).
    """
    nq = dyn.nq
    h = h_fn(q)
    (grad,) = torch.autograd.grad(h.sum(), q, create_graph=create_graph)
    grad = grad[:, :nq]
    d, big = dyn.rates.at(q[:, nq:].detach())
    A = torch.as_tensor(dyn.A, dtype=q.dtype)
    u_max = torch.as_tensor(dyn.u_max, dtype=q.dtype)
    drift = q[:, :nq] @ A.T if d is None else q[:, :nq] @ A.T + d.to(q.dtype)
    lg = _times(grad, big.to(q.dtype))
    m = (grad * drift).sum(1) + (lg.abs() * u_max).sum(1) + alpha * h
    return h, m - a_max * grad[:, dyn.vel].abs().sum(1)


def exact_margin(h_fn: Callable, q: torch.Tensor, dyn: PairDynamics, alpha: float, a_max: float):
    """h and m at points q [P, n], from the barrier itself in float64, without their graph."""
    h, m = margin(h_fn, q.detach().double().requires_grad_(True), dyn, alpha, a_max)
    return h.detach(), m.detach()


def _points(lo, hi, samples: int, gen: torch.Generator, pos: slice) -> torch.Tensor:
    """Each box's centre, its point nearest the collision (|q_pos| least) and random ones."""
    near = (lo + hi) / 2
    near[:, pos] = torch.clamp(torch.zeros_like(lo[:, pos]), lo[:, pos], hi[:, pos])
    rand = lo[None] + (hi - lo)[None] * torch.rand((samples, *lo.shape), generator=gen,
                                                   dtype=lo.dtype)  # fmt: skip
    return torch.cat([((lo + hi) / 2)[None], near[None], rand])  # [S + 2, B, n]


def _classify(condition, bounds_fn, h_fn, lo, hi, dyn, alpha, a_max, search, gen):
    """Per box: 1 certified, -1 refuted (with its counterexample), 0 split; points [B, n].

    And h's smear along each side of q, max |d_i h| (hi_i - lo_i) [B, nq] (:func:`_split`).
    """
    q = Bounds.of_box(lo, hi)
    h = bounds_fn(q)
    centre = (lo + hi) / 2
    at_centre = bounds_fn(Bounds.of_box(centre, centre))
    h_lo, h_hi = value_bounds(h, at_centre, lo, hi)
    pts = _points(lo, hi, search.samples, gen, dyn.pos)
    s, b, n = pts.shape
    h_pt, m_pt = exact_margin(h_fn, pts.reshape(-1, n), dyn, alpha, a_max)
    h_pt, m_pt = h_pt.reshape(s, b), m_pt.reshape(s, b)
    if condition == "R1":
        nearest = torch.clamp(torch.zeros_like(lo[:, dyn.pos]), lo[:, dyn.pos], hi[:, dyn.pos])
        dist_lo = nearest.square().sum(1).sqrt() * (1 - ROUNDING)
        proven = (dist_lo > dyn.radius) | (h_hi < 0)
        in_set = pts[..., dyn.pos].square().sum(-1).sqrt() <= dyn.radius
        bad = in_set & (h_pt >= 0)
    else:
        m_lo = margin_bounds(h, q, dyn, alpha, a_max, h_lo)
        proven = (h_hi < 0) | (m_lo >= 0)
        bad = (h_pt >= 0) & (m_pt < 0)
    found = bad.any(0)
    first = bad.float().argmax(0)
    point = pts[first, torch.arange(b)]
    status = torch.where(proven, 1, torch.where(found, -1, 0))
    return status, point, (slope_bound(h) * (hi - lo))[:, : dyn.nq]


def certify(
    condition: str,
    bounds_fn: Callable[[Bounds], Bounds],
    h_fn: Callable[[torch.Tensor], torch.Tensor],
    dyn: PairDynamics,
    domain: tuple[np.ndarray, np.ndarray],
    *,
    alpha: float,
    a_max: float = 0.0,
    search: Search = Search(),
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Branch and bound of ``condition`` (R1 or R3) over ``domain`` (lo, hi [n]).

    ``bounds_fn``: h's :class:`Bounds` over boxes; ``h_fn``: h at points [P, n] (torch,
    float64), the barrier itself, which every counterexample is evaluated with.
    ``progress(explored, open)`` is called after each batch. Returns the verdict
    (``certified``, ``refuted`` or ``undecided``), the shares of D's volume, the boxes
    explored, the seconds, the counterexamples (one per refuted box) and the boxes
    themselves, ``boxes[kind] = (lo, hi)`` as float64 arrays [K, n].
    """
    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {', '.join(CONDITIONS)}")
    if alpha < 0 or a_max < 0:
        raise ValueError("alpha and a_max must be non-negative (the bound uses h's lower end)")
    t0 = time.perf_counter()
    d_lo, d_hi = (torch.as_tensor(np.asarray(v), dtype=torch.float64) for v in domain)
    width = _split_widths(condition, d_hi - d_lo, dyn)
    gen = torch.Generator().manual_seed(search.seed)
    queue = [(d_lo[None], d_hi[None], torch.zeros(1, dtype=torch.long))]
    certified, refuted, undecided = [], [], []
    explored = 0
    while queue and explored < search.max_boxes:
        lo, hi, depth = (torch.cat(p) for p in zip(*queue, strict=True))
        queue = []
        for start in range(0, len(lo), search.batch):
            if explored >= search.max_boxes:
                undecided += [(lo[start:], hi[start:])]
                break
            part = slice(start, start + search.batch)
            b_lo, b_hi, d = lo[part], hi[part], depth[part]
            explored += len(b_lo)
            status, point, smear = _classify(condition, bounds_fn, h_fn, b_lo, b_hi, dyn,
                                             alpha, a_max, search, gen)  # fmt: skip
            certified.append((b_lo[status == 1], b_hi[status == 1]))
            refuted.append((b_lo[status == -1], b_hi[status == -1], point[status == -1]))
            split = status == 0
            deep = split & (d >= search.depth)
            undecided.append((b_lo[deep], b_hi[deep]))
            go = split & ~deep
            if go.any():
                queue.append(_split(b_lo[go], b_hi[go], d[go], width, smear[go]))
            if progress is not None:
                progress(explored, sum(len(q[0]) for q in queue))
    for lo, hi, _ in queue:  # the budget ran out with these open
        undecided.append((lo, hi))
    result = _result(condition, certified, refuted, undecided, d_lo, d_hi, explored, t0)
    if condition == "R3":
        result["doomed_counterexamples"] = _doomed_count(result, dyn)
    return result


def _doomed_count(result: dict, dyn: PairDynamics) -> int | None:
    """How many of R3's counterexamples collide whatever the input (:func:`doomed`)."""
    width = len(result["domain"][0])
    found = doomed(torch.tensor(result["counterexamples"], dtype=torch.float64).reshape(
        -1, width), dyn)  # fmt: skip
    return None if found is None else int(found.sum())


def doomed(q: torch.Tensor, dyn: PairDynamics, horizon: float = 1.0,
           steps: int = 1000) -> torch.Tensor | None:  # fmt: skip
    """Which pairs q [P, nq] collide whatever the input; None where the test does not apply.

    For a double integrator's pair (dp' = dv, dv' = -u, |u_j| <= u_max_j) the relative
    position at time t is dp + dv t - e(t), and e(t) fills the box |e_j| <= u_max_j t^2 / 2
    whatever the input; a pair whose whole box lies in the collision disc at one of ``steps``
    times up to ``horizon`` seconds collides whatever the input (sufficient, not necessary).
    A barrier valid under the model has h < 0 at such a pair; at a counterexample that is not
    doomed, a barrier with more input authority there could hold.
    """
    d = len(dyn.u_max)
    a = np.zeros((2 * d, 2 * d))
    a[:d, d:] = np.eye(d)
    b = np.vstack([np.zeros((d, d)), np.eye(d)])
    if not (isinstance(dyn.rates, ConstantRates) and dyn.nq == 2 * d and np.array_equal(dyn.A, a)
            and np.array_equal(dyn.rates.B, b)):  # fmt: skip
        return None
    t = torch.linspace(0, horizon, steps + 1, dtype=torch.float64)[None, :, None]
    centre = q[:, None, dyn.pos] + q[:, None, dyn.vel] * t
    half = torch.as_tensor(dyn.u_max, dtype=torch.float64) * t**2 / 2
    return ((centre.abs() + half).square().sum(-1).sqrt() <= dyn.radius).any(1)


def _split_widths(condition: str, width: torch.Tensor, dyn: PairDynamics) -> torch.Tensor:
    """The widths :func:`_split` compares: the domain's, infinite along r for R1.

    h reads q alone, so a split along r cannot decide an R1 box.
    """
    if condition != "R1":
        return width
    return torch.cat([width[: dyn.nq], torch.full_like(width[dyn.nq :], math.inf)])


def _split(lo, hi, depth, width, smear):
    """Each box halved along the side of q where h's bounds spread most, or along r.

    ``smear`` [B, nq]: max |d_i h| (hi_i - lo_i), what a split along side i of q can
    narrow (the maximal-smear rule of interval branch and bound; where h's bounds are flat,
    the widest side relative to ``width``). r, which h does not read, is split where its
    widest side relative to ``width`` is wider than every side of q (never for R1, whose
    ``width`` is infinite along r).
    """
    rel = (hi - lo) / width
    nq = smear.shape[1]
    axis = torch.where(smear.amax(1) > 0, smear.argmax(1), rel.argmax(1))
    if rel.shape[1] > nq:
        wider = rel[:, nq:].amax(1) > rel[:, :nq].amax(1)
        axis = torch.where(wider, nq + rel[:, nq:].argmax(1), axis)
    rows = torch.arange(len(lo))
    mid = (lo[rows, axis] + hi[rows, axis]) / 2
    left_hi, right_lo = hi.clone(), lo.clone()
    left_hi[rows, axis], right_lo[rows, axis] = mid, mid
    return torch.cat([lo, right_lo]), torch.cat([left_hi, hi]), torch.cat([depth, depth]) + 1


def _volume(lo, hi, d_lo, d_hi) -> float:
    return float(((hi - lo) / (d_hi - d_lo)).prod(1).sum()) if len(lo) else 0.0


def _result(condition, certified, refuted, undecided, d_lo, d_hi, explored, t0) -> dict:
    c_lo, c_hi = (torch.cat([p[i] for p in certified]) for i in (0, 1))
    r_lo, r_hi, r_pt = (torch.cat([p[i] for p in refuted]) for i in (0, 1, 2))
    u_lo, u_hi = (torch.cat([p[i] for p in undecided]) for i in (0, 1)) if undecided else (
        c_lo[:0], c_hi[:0])  # fmt: skip
    verdict = "refuted" if len(r_lo) else "undecided" if len(u_lo) else "certified"
    return {
        "condition": condition,
        "verdict": verdict,
        "certified_share": _volume(c_lo, c_hi, d_lo, d_hi),
        "refuted_share": _volume(r_lo, r_hi, d_lo, d_hi),
        "undecided_share": _volume(u_lo, u_hi, d_lo, d_hi),
        "boxes_explored": explored,
        "seconds": time.perf_counter() - t0,
        "domain": [d_lo.tolist(), d_hi.tolist()],
        "counterexamples": r_pt.tolist(),
        "boxes": {
            "certified": (c_lo.numpy(), c_hi.numpy()),
            "refuted": (r_lo.numpy(), r_hi.numpy()),
            "undecided": (u_lo.numpy(), u_hi.numpy()),
        },
    }


def violations(
    result: dict, h_fn, dyn: PairDynamics, *, alpha: float, a_max: float = 0.0,
    points: int = 1_000_000, descent_steps: int = 50, seed: int = 0,
) -> int:  # fmt: skip
    """Points inside the certified boxes that violate the condition: random, then descended.

    ``points`` uniform samples over the certified boxes (by volume), then gradient descent
    on m (R3) or ascent on h over the collision set (R1) from the worst of them, kept in
    their boxes. A sound certificate has none.
    """
    lo, hi = (torch.as_tensor(v, dtype=torch.float64) for v in result["boxes"]["certified"])
    if not len(lo):
        return 0
    gen = torch.Generator().manual_seed(seed)
    vol = (hi - lo).prod(1)
    which = torch.multinomial(vol / vol.sum(), points, replacement=True, generator=gen)
    q = lo[which] + (hi - lo)[which] * torch.rand((points, lo.shape[1]), generator=gen,
                                                  dtype=torch.float64)  # fmt: skip
    count = 0
    for chunk in q.split(200_000):
        count += int(_violated(result["condition"], h_fn, chunk, dyn, alpha, a_max).sum())
    start = q[:20_000]
    box_lo, box_hi = lo[which[:20_000]], hi[which[:20_000]]
    step = 0.05 * (box_hi - box_lo)
    for _ in range(descent_steps):  # signed steps towards a violation, projected
        x = start.clone().requires_grad_(True)
        if result["condition"] == "R3":
            _, m = margin(h_fn, x, dyn, alpha, a_max, create_graph=True)
            objective = m - 10 * torch.clamp(h_fn(x), max=0)
        else:
            objective = -h_fn(x) + 10 * x[:, dyn.pos].norm(dim=1)
        (grad,) = torch.autograd.grad(objective.sum(), x)
        start = torch.clamp(start - step * grad.sign(), box_lo, box_hi).detach()
    count += int(_violated(result["condition"], h_fn, start, dyn, alpha, a_max).sum())
    return count


def _violated(condition, h_fn, q, dyn, alpha, a_max) -> torch.Tensor:
    h, m = exact_margin(h_fn, q, dyn, alpha, a_max)
    if condition == "R3":
        return (h >= 0) & (m < 0)
    return (q[:, dyn.pos].norm(dim=1) <= dyn.radius) & (h >= 0)


def share_text(result: dict) -> str:
    """One line: the verdict, the certified share, the boxes and the time."""
    text = (
        f"{result['condition']} ({MEANINGS[result['condition']]}): {result['verdict']}, "
        f"{result['certified_share']:.2%} of the "
        f"domain certified ({result['refuted_share']:.2%} refuted, "
        f"{result['undecided_share']:.2%} undecided), {result['boxes_explored']:,} boxes in "
        f"{result['seconds']:.1f} s"
    )
    if result.get("doomed_counterexamples") is not None:
        doomed_count = result["doomed_counterexamples"]
        text += f"; {len(result['counterexamples'])} counterexamples, {doomed_count} of them"
        text += " colliding whatever the input"
    return text


def save_boxes(file: BinaryIO, results: dict[str, dict]) -> None:
    """Every condition's boxes into one compressed NumPy file: ``R3.certified.lo``, ..."""
    arrays = {
        f"{condition}.{kind}.{end}": value
        for condition, result in results.items()
        for kind, bounds in result["boxes"].items()
        for end, value in zip(("lo", "hi"), bounds, strict=True)
    }
    np.savez_compressed(file, **arrays)


def summary(result: dict) -> dict:
    """A result without its boxes (JSON-ready)."""
    return {k: v for k, v in result.items() if k != "boxes"}
