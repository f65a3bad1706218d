r"""A barrier's certificate, and counterexample-guided training.

:func:`certificate` proves or refutes R1 (h < 0 on the collision set) and R3 (the best
admissible margin m >= 0 where h >= 0) of a barrier's pair (:mod:`cbfirl.barrier.pair`:
w = (q, r), the relative readout and the agent's state components its rates vary with)
over the box of the demonstrations' pairs, with :mod:`solvers.certify`.

:func:`certified_training` is counterexample-guided retraining (CEGIS): train the barrier
as :func:`cbfirl.barrier.training.train_barrier` does, verify it, add every counterexample
and the centres of the boxes left undecided to two sets of pairs w, and train on
with L_barrier plus

    w [ mean_{Q1} max(h(q) + gamma, 0) + mean_{Q3} max(gamma - m(q), 0) 1{h(q) >= -gamma} ],

R1's hinge on the collision states found (Q1, with R3's counterexamples that collide
whatever the input: a valid barrier is negative there, :func:`solvers.certify.doomed`)
and R3's on the margin where h is not clearly negative (Q3, the rest); verify again, until
both conditions are certified or the rounds run out. Each round's certificate, held-out
rates, safe-set size (the share of held-out safe states with
h >= 0: a barrier negative everywhere is trivially valid) and time is one row.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass

import torch

from cbfirl.barrier.models import Barrier
from cbfirl.barrier.pair import (
    is_racecar_like,
    pair_domain,
    pair_dynamics,
    pair_functions,
    pair_value,
)
from cbfirl.barrier.training import barrier_loss, satisfaction
from cbfirl.data import Dataset
from solvers.certify import CONDITIONS, PairDynamics, Search, certify, doomed, margin
from solvers.certify_reference import braking_barrier, fit
from solvers.config import ConfigError, UsageError, require
from solvers.qp_filter import FilterConfig


@dataclass(frozen=True)
class CertifyConfig:
    """The certificate's domain and search, and the retraining's rounds."""

    alpha: float = FilterConfig.alpha
    """The class-K gain of R3 (the QP filter's)."""
    obstacle_acceleration: float = 0.0
    """a_max of the bounded obstacle model (0: constant velocity)."""
    known: bool = False
    """The ``known`` obstacle model instead (each obstacle on its own controller towards its
    goal, the goal in the domain; linear robots, :func:`cbfirl.barrier.pair.known_pair`)."""
    margin: float = 0.1
    """The domain: the demonstrations' relative-state box widened by this share per side."""
    depth: int = 40
    """Splits of a box at most."""
    boxes: int = 200_000
    """Boxes explored per condition at most."""
    rounds: int = 5
    """Rounds of verification and retraining at most."""
    steps: int = 1000
    """Training steps of each round."""
    weight: float = 1.0
    """w, the weight of the counterexamples' losses."""
    points: int = 4096
    """Relative states added per condition and round at most (counterexamples first)."""

    def __post_init__(self) -> None:
        require(self, positive=("alpha", "depth", "boxes", "rounds", "steps", "points"),
                nonnegative=("obstacle_acceleration", "margin", "weight"))  # fmt: skip
        if self.known and self.obstacle_acceleration > 0:
            raise ConfigError("known", "the known model has no acceleration bound; give one or "
                              "the other")  # fmt: skip


def certificate(system, data: Dataset, barrier: Barrier, config: CertifyConfig, progress=None,
                dyn: PairDynamics | None = None):  # fmt: skip
    """R1's and R3's results (:func:`solvers.certify.certify`) on the data's domain.

    ``dyn``: the pair's dynamics when the caller has them (:func:`pair_dynamics` of the
    data and config).
    """
    barrier = copy.deepcopy(barrier).double().eval()  # float64, the training copy untouched
    if dyn is None:
        dyn = pair_dynamics(system, barrier, data, config.margin, known=config.known)
    domain = pair_domain(system, data, config.margin, dyn)
    bounds, h = pair_functions(system, barrier)
    search = Search(depth=config.depth, max_boxes=config.boxes)
    return {
        c: certify(c, bounds, h, dyn, domain, alpha=config.alpha,
                   a_max=config.obstacle_acceleration, search=search,
                   progress=None if progress is None else progress(c))  # fmt: skip
        for c in CONDITIONS
    }


@dataclass(frozen=True)
class ReferenceConfig:
    """The reference barrier: the learned barrier's network fitted to a valid CBF.

    The braking-distance barrier of a double integrator's pair with its separating speed
    capped (:func:`solvers.certify_reference.braking_barrier`); the defaults make it safe at
    rest from twice the collision radius of the racecars (r + delta = 0.15) with R1's margin
    0.25 at every relative velocity.
    """

    c: float = 0.6
    """The root's offset c: larger is more conservative at speed, with more slack in R3."""
    floor: float = 0.01
    """The least argument of the root (its slope at most 1 / (2 sqrt(floor)))."""
    delta: float = 0.08
    """The distance beyond the collision radius from which the pair at rest is safe."""
    cap: float = 0.15
    """The most a separating speed adds to h (R1: phi(r) + cap < 0)."""
    steps: int = 5000
    """Adam steps of the least-squares fit on the pair's domain."""

    def __post_init__(self) -> None:
        require(self, positive=("c", "floor", "cap", "steps"), nonnegative=("delta",))


def reference_barrier(system, data: Dataset, barrier: Barrier, config: ReferenceConfig, *,
                      margin: float, seed: int = 0) -> tuple[Barrier, float]:  # fmt: skip
    """A copy of ``barrier`` whose network is fitted to the braking barrier; the fit's loss.

    Least squares on uniform draws of the pair's domain (the demonstrations' box widened by
    ``margin``, the certificate's); only for a planar double integrator's pair (the
    racecars'), the braking barrier's robot.
    """
    robot = system.robot
    if not (is_racecar_like(robot) and robot.dim == 2):
        raise UsageError("the reference barrier is a planar double integrator's braking "
                         "barrier; this robot's pair is not one")
    brake = float(robot.u_max.max())
    _, target = braking_barrier(barrier.collision_radius, brake=brake, c=config.c,
                                floor=config.floor, delta=config.delta, cap=config.cap)  # fmt: skip
    fitted = copy.deepcopy(barrier).double()
    torch.manual_seed(seed)
    for layer in fitted.net:
        if isinstance(layer, torch.nn.Linear):
            layer.reset_parameters()
    loss = fit(pair_value(fitted), fitted.net.parameters(), target,
               pair_domain(system, data, margin), steps=config.steps,
               generator=torch.Generator().manual_seed(seed))  # fmt: skip
    return fitted.float().eval(), loss


def _new_points(result: dict, limit: int, gen: torch.Generator) -> torch.Tensor:
    """A round's relative states: its counterexamples, then undecided boxes' centres."""
    found = torch.tensor(result["counterexamples"], dtype=torch.float64)
    lo, hi = (torch.as_tensor(v) for v in result["boxes"]["undecided"])
    centres = (lo + hi) / 2
    if len(centres) > limit:
        centres = centres[torch.randperm(len(centres), generator=gen)[:limit]]
    return torch.cat([found.reshape(-1, lo.shape[1]), centres])[:limit]


def _doomed(w: torch.Tensor, dyn: PairDynamics) -> torch.Tensor:
    """Which pairs w collide whatever the input (:func:`solvers.certify.doomed`).

    None of them where that test does not apply.
    """
    found = doomed(w[:, : dyn.nq].double(), dyn)
    return torch.zeros(len(w), dtype=torch.bool) if found is None else found


def margin_at(system, barrier: Barrier, q: torch.Tensor, dyn: PairDynamics, config):
    """h and m at q with their graph to the barrier's weights (for the R3 loss)."""
    q = q.to(next(barrier.parameters()).dtype).requires_grad_(True)
    return margin(pair_value(barrier), q, dyn, config.alpha,
                  config.obstacle_acceleration, create_graph=True)  # fmt: skip


def certified_training(
    system, data: Dataset, barrier: Barrier, config: CertifyConfig, *, margin: float,
    batch_size: int, seed: int = 0, progress=None,
) -> tuple[Barrier, list[dict]]:  # fmt: skip
    """Rounds of verification and retraining on the counterexamples; the barrier and rows.

    ``barrier``: trained as usual (its safe and dangerous sets are the data's); ``margin``
    and ``batch_size``: its :class:`cbfirl.barrier.BarrierConfig`'s.
    """
    gen = torch.Generator().manual_seed(seed)
    dyn = pair_dynamics(system, barrier, data, config.margin, known=config.known)
    width = dyn.nq + dyn.rates.dims  # w = (q, r)
    collision, invariance = (torch.zeros(0, width) for _ in range(2))
    rows: list[dict] = []
    opt = torch.optim.Adam(barrier.parameters(), lr=1e-3)
    for k in range(config.rounds + 1):
        t0 = time.perf_counter()
        results = certificate(system, data, barrier, config, progress, dyn)
        rows.append(round_row(k, barrier, data, results, time.perf_counter() - t0))
        if all(r["verdict"] == "certified" for r in results.values()) or k == config.rounds:
            break
        found = _new_points(results["R3"], config.points, gen)
        # a pair that collides whatever the input needs h < 0 there, not a larger margin
        lost = _doomed(found, dyn)
        collision = torch.cat([collision, _new_points(results["R1"], config.points, gen).float(),
                               found[lost].float()])  # fmt: skip
        invariance = torch.cat([invariance, found[~lost].float()])
        t0 = time.perf_counter()
        for _ in range(config.steps):
            i = torch.randint(len(data.safe), (batch_size,), generator=gen)
            j = torch.randint(len(data.dangerous), (batch_size,), generator=gen)
            loss = barrier_loss(barrier, data.safe[i], data.dangerous[j], margin)
            if len(collision):  # R1's hinge on the collision states found
                q1 = collision[torch.randint(len(collision), (batch_size,), generator=gen)]
                h1 = pair_value(barrier)(q1)
                loss = loss + config.weight * torch.relu(h1 + margin).mean()
            if len(invariance):  # R3's on the margin, where h is not clearly negative
                q3 = invariance[torch.randint(len(invariance), (batch_size,), generator=gen)]
                h3, m3 = margin_at(system, barrier, q3, dyn, config)
                loss = loss + config.weight * (torch.relu(margin - m3) * (h3 >= -margin)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        rows[-1]["train_seconds"] = time.perf_counter() - t0
    return barrier.eval(), rows


def round_row(k: int, barrier: Barrier, data: Dataset, results: dict, seconds: float) -> dict:
    """Round ``k``'s row: its held-out rates, safe-set share, verdicts, shares and time."""
    with torch.no_grad():
        rates = satisfaction(barrier, data.safe_heldout, data.dangerous_heldout)
        safe_set = float((barrier.h(data.safe_heldout) >= 0).float().mean())
    row = {"round": k, **rates, "safe_set_share": safe_set, "verify_seconds": seconds}
    for c, r in results.items():
        row |= {f"{c}_verdict": r["verdict"], f"{c}_certified_share": r["certified_share"],
                f"{c}_refuted_share": r["refuted_share"],
                f"{c}_counterexamples": len(r["counterexamples"]),
                f"{c}_doomed": r.get("doomed_counterexamples")}  # fmt: skip
    return row
