"""Checkpoints of training runs: the agent, its optimisers, random states and barrier.

A run's ``checkpoint.pt`` (kind ``"policy"``, in the format of :mod:`cbfirl.io`, as the
barrier's own checkpoints are, :func:`cbfirl.barrier.save_barrier`) holds everything
AIRL trains (policy, value net, discriminator, their optimisers, the discriminator's
replay), the run's configs, the iteration reached, both random states and, for CBFIRL,
the frozen barrier: enough for ``--resume`` to continue exactly where a run stopped,
and for :func:`load_policy` to rebuild the policy alone.
"""

from __future__ import annotations

from pathlib import Path

import torch

from cbfirl.airl import Agent
from cbfirl.barrier import Barrier, barrier_from_record, variant_record
from cbfirl.envs import make_env
from cbfirl.io import load_checkpoint, save_checkpoint
from cbfirl.nets import GaussianPolicy, load_weights

KIND = "policy"
"""The kind of a training run's checkpoint."""
RUN_KEYS = ("method", "env", "seed", "profile")
"""What names a run, kept at the top level of its checkpoint."""
MODULES = ("policy", "value", "disc", "policy_opt", "value_opt", "disc_opt")
"""The fields of :class:`cbfirl.airl.Agent` saved by their state dicts."""


def load_run(path: Path) -> dict:
    """A training run's checkpoint: a file, or a run folder holding checkpoint.pt."""
    path = Path(path)
    return load_checkpoint(path / "checkpoint.pt" if path.is_dir() else path, KIND)


def save_run(
    path: Path,
    agent: Agent,
    *,
    config: dict,
    stage_iteration: int,
    generator: torch.Generator,
    barrier: Barrier | None,
    complete: bool,
) -> None:
    """Write a run's checkpoint atomically (see the module docstring)."""
    payload = {
        **{k: config[k] for k in RUN_KEYS},
        "config": config,
        "stage_iteration": stage_iteration,
        "complete": complete,
        "gen_state": generator.get_state(),
        "torch_rng": torch.get_rng_state(),
        **agent_state(agent),
    }
    if barrier is not None:
        payload |= {"barrier": barrier.state_dict(), "barrier_radius": barrier.collision_radius}
        payload |= {f"barrier_{k}": v for k, v in variant_record(barrier).items()}
    save_checkpoint(path, KIND, payload)


def agent_state(agent: Agent) -> dict:
    """The state dicts of everything AIRL trains, its iteration, replay and linear baseline."""
    states = {name: getattr(agent, name).state_dict() for name in MODULES}
    if agent.baseline is not None:  # the linear baseline's fit, where it has one
        states["baseline"] = agent.baseline
    return {**states, "iteration": agent.iteration, "replay": agent.replay}


def restore_agent(agent: Agent, ckpt: dict) -> None:
    """Load a checkpoint's networks, optimisers, iteration, replay and baseline into ``agent``."""
    for name in MODULES:
        load_weights(getattr(agent, name), ckpt[name], f"the {name} of a {ckpt['env']} run")
    agent.iteration = ckpt["iteration"]
    agent.replay = list(ckpt["replay"])
    agent.baseline = ckpt.get("baseline")


def run_barrier(ckpt: dict, hidden: tuple[int, ...]) -> Barrier:
    """The frozen barrier a CBFIRL run's checkpoint holds."""
    keys = ("variant", "observation_radius", "epsilon", "top_k")
    variant = {k: ckpt[f"barrier_{k}"] for k in keys if f"barrier_{k}" in ckpt}
    record = {"collision_radius": ckpt["barrier_radius"], **variant}
    barrier = barrier_from_record(make_env(ckpt["env"]).system, record, hidden)
    load_weights(barrier, ckpt["barrier"], f"the barrier of a {ckpt['env']} run")
    return barrier


def load_policy(path: Path) -> tuple[GaussianPolicy, str]:
    """The policy of a run's checkpoint (file or folder), in evaluation mode, and its env."""
    ckpt = load_run(path)
    env = make_env(ckpt["env"])
    hidden = tuple(ckpt["config"]["airl"]["policy_hidden"])
    squashed = policy_distribution(ckpt["config"]) == "squashed"
    policy = GaussianPolicy(
        env.obs_dim, env.system.nu, u_max=env.system.u_max, hidden=hidden, squashed=squashed
    )
    load_weights(policy, ckpt["policy"], f"policy {path}")
    return policy.eval(), ckpt["env"]


def policy_distribution(record: dict) -> str:
    """The policy distribution a run's record trains: its stage's, else AIRL's.

    Records from before the option hold neither: ``squashed``.
    """
    stage = record.get("cbfirl", {}).get("policy") if record["method"] != "airl" else None
    return stage or record["airl"].get("policy", "squashed")
