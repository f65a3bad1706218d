"""Figures of the ablation study: the learned-barrier heatmap and the environments.

- ``barrier_heatmap``: the paper's Figure 3. The obstacles are frozen at one state of an
  evaluation episode and the agent, at rest, is moved over the map; colour is h(x), the
  black line is h = 0 and each obstacle is drawn with its safety (collision) radius
  and its velocity. For the drone the plane is the agent's altitude and only the
  obstacles within one collision radius of that plane are drawn.
- ``environments``: the paper's Figure 2. Start, goal and obstacle paths of one
  evaluation episode with the agent paths of AIRL, CBFIRL and AIRL + QP (seed 1's
  runs). The episode is the first one in which AIRL collides and AIRL + QP does not,
  so the picture shows the difference the methods make (episode 0 if there is none).

Both are written as PDF (for the paper) and PNG (for the docs).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from cbfirl.barrier import load_barrier  # noqa: E402
from cbfirl.envs import make_env  # noqa: E402
from cbfirl.io import write_atomic  # noqa: E402
from cbfirl.policies import policy_factory  # noqa: E402
from cbfirl.rollout import initial_states, rollout  # noqa: E402
from studies.grid import LABELS  # noqa: E402

COLOURS = {"airl": "tab:red", "cbfirl": "tab:blue", "airl+qp": "tab:green"}
HEATMAP_STEP = 20
"""Step of the evaluation episode at which the obstacles are frozen (they are moving)."""


def save_figure(fig, folder: Path, name: str) -> None:
    """The figure as ``name.pdf`` (no creation date, so reruns are identical) and ``.png``."""
    for ext in ("pdf", "png"):
        metadata = {"CreationDate": None} if ext == "pdf" else None
        write_atomic(
            folder / f"{name}.{ext}",
            lambda f, ext=ext, metadata=metadata: fig.savefig(
                f, format=ext, dpi=150, bbox_inches="tight", metadata=metadata
            ),
        )
    plt.close(fig)


def barrier_heatmap(ax, env_name: str, barrier, state: torch.Tensor, resolution: int = 160):
    """Draw h over the agent's position (agent at rest, obstacles as in ``state``)."""
    env = make_env(env_name)
    system, setting = env.system, env.setting
    robot = system.robot
    bodies = system.bodies(state)
    agent_pos = bodies[0, robot.pos]
    side = setting.map_size
    xs = np.linspace(0, side, resolution)
    gx, gy = np.meshgrid(xs, xs)
    grid = state.repeat(resolution * resolution, 1)
    b = system.bodies(grid)
    pos = list(range(robot.pos.start, robot.pos.stop))
    b[:, 0, pos[0]] = torch.tensor(gx.ravel(), dtype=grid.dtype)
    b[:, 0, pos[1]] = torch.tensor(gy.ravel(), dtype=grid.dtype)
    b[:, 0, robot.vel] = 0.0
    with torch.no_grad():
        h = barrier.h(grid).reshape(resolution, resolution).numpy()
    limit = np.abs(h).max()
    mesh = ax.imshow(
        h, origin="lower", extent=(0, side, 0, side), cmap="RdBu", vmin=-limit, vmax=limit
    )
    ax.contour(gx, gy, h, levels=[0.0], colors="k", linewidths=1.0)
    obstacles = bodies[1:]
    near = torch.ones(obstacles.shape[0], dtype=torch.bool)
    if len(pos) == 3:  # drone: the slice at the agent's altitude
        near = (obstacles[:, pos[2]] - agent_pos[2]).abs() < setting.collision_radius
    for o in obstacles[near]:
        p, v = o[robot.pos].numpy(), o[robot.vel].numpy()
        ax.add_patch(plt.Circle(p[:2], setting.collision_radius, fill=False, color="k", lw=1))
        ax.arrow(p[0], p[1], 0.3 * v[0], 0.3 * v[1], color="k", width=side * 0.002)
    ax.set_xlim(0, side)
    ax.set_ylim(0, side)
    ax.set_aspect("equal")
    ax.set_title(env_name)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    return mesh


