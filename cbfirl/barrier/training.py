"""The barrier's training: its config, the barrier loss, the state sets, checkpoints.

Barrier loss over the safe set S_s and the potentially dangerous set S_pd, with margin
gamma on both sides (the paper's eq. 3 plus margins):

    L_barrier = mean_{S_s} max(gamma - h(s), 0) + mean_{S_pd} max(h(s) + gamma, 0)

The authors' barrier (:class:`PositionBarrier`) can be trained as they trained it
(``BarrierConfig(loss="authors", ...)``, :func:`authors_barrier_loss`): per obstacle, each
dangerous state pushing down only the h_j of the obstacle it was made from and every other
observed pair held at h_k >= 0. On h_min instead, an obstacle masked to 0 beyond R_obs
leaves the hinge no gradient unless the contact pair is already negative.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from cbfirl.barrier.models import BARRIERS, Barrier, PositionBarrier
from cbfirl.cli import (
    progress_bar,
)
from cbfirl.data import Dataset, contact_states
from cbfirl.envs import get_setting, make_env
from cbfirl.io import CheckpointError, load_checkpoint, save_checkpoint
from cbfirl.nets import load_weights
from cbfirl.systems import FullSystem
from solvers.config import ConfigError, UsageError, require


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
