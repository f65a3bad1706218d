"""The learned control barrier function h_w and its barrier loss (the paper's eq. 3).

One network is shared by all obstacles and sees one agent-obstacle pair at a time, in
relative coordinates of the bodies' readouts (obstacle minus agent; the state itself for
the linear robots, position and velocity in the workspace for the unicycle), scaled to
the robot:

    phi_k = [dp_k / r, dv_k / v_ref, da_k / u_max, (|dp_k| - r) / r]

where r is the collision radius, v_ref = sqrt(2 u_max r) (a speed that takes about r
to brake from) and da are the remaining readout components (the drone's tilt terms). The
velocities must be there: for acceleration-controlled robots h(p) alone has L_g h = 0.
Then h_k(x) = MLP(phi_k) per obstacle, and h(x) = min_k h_k(x).

Deliberate differences from the paper's network (kernel-1 conv 64-128-64-1, ReLU, on
positions only): tanh activations, so that h is smooth and its Lie derivatives, which
the QP filter uses, are continuous; two hidden layers of 32, which keeps the exact Lie
derivatives inside the filter's time budget and still separates the held-out sets
(``docs/experiments.md``).

Barrier loss over the safe set S_s and the potentially dangerous set S_pd, with margin
gamma on both sides (the paper's eq. 3 plus margins):

    L_barrier = mean_{S_s} max(gamma - h(s), 0) + mean_{S_pd} max(h(s) + gamma, 0)

The authors' barrier (:class:`PositionBarrier`) can be trained as they trained it
(``BarrierConfig(loss="authors", ...)``, :func:`authors_barrier_loss`): per obstacle, each
dangerous state pushing down only the h_j of the obstacle it was made from and every other
observed pair held at h_k >= 0. On h_min instead, an obstacle masked to 0 beyond R_obs
leaves the hinge no gradient unless the contact pair is already negative.

    python -m cbfirl.barrier --env racecar-8 --out barrier.pt [--steps 3000 ...]
"""

from __future__ import annotations

import copy
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import casadi as ca
import torch
from torch import nn

from cbfirl.cli import (
    Parser,
    add_config_arguments,
    check_choice,
    config_from_args,
    guarded,
    progress_bar,
    writable_cache,
    writable_folder,
)
from cbfirl.data import DataConfig, Dataset, contact_states, load_or_generate
from cbfirl.envs import ENV_NAMES, SETTINGS, get_setting, make_env
from cbfirl.io import CheckpointError, load_checkpoint, save_checkpoint
from cbfirl.nets import load_weights
from cbfirl.systems import FullSystem
from solvers.config import ConfigError, UsageError, require
from solvers.obstacles import KNOWN, ObstacleModel


def settings_radius(system: FullSystem) -> float:
    """The collision radius of the settings of ``system``'s robot, where they share one.

    Raises a one-line ``ValueError`` where they have none or several: then a barrier
    must be given its radius.
    """
    robot = system.robot
    radii = {s.collision_radius for s in SETTINGS.values() if s.robot == robot.name}
    if len(radii) != 1:
        raise ValueError(
            f"the settings of robot {robot.name!r} have "
            f"{'no' if not radii else 'several'} collision radii "
            f"{sorted(radii) if radii else ''}; give collision_radius".replace("  ", " ")
        )
    return radii.pop()


def _differentiable(t: torch.Tensor) -> torch.Tensor:
    """``t`` itself where it is in a graph, else a leaf of its values that asks for a gradient."""
    return t if t.requires_grad else t.detach().requires_grad_(True)


