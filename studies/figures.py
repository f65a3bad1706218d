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
  Each contact is marked where it began, with the obstacle it touched at that moment;
  a ring marks where a method reached its goal; the legend, below the map, gives each
  method's contacts and outcome.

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
from cbfirl.envs import make_env, squared_distances  # noqa: E402
from cbfirl.io import write_atomic  # noqa: E402
from cbfirl.policies import policy_factory  # noqa: E402
from cbfirl.rollout import initial_states, rollout  # noqa: E402
from studies.methods import METHODS, FilteredMethod  # noqa: E402
from studies.nodes import BarrierSpec, FilteredSpec  # noqa: E402

SHOWN = ("airl", "cbfirl", "airl+qp")
"""The methods of the environments figure: Table 1's, in its order, each in its colour."""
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


def label_position_axes(ax, robot) -> None:
    """Name a map's axes after the robot's first two position states (the quadrotor's z)."""
    ax.set_xlabel(robot.state_names[robot.pos.start])
    ax.set_ylabel(robot.state_names[robot.pos.start + 1])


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
    b[:, 0, : robot.n] = robot.with_velocity(b[:, 0, : robot.n], torch.zeros(len(b), robot.dim))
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
    velocities = system.velocities(state[None])[0, 1:]
    for o, v in zip(obstacles[near], velocities[near].numpy(), strict=True):
        p = o[robot.pos].numpy()
        ax.add_patch(plt.Circle(p[:2], setting.collision_radius, fill=False, color="k", lw=1))
        ax.arrow(p[0], p[1], 0.3 * v[0], 0.3 * v[1], color="k", width=side * 0.002)
    ax.set_xlim(0, side)
    ax.set_ylim(0, side)
    ax.set_aspect("equal")
    ax.set_title(env_name)
    label_position_axes(ax, robot)
    return mesh


def pick_episode(contacts: dict[str, list[int]]) -> int:
    """The first episode in which the first method shown collides and the last does not.

    (AIRL and AIRL + QP; else 0.)
    """
    airl, filtered = contacts.get(SHOWN[0]), contacts.get(SHOWN[-1])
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
        shown = METHODS[method]
        filtered = isinstance(shown, FilteredMethod)
        make = policy_factory(
            str(run),
            barrier=barrier if filtered else None,
            filter_config=shown.config(settings) if filtered else None,
        )
        paths[method] = rollout(env, make(env), x0, record=True)
    first = next(iter(paths.values()))
    all_pos = system.positions(first.states[:, 0]).numpy()  # [T + 1, N + 1, dim]
    radius = setting.collision_radius
    for k in range(1, all_pos.shape[1]):  # the obstacles: path, start disc, end point
        ax.plot(all_pos[:, k, 0], all_pos[:, k, 1], color="0.6", lw=0.7, zorder=1)
        ax.add_patch(plt.Circle(all_pos[0, k, :2], radius, color="0.6", alpha=0.5, zorder=1))
        ax.plot(*all_pos[-1, k, :2], ".", color="0.45", ms=3, zorder=1)
    for method, r in paths.items():
        colour = METHODS[method].colour
        pos = system.positions(r.states[:, 0]).numpy()
        ax.plot(pos[:, 0, 0], pos[:, 0, 1], color=colour, lw=1.5, zorder=3,
                label=_outcome(METHODS[method].label, r))  # fmt: skip
        for t, k in contact_starts(system, r.states[:, 0], radius):
            # the agent where the contact began, and the obstacle it touched, then
            ax.plot(*pos[t, 0, :2], "x", color=colour, ms=7, mew=2, zorder=4)
            ax.add_patch(plt.Circle(pos[t, k, :2], radius, fill=False, ec=colour, lw=1.2,
                                    ls="--", zorder=4))  # fmt: skip
        if r.success[0]:
            t = int(r.steps_to_goal[0])
            ax.plot(*pos[t, 0, :2], "o", mfc="none", mec=colour, ms=9, mew=1.5, zorder=4)
    z = system.bodies(x0[0])[0]
    goal = z[system.robot.n : system.robot.n + 2].numpy()
    start = z[system.robot.pos].numpy()
    ax.plot(*start[:2], "ko", ms=6, label="start", zorder=5)
    ax.plot(*goal[:2], "k*", ms=12, label="goal", zorder=5)
    ax.plot([], [], "x", color="0.2", ms=7, mew=2, label="contact (dashed: the obstacle then)")
    ax.plot([], [], "o", mfc="none", mec="0.2", ms=9, label="goal reached")
    ax.plot([], [], color="0.6", label="obstacles (disc: start, dot: end)")
    side = setting.map_size
    ax.set_xlim(-0.05 * side, 1.05 * side)
    ax.set_ylim(-0.05 * side, 1.05 * side)
    ax.set_aspect("equal")
    ax.set_title(f"{env_name}, evaluation episode {episode}")
    label_position_axes(ax, system.robot)
    # below the map, so that it covers none of it
    ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2, frameon=False)


def contact_starts(system, states: torch.Tensor, radius: float) -> list[tuple[int, int]]:
    """``(step, obstacle)`` of every contact event of one episode's states [T + 1, nx].

    An event begins where an obstacle comes within ``radius`` of the agent, as the env
    counts contacts; obstacles are numbered as in :meth:`positions` (1..N).
    """
    contact = squared_distances(system, states) < radius**2  # [T + 1, N]
    began = contact.clone()
    began[1:] &= ~contact[:-1]
    began[0] = False  # episodes start clear of every obstacle
    return [(int(t), int(k) + 1) for t, k in began.nonzero()]


def _outcome(label: str, r) -> str:
    """``AIRL: 2 contacts, goal reached``: a method's line in the legend."""
    n = int(r.contacts[0])
    reached = "goal reached" if r.success[0] else "goal missed"
    return f"{label}: {n} contact{'' if n == 1 else 's'}, {reached}"


def write_figures(folder: Path, *, nodes, results, cache: Path, settings) -> None:
    """Both figures for every env of the study whose runs are all present."""
    envs = list(dict.fromkeys(n.env for n in nodes))
    barriers = {n.env: n.artefact(cache) for n in nodes if isinstance(n.spec, BarrierSpec)}
    first_seed = min(n.seed for n in nodes if n.seed)
    shown = [n for n in nodes if n.seed == first_seed and n.kind in SHOWN]
    # a filtered method runs no policy of its own: it filters the run it depends on
    runs = {
        env: {
            n.kind: n.dep_folders(cache)[n.spec.policy]
            if isinstance(n.spec, FilteredSpec)
            else n.folder(cache)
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
        1, len(envs), figsize=(4 * len(envs), 4.9), squeeze=False, layout="constrained"
    )
    for ax, env in zip(axes[0], envs, strict=True):
        contacts = {n.kind: results[n]["per_episode"]["contacts"] for n in shown if n.env == env}
        environment_panel(ax, env, runs[env], loaded[env], settings, pick_episode(contacts))
    save_figure(fig, folder, "environments")
