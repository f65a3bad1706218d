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
"""

from __future__ import annotations

import copy
import math

import casadi as ca
import torch
from torch import nn

from cbfirl.envs import SETTINGS
from cbfirl.systems import FullSystem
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