class PairBarrier(nn.Module):
    """A barrier h(x) = min_k h(z_agent, z_obstacle_k): subclass it and write :meth:`pairs`.

    Everything the losses, the filters and the Lie derivatives ask of a barrier follows
    from the pair function h_k of one agent body and one obstacle body (each
    ``[s, p_goal]``, :class:`cbfirl.systems.FullSystem`). A barrier that also writes
    :meth:`pairs_casadi`, the same function as a CasADi expression, gets CasADi's exact
    Lie derivatives (:mod:`solvers.symbolic`); any other gets torch autograd's.

    Parameters
    ----------
    system
        The full system the barrier is of.
    collision_radius
        The env's collision radius r (None: that of the settings of the system's robot,
        :func:`settings_radius`).
    """

    def __init__(self, system: FullSystem, *, collision_radius: float | None = None) -> None:
        super().__init__()
        self.system = system
        radius = settings_radius(system) if collision_radius is None else collision_radius
        self.collision_radius = float(radius)

    def on(self, system: FullSystem) -> PairBarrier:
        """The barrier on another full system of its robot: a scene of other N.

        The pair function h_k, and so every weight, is shared; h(x) is the minimum over
        the other system's obstacles. Itself when the system is its own.
        """
        own = self.system
        same = system.robot is own.robot and system.num_obstacles == own.num_obstacles
        if system is own or same:
            return self
        if system.robot.name != own.robot.name:
            raise ValueError(
                f"a barrier of the {own.robot.name} holds on no {system.robot.name}'s scene"
            )
        other = copy.copy(self)  # the same parameters, another system
        other.system = system
        return other

    def pairs(self, z_agent: torch.Tensor, z_obstacle: torch.Tensor) -> torch.Tensor:
        """h_k of agent-obstacle pairs of bodies [..., body_dim]: [...]."""
        raise NotImplementedError(f"{type(self).__name__} must define pairs(z_agent, z_obstacle)")

    def pairs_casadi(self, z_agent: ca.MX, z_obstacle: ca.MX) -> ca.MX:
        """h_k as a CasADi expression [1, M] of pairs [body_dim, M] (one per column)."""
        raise NotImplementedError(f"a {type(self).__name__} has no CasADi form")

    @property
    def has_casadi_form(self) -> bool:
        """Whether :meth:`pairs_casadi` is written: CasADi Lie derivatives need it."""
        return type(self).pairs_casadi is not PairBarrier.pairs_casadi

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """h [B, N] of full states x [B, nx], one value per obstacle."""
        z = self.system.bodies(x)
        return self.pairs(z[..., :1, :], z[..., 1:, :])

    def pair_lie_derivatives(
        self,
        z_agent: torch.Tensor,
        z_obstacle: torch.Tensor,
        *,
        create_graph: bool = False,
        obstacles: ObstacleModel = KNOWN,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """h, L_f h [P] and L_g h [P, nu] of P agent-obstacle pairs [P, body_dim], by autograd.

            L_f h_k = dh_k/dz_a . f_a(z_a) + dh_k/dz_o . f_o(z_o) - a_max |dh_k/dv_o|,
            L_g h_k = dh_k/dz_a . g_a(z_a)

        with the agent's drift and input matrix and the obstacle's drift f_o of the
        obstacle model ``obstacles`` (:mod:`solvers.obstacles`; by default the known one, an
        obstacle tracking its goal). The last term, the worst acceleration's, is there for
        the bounded model alone. h_k depends on its own pair alone, so one backward pass of
        sum h_k gives every pair's gradient. ``create_graph`` keeps them differentiable (in
        the barrier's parameters and the states), for a filter in a training loop.
        """
        system = self.system

        def leaf(z: torch.Tensor) -> torch.Tensor:
            # a state that carries a graph keeps it when the result must be differentiable
            return z if create_graph and z.requires_grad else z.detach().requires_grad_(True)

        with torch.enable_grad():
            za, zo = leaf(z_agent), leaf(z_obstacle)
            h = self.pairs(za, zo)
            ga, go = torch.autograd.grad(h.sum(), (za, zo), create_graph=create_graph)
        fo = obstacles.drift(system, zo)
        drift = (ga * system.agent_drift(za)).sum(-1) + (go * fo).sum(-1)
        if obstacles.robust:
            _, dv = self.obstacle_gradients(za, zo, create_graph=create_graph)
            drift = drift - obstacles.acceleration * dv.norm(dim=-1)
        lfh, lgh = drift, system.input_gradient(ga, za)
        if not create_graph:
            h, lfh, lgh = h.detach(), lfh.detach(), lgh.detach()
        return h, lfh, lgh

    def obstacle_gradients(
        self, z_agent: torch.Tensor, z_obstacle: torch.Tensor, *, create_graph: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """dh_k/dp_o and dh_k/dv_o [P, dim] of pairs: in the obstacle's position and velocity.

        The rest of what the barrier sees of the obstacle is held. What the bounded obstacle
        model's worst case needs (:mod:`solvers.obstacles`). Here through the robot's
        ``with_velocity`` (for a robot whose readout is its state, the state's velocity
        slice); a barrier on readouts gives them directly. ``create_graph`` keeps them
        differentiable, as :meth:`pair_lie_derivatives` does.
        """
        robot = self.system.robot
        n = robot.n
        with torch.enable_grad():
            za, zo = (z if create_graph else z.detach() for z in (z_agent, z_obstacle))
            p = _differentiable(zo[..., robot.pos])
            v = _differentiable(self.system.body_readout(zo)[..., robot.vel])
            s = robot.with_velocity(torch.cat([p, zo[..., robot.dim : n]], dim=-1), v)
            h = self.pairs(za, torch.cat([s, zo[..., n:]], dim=-1))
            dp, dv = torch.autograd.grad(h.sum(), (p, v), create_graph=create_graph)
        # a body at rest has no heading to turn (the unicycle's atan2 of zero)
        return dp, torch.nan_to_num(dv, nan=0.0, posinf=0.0, neginf=0.0)

    def observed_pairs(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h_k [B, N] and which obstacles h is the minimum over [B, N] (here: all)."""
        h = self(x)
        return h, torch.ones_like(h, dtype=torch.bool)

    def h(self, x: torch.Tensor) -> torch.Tensor:
        """h(s) = min over obstacles [B]."""
        return self(x).min(-1).values


class Barrier(PairBarrier):
    """h_w(x): one value per obstacle, from a network shared by all obstacles.

    Parameters
    ----------
    system
        The full system; sizes the network and supplies the scales.
    collision_radius
        The env's collision radius r (feature scale and distance offset).
    hidden
        Hidden layer widths.
    """

    def __init__(
        self,
        system: FullSystem,
        *,
        collision_radius: float | None = None,
        hidden: tuple[int, ...] = (32, 32),
    ) -> None:
        super().__init__(system, collision_radius=collision_radius)
        robot = system.robot
        self.hidden = tuple(hidden)
        u_max = float(robot.u_max.max())
        v_ref = math.sqrt(2 * u_max * self.collision_radius)
        scale = torch.full((robot.feature_dim,), 1.0 / u_max)
        scale[robot.pos] = 1.0 / self.collision_radius
        scale[robot.vel] = 1.0 / v_ref
        self.register_buffer("scale", scale)
        layers: list[nn.Module] = []
        width = self.feature_width()
        for h in hidden:
            layers += [nn.Linear(width, h), self.activation()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    activation: type[nn.Module] = nn.Tanh
    """The hidden layers' activation: tanh, so that h and its Lie derivatives are smooth."""

    def feature_width(self) -> int:
        """Size of phi_k: the relative body state and the distance term."""
        return self.system.robot.feature_dim + 1

    def pair_features(self, z_agent: torch.Tensor, z_obstacle: torch.Tensor) -> torch.Tensor:
        """Features phi [..., n + 1] of agent-obstacle pairs of bodies z [..., body_dim]."""
        readout = self.system.body_readout
        return self._features(readout(z_obstacle, barrier=True) - readout(z_agent, barrier=True))

    def _features(self, rel: torch.Tensor) -> torch.Tensor:
        """phi [..., n + 1] of the relative readouts [..., feature_dim] of pairs."""
        dist = (rel[..., self.system.robot.pos].square().sum(-1, keepdim=True) + 1e-12).sqrt()
        r = self.collision_radius
        return torch.cat([rel * self.scale, (dist - r) / r], dim=-1)

    def pairs(self, z_agent: torch.Tensor, z_obstacle: torch.Tensor) -> torch.Tensor:
        """h_k of agent-obstacle pairs [...] (the value for obstacle k, in isolation)."""
        return self.net(self.pair_features(z_agent, z_obstacle)).squeeze(-1)

    def obstacle_gradients(
        self, z_agent: torch.Tensor, z_obstacle: torch.Tensor, *, create_graph: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """dh_k/dp_o and dh_k/dv_o [P, dim] (:meth:`PairBarrier.obstacle_gradients`).

        The features are of the readouts, so these are their gradients in the obstacle's
        readout position and velocity, its other readout components held.
        """
        robot, readout = self.system.robot, self.system.body_readout
        with torch.enable_grad():
            za, zo = (z if create_graph else z.detach() for z in (z_agent, z_obstacle))
            theirs = _differentiable(readout(zo, barrier=True))
            h = self.net(self._features(theirs - readout(za, barrier=True))).squeeze(-1)
            (grad,) = torch.autograd.grad(h.sum(), theirs, create_graph=create_graph)
        return grad[..., robot.pos], grad[..., robot.vel]

    def pairs_casadi(self, z_agent: ca.MX, z_obstacle: ca.MX) -> ca.MX:
        """h_k as CasADi [1, M] of pairs [body_dim, M], from the weights as they are now.

        The features of :meth:`pair_features` written out; in MX each layer stays one
        dense matrix product over all pairs.
        """
        system = self.system
        robot, r, m = system.robot, self.collision_radius, z_agent.shape[1]
        readout = system.body_readout_casadi
        rel = readout(z_obstacle, barrier=True) - readout(z_agent, barrier=True)
        p = rel[robot.pos.start : robot.pos.stop, :]
        dist = ca.sqrt(ca.sum1(p * p) + 1e-12)
        scale = ca.DM(self.scale.detach().double().numpy())
        a = ca.vertcat(rel * ca.repmat(scale, 1, m), (dist - r) / r)
        for layer in self.net:
            if isinstance(layer, nn.Linear):
                w = ca.DM(layer.weight.detach().double().numpy())
                b = ca.DM(layer.bias.detach().double().numpy())
                a = ca.mtimes(w, a) + ca.repmat(b, 1, m)
            elif isinstance(layer, nn.Tanh):
                a = ca.tanh(a)
            else:
                raise TypeError(f"cannot embed layer {layer!r} in CasADi")
        return a

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Per-obstacle features phi [B, N, n + 1] of full states x [B, nx]."""
        z = self.system.bodies(x)
        return self.pair_features(z[..., :1, :], z[..., 1:, :])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """h [B, N] of full states x [B, nx], one value per obstacle."""
        return self.net(self.features(x)).squeeze(-1)


class PositionBarrier(Barrier):
    r"""The authors' barrier (their ``network_cbf_vel``): positions only, zero when far.

        phi_k = [dp_k, |dp_k|_eps - r],   |dp|_eps = sqrt(|dp|^2 + eps)   (map units, as theirs),
        h_k = MLP(phi_k) 1{|dp_k|_eps <= R_obs},   h = min over the observed k,

    a ReLU MLP 64-128-64-1 (their kernel-1 convolutions; their ``is_self`` input is 0 on
    every agent-obstacle pair and is left out). The observed obstacles are the ``top_k``
    nearest (theirs: 12, their demonstrations' ``demo_remove_top_k``); the others are not
    in the minimum (their h_k is +inf here). As in their code the zeros of observed
    obstacles beyond R_obs stay in the minimum, so h <= 0 whenever one is, and the
    class-K term alpha h then never asks for a margin. With positions alone L_g h = 0
    for acceleration-controlled robots: the action reaches h only through a look-ahead
    of two or more steps (:func:`cbfirl.cbf_loss.authors_penalties`), and the QP filter
    cannot use it.

    Parameters
    ----------
    system, collision_radius
        As for :class:`Barrier`.
    hidden
        Hidden widths (theirs: 64, 128, 64).
    observation_radius
        R_obs, beyond which h_k is 0 (theirs: 1.0, the cars' observation radius).
    epsilon
        eps of the distance |dp|_eps (theirs: 2e-4, 1e-4 per axis of the plane).
    top_k
        How many of the nearest obstacles are observed (None: all; theirs: 12).
    """

    activation = nn.ReLU
    pairs_casadi = PairBarrier.pairs_casadi  # its features are not those of Barrier's form
    obstacle_gradients = PairBarrier.obstacle_gradients

    def __init__(
        self,
        system: FullSystem,
        *,
        collision_radius: float | None = None,
        hidden: tuple[int, ...] = (64, 128, 64),
        observation_radius: float = 1.0,
        epsilon: float = 1e-12,
        top_k: int | None = None,
    ) -> None:
        self.observation_radius = float(observation_radius)
        self.epsilon = float(epsilon)
        self.top_k = top_k
        super().__init__(system, collision_radius=collision_radius, hidden=hidden)

    def feature_width(self) -> int:
        """Size of phi_k: the relative position and the distance term."""
        return self.system.robot.dim + 1

    def pair_features(self, z_agent: torch.Tensor, z_obstacle: torch.Tensor) -> torch.Tensor:
        """Features [..., dim + 1] of agent-obstacle pairs: [dp, |dp|_eps - r]."""
        pos = self.system.robot.pos
        dp = z_obstacle[..., pos] - z_agent[..., pos]
        dist = (dp.square().sum(-1, keepdim=True) + self.epsilon).sqrt()
        return torch.cat([dp, dist - self.collision_radius], dim=-1)

    def pairs(self, z_agent: torch.Tensor, z_obstacle: torch.Tensor) -> torch.Tensor:
        """h_k of agent-obstacle pairs, 0 beyond the observation radius."""
        phi = self.pair_features(z_agent, z_obstacle)
        near = phi[..., -1] + self.collision_radius <= self.observation_radius
        return self.net(phi).squeeze(-1) * near

    def observed_pairs(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """h_k [B, N] of every obstacle (0 beyond R_obs) and which are observed [B, N]."""
        z = self.system.bodies(x)
        h = self.pairs(z[..., :1, :], z[..., 1:, :])
        n = h.shape[-1]
        if self.top_k is None or self.top_k >= n:
            return h, torch.ones_like(h, dtype=torch.bool)
        sq = (z[..., 1:, self.system.robot.pos] - z[..., :1, self.system.robot.pos]).square()
        nearest = sq.sum(-1).topk(self.top_k, dim=-1, largest=False).indices
        observed = torch.zeros_like(h, dtype=torch.bool).scatter_(-1, nearest, True)
        return h, observed

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """h [B, N] of full states x [B, nx]: 0 beyond R_obs, +inf for the unobserved."""
        h, observed = self.observed_pairs(x)
        return h if bool(observed.all()) else h.masked_fill(~observed, math.inf)


BARRIERS = {"relative": Barrier, "positions": PositionBarrier}
"""The barrier variants by name: ours (relative state) and the authors' (positions)."""


@dataclass(frozen=True)
class BarrierConfig:
    """Training of the barrier on S_s and S_pd."""

    hidden: tuple[int, ...] = (32, 32)
    """Hidden layer widths."""
    margin: float = 0.05
    """gamma: safe states are pushed to h >= gamma, dangerous ones to h <= -gamma."""
    lr: float = 1e-3
    """Adam learning rate."""
    steps: int = 3000
    """Gradient steps."""
    batch_size: int = 512
    """States of each set per step."""
    seed: int = 0
    """Seed of the initialisation and the batches."""
    variant: str = "relative"
    """The network: ``relative`` (ours, :class:`Barrier`) or ``positions`` (the authors',
    :class:`PositionBarrier`; theirs had ``hidden`` 64 128 64). Ours: with velocities in
    it, L_g h != 0, which the QP filter needs."""
    dangerous_set: Literal["ours", "contact"] = "ours"
    """The potentially dangerous states it is trained on: ``ours`` (the dataset's, contacts
    and approaches) or ``contact`` (the authors', :func:`cbfirl.data.contact_states`)."""
    observation_radius: float = 1.0
    """``positions``: R_obs, beyond which h_k = 0 (theirs: 1.0, the cars')."""
    epsilon: float = 1e-12
    """``positions``: eps of the distance sqrt(|dp|^2 + eps) (theirs: 2e-4); 1e-12 only
    keeps the gradient finite at dp = 0."""
    top_k: int = 0
    """``positions``: the nearest obstacles h is the minimum over (0: all; theirs: 12). All:
    then h does not jump as obstacles enter and leave the nearest 12."""
    loss: Literal["ours", "authors"] = "ours"
    """The barrier loss: ``ours`` (the module docstring's, on h = min over obstacles) or
    ``authors`` (theirs, per obstacle: :func:`authors_barrier_loss`; needs the labelled
    ``contact`` set). Ours: the paper's equation 3 on the barrier the filter uses."""
    weight_decay: float = 0.0
    """``authors``: the L2 weight lambda of 10 lambda |w|^2 / 2 (theirs: 1e-8; 0: none,
    as our loss has none)."""
    draws: Literal["random", "cycled"] = "random"
    """How each step's states are drawn: ``random`` (``batch_size`` of each set, with
    replacement, from every demonstration frame) or ``cycled`` (the authors': the
    1024-state sets shuffled once, then gone through in order, ``batch_size`` safe states
    and as large a share of the dangerous ones per step; theirs 50 and 51, 20 steps an
    epoch). Random: ours trains on every demonstration frame, not on one subset of them."""

    def __post_init__(self) -> None:
        require(self, positive=("hidden", "lr", "steps", "batch_size", "observation_radius"))
        require(self, nonnegative=("margin", "epsilon", "top_k", "weight_decay"))
        require(self, seeds=("seed",))
        if self.loss == "authors" and self.dangerous_set != "contact":
            raise ConfigError(
                "loss", "authors needs --dangerous-set contact (its states name their obstacle)"
            )
        if self.variant not in BARRIERS:
            raise ConfigError(
                "variant", f"must be one of {', '.join(BARRIERS)}, got {self.variant!r}"
            )


def barrier_loss(barrier: Barrier, safe: torch.Tensor, dangerous: torch.Tensor, margin: float):
    """L_barrier of the module docstring on full-state batches of S_s and S_pd."""
    loss_safe = torch.relu(margin - barrier.h(safe)).mean()
    loss_dangerous = torch.relu(barrier.h(dangerous) + margin).mean()
    return loss_safe + loss_dangerous


AUTHORS_DANGER_MARGIN = 1e-3
"""Their ``eps[0]``: a dangerous pair is pushed to h_j <= -1e-3."""


def authors_barrier_loss(
    barrier: Barrier,
    safe: torch.Tensor,
    dangerous: torch.Tensor,
    labels: torch.Tensor,
    *,
    weight_decay: float = 0.0,
) -> torch.Tensor:
    r"""The authors' barrier loss (their ``loss_barrier``), per obstacle, on one step's states.

    A state s has its observed obstacles O(s) and, if dangerous, the obstacle j(s) it was
    made from (``labels``); with D(s) = {j(s)} (empty for a safe state) and
    S(s) = O(s) \ D(s),

        l(s) = 2 sum_{D(s)} max(h_j + 1e-3, 0) / (|D(s)| + 1e-5)
               + sum_{S(s)} max(-h_k, 0) / (|S(s)| + 1e-5),

        L = 10 (mean_s l(s) + lambda |w|^2 / 2),

    the mean over the step's safe and dangerous states together (their gradient is
    accumulated state by state and averaged). A dangerous state whose obstacle is not
    observed is left out, as theirs is. The observed obstacles beyond R_obs have h_k = 0
    and count in |S(s)| with a zero summand.
    """
    states = torch.cat([safe, dangerous])
    label = torch.cat([labels.new_full((safe.shape[0],), -1), labels.long()])
    h, observed = barrier.observed_pairs(states)
    own = nn.functional.one_hot(label.clamp_min(0), h.shape[-1]).bool() & (label >= 0)[:, None]
    keep = (label < 0) | (own & observed).any(-1)
    h, observed, own = h[keep], observed[keep], own[keep]
    others = observed & ~own
    loss_safe = torch.where(others, torch.relu(-h), 0.0).sum(-1) / (others.sum(-1) + 1e-5)
    loss_dangerous = torch.where(own, torch.relu(h + AUTHORS_DANGER_MARGIN), 0.0).sum(-1)
    loss_dangerous = loss_dangerous / (own.sum(-1) + 1e-5)
    l2 = sum(p.square().sum() for p in barrier.parameters()) / 2
    return 10 * ((2 * loss_dangerous + loss_safe).mean() + weight_decay * l2)


@torch.no_grad()
def satisfaction(barrier: Barrier, safe: torch.Tensor, dangerous: torch.Tensor) -> dict:
    """R1 (h >= 0 on safe states) and R2' (h < 0 on dangerous states) satisfaction rates."""
    return {
        "r1_safe": (barrier.h(safe) >= 0).float().mean().item(),
        "r2_dangerous": (barrier.h(dangerous) < 0).float().mean().item(),
    }


def train_barrier(
    system: FullSystem,
    collision_radius: float,
    safe: torch.Tensor,
    dangerous: torch.Tensor,
    *,
    labels: torch.Tensor | None = None,
    config: BarrierConfig | None = None,
    progress: bool = False,
) -> Barrier:
    """Fit a :class:`Barrier` to safe and dangerous full states by minimising its loss.

    ``labels`` [len(dangerous)]: the obstacle each dangerous state was made from, which the
    authors' loss needs. The initialisation draws from torch's generator seeded with
    ``config.seed``, in a fork of it: the caller's stream goes on untouched, so a CBFIRL
    run that trains its barrier in-process draws what one that loads the same barrier
    from a file draws. The authors' loss comes with their layers' initialisation
    (TensorFlow's: Glorot-uniform weights, zero biases).
    """
    config = config or BarrierConfig()
    if config.loss == "authors" and labels is None:
        raise ValueError("the authors' barrier loss needs the dangerous states' labels")
    gen = torch.Generator().manual_seed(config.seed)
    with torch.random.fork_rng():
        torch.manual_seed(config.seed)
        barrier = make_barrier(system, collision_radius, config)
        if config.loss == "authors":
            for layer in barrier.net:
                if isinstance(layer, nn.Linear):
                    nn.init.xavier_uniform_(layer.weight)
                    nn.init.zeros_(layer.bias)
    opt = torch.optim.Adam(barrier.parameters(), lr=config.lr)
    draw = _cycled_draws if config.draws == "cycled" else _random_draws
    batches = draw(safe.shape[0], dangerous.shape[0], config, gen)
    bar = progress_bar(batches, total=config.steps, desc="barrier", enabled=progress, leave=False)
    for i, j in bar:
        if config.loss == "authors":
            loss = authors_barrier_loss(
                barrier, safe[i], dangerous[j], labels[j], weight_decay=config.weight_decay
            )
        else:
            loss = barrier_loss(barrier, safe[i], dangerous[j], config.margin)
        opt.zero_grad()
        loss.backward()
        opt.step()
        bar.set_postfix(loss=f"{loss.item():.4f}", refresh=False)
    return barrier.eval()


def make_barrier(system: FullSystem, collision_radius: float, config: BarrierConfig) -> Barrier:
    """An untrained barrier of ``config``'s variant and sizes."""
    if config.variant == "positions":
        return PositionBarrier(
            system,
            collision_radius=collision_radius,
            hidden=config.hidden,
            observation_radius=config.observation_radius,
            epsilon=config.epsilon,
            top_k=config.top_k or None,
        )
    return Barrier(system, collision_radius=collision_radius, hidden=config.hidden)


def _random_draws(n_safe: int, n_dangerous: int, config: BarrierConfig, gen: torch.Generator):
    """Ours: each step ``batch_size`` indices of each set, with replacement."""
    for _ in range(config.steps):
        i = torch.randint(n_safe, (config.batch_size,), generator=gen)
        yield i, torch.randint(n_dangerous, (config.batch_size,), generator=gen)


def _cycled_draws(n_safe: int, n_dangerous: int, config: BarrierConfig, gen: torch.Generator):
    """The authors' draws: both sets shuffled once, then gone through in chunks.

    As many consecutive chunks as ``batch_size`` safe states fill, the same order every
    epoch.
    """
    safe, dangerous = (
        torch.randperm(n_safe, generator=gen),
        torch.randperm(n_dangerous, generator=gen),
    )
    chunks = max(1, n_safe // config.batch_size)
    size_s, size_d = min(config.batch_size, n_safe), max(1, n_dangerous // chunks)
    for step in range(config.steps):
        k = step % chunks
        yield safe[k * size_s : (k + 1) * size_s], dangerous[k * size_d : (k + 1) * size_d]


def barrier_of_env(
    env_name: str, data: Dataset, *, config: BarrierConfig | None = None, progress: bool = False
) -> Barrier:
    """:func:`train_barrier` on an env's dataset (its S_s and potentially dangerous states).

    With ``dangerous_set = "contact"`` the dangerous states are the authors' (as many as the
    dataset's, from its demonstration frames, seeded by the config's seed). The safe
    states are every demonstration frame, or with ``cycled`` draws the dataset's 1024
    of them (the authors' 1024 shuffled frames).
    """
    config = config or BarrierConfig()
    env = make_env(env_name)
    dangerous, labels = dangerous_set(env_name, data, config)
    return train_barrier(
        env.system,
        env.setting.collision_radius,
        data.safe if config.draws == "cycled" else data.states,
        dangerous,
        labels=labels,
        config=config,
        progress=progress,
    )


def dangerous_set(
    env_name: str, data: Dataset, config: BarrierConfig, *, heldout: bool = False
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The potentially dangerous states of ``config.dangerous_set`` (training or held out).

    Returns the states and, for the authors' ``contact`` set, the obstacle each was made
    from (None for ours, which the barrier loss does not need).
    """
    ours = data.dangerous_heldout if heldout else data.dangerous
    if config.dangerous_set == "ours":
        return ours, None
    frames = data.safe_heldout if heldout else data.states
    gen = torch.Generator().manual_seed(config.seed + (2 if heldout else 1))
    return contact_states(make_env(env_name), frames, ours.shape[0], generator=gen)


def save_barrier(barrier: Barrier, path: Path, *, env: str, extra: dict | None = None) -> None:
    """Write a barrier checkpoint atomically (weights, env, sizes, and ``extra``)."""
    payload = {
        "env": env,
        "hidden": list(barrier.hidden),
        "collision_radius": barrier.collision_radius,
        "state_dict": barrier.state_dict(),
        **variant_record(barrier),
        **(extra or {}),
    }
    save_checkpoint(path, "barrier", payload)


def variant_record(barrier: Barrier) -> dict:
    """What a checkpoint records of a barrier's variant (nothing for the default one)."""
    if isinstance(barrier, PositionBarrier):
        return {
            "variant": "positions",
            "observation_radius": barrier.observation_radius,
            "epsilon": barrier.epsilon,
            "top_k": barrier.top_k,
        }
    return {}


def barrier_from_record(system: FullSystem, record: dict, hidden: tuple[int, ...]) -> Barrier:
    """An untrained barrier of the variant and sizes a checkpoint records."""
    kind, radius = record.get("variant", "relative"), record["collision_radius"]
    if kind == "positions":
        return PositionBarrier(
            system,
            collision_radius=radius,
            hidden=hidden,
            observation_radius=record["observation_radius"],
            epsilon=record.get("epsilon", 1e-12),  # checkpoints from before the option
            top_k=record.get("top_k"),
        )
    return Barrier(system, collision_radius=radius, hidden=hidden)


def load_barrier(path: Path, *, env: str | None = None) -> tuple[Barrier, str]:
    """A barrier checkpoint's barrier and env name; with ``env``, checked to be that env's.

    Raises :class:`cbfirl.io.CheckpointError` for any other file.
    """
    ckpt = load_checkpoint(path, "barrier")
    if env is not None and ckpt["env"] != env:
        raise CheckpointError(f"barrier {path} was trained on {ckpt['env']}, not {env}")
    system = make_env(ckpt["env"]).system
    barrier = barrier_from_record(system, ckpt, tuple(ckpt["hidden"]))
    load_weights(barrier, ckpt["state_dict"], f"barrier {path}")
    return barrier.eval(), ckpt["env"]


def check_scene(trained: str, scene: str) -> None:
    """A UsageError where a barrier trained on env ``trained`` does not describe ``scene``.

    Its safe set is drawn about contacts at the collision radius it was trained with: on
    a scene of another radius its zero level set lies where contacts are not.
    """
    radius, other = get_setting(trained).collision_radius, get_setting(scene).collision_radius
    if other != radius:
        raise UsageError(
            f"the barrier was trained on {trained}, at collision radius {radius:g}; {scene} "
            f"has {other:g}: train one on it (python -m cbfirl.barrier --env {scene})"
        )


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point: train a barrier on an env's cached state sets."""
    parser = Parser(
        prog="python -m cbfirl.barrier",
        description="Train the barrier h_w with L_barrier on the demonstration states (S_s) "
        "and the potentially dangerous states (S_pd) of an env, report R1 and R2' on the "
        "held-out sets, and save it.",
    )
    parser.add_argument("--env", required=True, help=f"environment: {', '.join(ENV_NAMES)}")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint path to write")
    add_config_arguments(parser, BarrierConfig)
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def contact_states_heldout(env_name: str, data: Dataset) -> torch.Tensor:
    """The authors' dangerous states on the held-out frames, for R2' on their set."""
    config = BarrierConfig(dangerous_set="contact")
    return dangerous_set(env_name, data, config, heldout=True)[0]


def _run(args) -> int:
    check_choice(args.env, ENV_NAMES, "env")
    config = config_from_args(args, BarrierConfig, BarrierConfig())
    if args.out.is_dir():
        raise UsageError(f"--out {args.out} is a folder; give the checkpoint's file name")
    writable_folder(args.out.parent, "--out's folder")
    writable_cache()
    torch.set_num_threads(1)
    data = load_or_generate(DataConfig(env=args.env), progress=not args.quiet)
    t0 = time.perf_counter()
    barrier = barrier_of_env(args.env, data, config=config, progress=not args.quiet)
    rates = satisfaction(barrier, data.safe_heldout, data.dangerous_heldout)
    theirs = satisfaction(barrier, data.safe_heldout, contact_states_heldout(args.env, data))
    save_barrier(
        barrier,
        args.out,
        env=args.env,
        extra={"heldout": rates, "steps": config.steps, "seed": config.seed},
    )
    print(
        f"{args.env}: barrier trained in {time.perf_counter() - t0:.1f} s; held out: "
        f"R1 {rates['r1_safe']:.4f} of safe states with h >= 0, "
        f"R2' {rates['r2_dangerous']:.4f} of dangerous states with h < 0 "
        f"({theirs['r2_dangerous']:.4f} of the authors' contact states) -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