def pick_episode(contacts: dict[str, list[int]]) -> int:
    """The first episode in which AIRL collides and AIRL + QP does not (else 0)."""
    airl, filtered = contacts.get("airl"), contacts.get("airl+qp")
    if airl is None or filtered is None:
        return 0
    return next((i for i, (a, f) in enumerate(zip(airl, filtered, strict=True)) if a and not f), 0)


def environment_panel(
    ax, env_name: str, runs: dict[str, Path], barrier, settings, episode: int
) -> None:
    """Draw evaluation episode ``episode`` of ``env_name`` for each method."""
    env = make_env(env_name, num_envs=1)
    # the episode as the study drew it: a draw of fewer episodes gives other ones
    x0 = initial_states(env_name, settings.episodes, settings.eval_seed)[episode : episode + 1]
    system, setting = env.system, env.setting
    paths = {}
    for method, run in runs.items():
        make = policy_factory(
            str(run),
            barrier=barrier if method == "airl+qp" else None,
            filter_config=settings.filter,
        )
        paths[method] = rollout(env, make(env), x0, record=True)
    first = next(iter(paths.values()))
    all_pos = system.positions(first.states[:, 0]).numpy()  # [T + 1, N + 1, dim]
    for k in range(1, all_pos.shape[1]):
        ax.plot(all_pos[:, k, 0], all_pos[:, k, 1], color="0.6", lw=0.7)
        ax.add_patch(
            plt.Circle(all_pos[0, k, :2], setting.collision_radius, color="0.6", alpha=0.5)
        )
    for method, r in paths.items():
        p = system.positions(r.states[:, 0])[:, 0].numpy()
        label = f"{LABELS[method]} ({int(r.contacts[0])} collisions)"
        ax.plot(p[:, 0], p[:, 1], color=COLOURS[method], lw=1.5, label=label)
    z = system.bodies(x0[0])[0]
    goal = z[system.robot.n : system.robot.n + 2].numpy()
    start = z[system.robot.pos].numpy()
    ax.plot(*start[:2], "ko", ms=6, label="start")
    ax.plot(*goal[:2], "k*", ms=12, label="goal")
    side = setting.map_size
    ax.set_xlim(-0.05 * side, 1.05 * side)
    ax.set_ylim(-0.05 * side, 1.05 * side)
    ax.set_aspect("equal")
    ax.set_title(f"{env_name}, evaluation episode {episode}")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.legend(fontsize=6, loc="upper right")


def write_figures(folder: Path, *, nodes, results, cache: Path, settings) -> None:
    """Both figures for every env of the study whose runs are all present."""
    envs = list(dict.fromkeys(n.env for n in nodes))
    barriers = {n.env: n.folder(cache) / "barrier.pt" for n in nodes if n.kind == "barrier"}
    first_seed = min(n.seed for n in nodes if n.seed)
    shown = [n for n in nodes if n.seed == first_seed and n.kind in COLOURS]
    # AIRL+QP runs no policy of its own: it filters the AIRL run it depends on
    runs = {
        env: {
            n.kind: n.dep_folders(cache)["airl"] if n.kind == "airl+qp" else n.folder(cache)
            for n in shown
            if n.env == env
        }
        for env in envs
    }
    loaded = {env: load_barrier(barriers[env])[0] for env in envs}

    fig, axes = plt.subplots(
        1, len(envs), figsize=(4.4 * len(envs), 3.6), squeeze=False, layout="constrained"
    )
    for ax, env in zip(axes[0], envs, strict=True):
        x0 = initial_states(env, settings.episodes, settings.eval_seed)[:1]  # episode 0
        e = make_env(env, num_envs=1)
        r = rollout(e, e.system.nominal, x0, record=True)
        mesh = barrier_heatmap(ax, env, loaded[env], r.states[min(HEATMAP_STEP, e.horizon), 0])
        fig.colorbar(mesh, ax=ax, shrink=0.85, label="h(x)")
    save_figure(fig, folder, "barrier_heatmap")

    fig, axes = plt.subplots(
        1, len(envs), figsize=(4 * len(envs), 4), squeeze=False, layout="constrained"
    )
    for ax, env in zip(axes[0], envs, strict=True):
        contacts = {n.kind: results[n]["per_episode"]["contacts"] for n in shown if n.env == env}
        environment_panel(ax, env, runs[env], loaded[env], settings, pick_episode(contacts))
    save_figure(fig, folder, "environments")
