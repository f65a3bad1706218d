"""Batched moving-obstacle environments: one agent crosses the map while N obstacles move.

Each obstacle is a robot of the agent's model tracking its own goal with the nominal LQR
controller, so its motion is part of the known drift of the full system
(:class:`cbfirl.systems.FullSystem`). B episodes are simulated as one tensor; the step is
the differentiable Euler step of the system. ``make_env`` builds the named settings of
:data:`ENV_NAMES`; the same settings are registered with gymnasium as
``cbfirl/Racecar8-v0``, ``cbfirl/Racecar16-v0`` and ``cbfirl/Drone32-v0`` (one episode
each, numpy in and out) when this module is imported. Gymnasium 1.0 removed the plugin
entry points through which a package registered its ids at gymnasium's import, so in an
interpreter that has not imported it name the module in the id, as gymnasium allows:
``gymnasium.make("cbfirl.envs:cbfirl/Racecar16-v0")``.

Observation of the agent (computed from the full state x alone)::

    s = [s_agent - x_ref(goal),                      agent relative to its goal   (n)
         (s_obs_k - s_agent) * m_k, m_k  for k < K]  K nearest obstacles, sorted  (K (n + 1))

where m_k = 1 when obstacle k is within the observation radius and 0 otherwise (absent
slots, when N < K or beyond ``observed_limit``, are zero with m_k = 0).

How the obstacles move is a setting's ``behaviour`` (:data:`BEHAVIOURS`)::

    lqr-to-goal     each tracks its goal with the nominal LQR (the known drift; training's)
    goal-switching  as lqr-to-goal, but each draws a new goal at random times, on average
                    ``goal_switches`` times an episode (a Poisson process of the steps)
    noisy           as lqr-to-goal, plus Gaussian noise on each obstacle's input, of std
                    ``obstacle_noise`` times the input bound (an acceleration noise)
    pursuit         a share ``pursuers`` of the obstacles steer at the agent's position
                    with the nominal controller, their input clipped to the input bound

Only ``lqr-to-goal`` is the drift of :class:`~cbfirl.systems.FullSystem`: under the others
a mechanism that assumes the known drift is wrong about the obstacles' futures.

A *variant* of a setting is named ``BASE:field=value:...``, any field of
:class:`EnvSetting` but the name and the robot, and ``density=D``: the map's side scaled
so that the bodies per unit of area (of volume, for the drone) are D times the base's.
``racecar-8:num_obstacles=32:density=1`` is racecar-8 with 32 obstacles on a map of its
density; ``racecar-8:behaviour=pursuit`` its obstacles chasing the agent. A variant is
valid wherever a setting's name is (:func:`get_setting`), unregistered.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Literal, get_args

import gymnasium
import numpy as np
import torch

from cbfirl.cli import PLUGINS_VARIABLE, load_plugins
from cbfirl.io import digest
from cbfirl.systems import BUILT_IN_ROBOTS, ROBOTS, FullSystem, make_system
from solvers.config import UsageError, check_seed, memory_problem


@dataclass(frozen=True)
class EnvSetting:
    """A named environment setting; every length is in the robot's map units."""

    name: str
    """Setting name, as in :data:`ENV_NAMES`."""
    robot: str
    """Robot model of the agent and the obstacles."""
    num_obstacles: int
    """Number of moving obstacles N."""
    horizon: int
    """Steps per episode (episodes are truncated there, never terminated)."""
    collision_radius: float
    """A contact is an obstacle closer than this to the agent."""
    success_radius: float
    """Success is the agent closer than this to its goal at any step."""
    observation_radius: float
    """Obstacles farther than this are masked out of the observation."""
    num_observed: int
    """K, the number of nearest obstacles in the observation."""
    map_size: float
    """Side of the square map in the horizontal plane."""
    map_height: float = 0.0
    """Vertical extent of the map (drone only)."""
    goal_offset: float = 0.5
    """Goals are the start plus a uniform offset in [-goal_offset, goal_offset] per axis."""
    min_agent_travel: float = 0.0
    """The agent's goal is at least this far from its start."""
    min_obstacle_travel: float = 0.0
    """Each obstacle's goal is at least this far from its start, so it keeps moving."""
    start_separation: float = 0.0
    """Bodies start at least this far apart."""
    clearance: float = 0.0
    """No obstacle's goal lies within this distance of the agent's goal."""
    behaviour: Behaviour = "lqr-to-goal"
    """How the obstacles move (the module docstring): ``lqr-to-goal`` (training's),
    ``goal-switching``, ``noisy`` or ``pursuit``."""
    goal_switches: float = 1.0
    """``goal-switching``: new goals per obstacle per episode, on average (MACBF's goals
    are fixed; one a run is the least that makes a goal unknowable)."""
    obstacle_noise: float = 0.25
    """``noisy``: the std of the noise on each obstacle input, a fraction of its bound
    (a quarter: a disturbance the LQR's tracking does not hide)."""
    pursuers: float = 0.25
    """``pursuit``: the share of obstacles that chase the agent (at least one; a quarter
    leaves the scene mostly as trained)."""
    observed_limit: int = 0
    """At most this many of the K slots are filled, the nearest obstacles' (0: all K). A
    policy trained with N < K obstacles never saw more than N; on a denser scene this
    shows it what it was trained on."""


Behaviour = Literal["lqr-to-goal", "goal-switching", "noisy", "pursuit"]
"""The obstacle behaviours' names (the module docstring)."""
BEHAVIOURS: tuple[str, ...] = get_args(Behaviour)
"""Every obstacle behaviour, training's first."""
MAX_NOISE = 10.0
"""The largest ``obstacle_noise``: at ten times its bound an obstacle's input is noise alone,
and more only drives the states towards overflow."""
MAX_PACKING = 0.3
"""The largest share of the map the bodies' start discs (of diameter ``start_separation``)
may cover: random sequential addition jams near 0.55 in the plane, and redraws grow long
well before it."""

_SETTINGS = (
    # MACBF cars: safety radius 0.07, success radius 0.1, observation radius 1.0,
    # 12 neighbours, map side sqrt(max(1, N / 8)), 100-step episodes.
    EnvSetting(
        name="racecar-8",
        robot="racecar",
        num_obstacles=8,
        horizon=100,
        collision_radius=0.07,
        success_radius=0.1,
        observation_radius=1.0,
        num_observed=12,
        map_size=1.0,
        goal_offset=0.5,
        min_agent_travel=0.5,
        min_obstacle_travel=0.3,
        start_separation=0.105,
        clearance=0.15,
    ),
    EnvSetting(
        name="racecar-16",
        robot="racecar",
        num_obstacles=16,
        horizon=100,
        collision_radius=0.07,
        success_radius=0.1,
        observation_radius=1.0,
        num_observed=12,
        map_size=1.1,
        goal_offset=0.5,
        min_agent_travel=0.5,
        min_obstacle_travel=0.3,
        start_separation=0.105,
        clearance=0.15,
    ),
    # MACBF drones: collision distance 0.6, 8 neighbours, dt 0.05; 400-step episodes as
    # in the paper. The observation radius is 2.0 rather than MACBF's 1.0: at 1.0 an
    # obstacle appears only 0.4 outside contact, closer than a drone at 2 m/s can brake.
    EnvSetting(
        name="drone-32",
        robot="drone",
        num_obstacles=32,
        horizon=400,
        collision_radius=0.6,
        success_radius=0.5,
        observation_radius=2.0,
        num_observed=8,
        map_size=6.0,
        map_height=2.5,
        goal_offset=3.0,
        min_agent_travel=3.0,
        min_obstacle_travel=2.0,
        start_separation=0.9,
        clearance=1.2,
    ),
)
# The unicycle: the cars' settings (map, radii, observation), so that its rows compare with
# theirs; it turns before it accelerates, so its episodes are half as long again.
_SETTINGS += tuple(
    dataclasses.replace(
        car, name=car.name.replace("racecar", "unicycle"), robot="unicycle", horizon=150
    )
    for car in _SETTINGS
    if car.robot == "racecar"
)
# The planar quadrotor in the vertical (x, z) plane: a 4 m square, 0.25 m bodies
# (safe-control-gym's Crazyflie is 0.1 m across; a margin for the attitude swing),
# 6 s episodes (120 steps of 0.05 s).
_SETTINGS += (
    EnvSetting(
        name="quadrotor-16",
        robot="quadrotor",
        num_obstacles=16,
        horizon=120,
        collision_radius=0.25,
        success_radius=0.25,
        observation_radius=2.0,
        num_observed=8,
        map_size=4.0,
        goal_offset=2.0,
        min_agent_travel=2.0,
        min_obstacle_travel=1.0,
        start_separation=0.4,
        clearance=0.5,
    ),
)
SETTINGS: dict[str, EnvSetting] = {}
"""Every registered setting by name: the built-in ones, then any a plugin registers."""
BUILT_IN: tuple[str, ...] = tuple(s.name for s in _SETTINGS)
"""The settings this package ships."""
_SHIPPED = {s.name: s for s in _SETTINGS}
PAPER_ENVS: tuple[str, ...] = ("racecar-8", "racecar-16", "drone-32")
"""The paper's settings: the studies' default envs."""


class _SettingNames(Sequence[str]):
    """The names of the registered settings, read when used (a plugin may add some)."""

    def __getitem__(self, i):
        return tuple(SETTINGS)[i]

    def __len__(self) -> int:
        return len(SETTINGS)

    def __contains__(self, name: object) -> bool:
        return name in SETTINGS or self.problem(name) is None

    def problem(self, name: object) -> str | None:
        """What is wrong with an env's name (a variant's); None when it is valid."""
        try:
            get_setting(name)
        except ValueError as e:
            return str(e)
        return None

    def __repr__(self) -> str:
        return repr(tuple(SETTINGS))


ENV_NAMES: Sequence[str] = _SettingNames()
"""Every registered setting's name, in registration order (a live view of SETTINGS).

A variant's name is ``in`` it when it is valid (the module docstring); ``problem`` says
what is wrong with one that is not."""


def get_setting(name: str) -> EnvSetting:
    """Return the named setting or variant, or raise ``ValueError`` saying what is wrong."""
    if name in SETTINGS:
        return SETTINGS[name]
    if not isinstance(name, str) or VARIANT not in name:
        raise ValueError(f"unknown env {name!r}; valid: {', '.join(ENV_NAMES)}{_plugin_hint()}")
    return _variant(name)


def _plugin_hint() -> str:
    """Where an env of one's own comes from, for the message of an unknown one."""
    loaded = os.environ.get(PLUGINS_VARIABLE, "").strip()
    if not loaded:
        return f" (an env of your own is registered by a plugin: ${PLUGINS_VARIABLE} is unset)"
    return f" (with the plugins of ${PLUGINS_VARIABLE}={loaded})"


VARIANT = ":"
"""What separates a variant's base setting and its options (the module docstring)."""
_FIXED = ("name", "robot")
_FIELDS = {f.name: f for f in dataclasses.fields(EnvSetting) if f.name not in _FIXED}


def _value(setting: EnvSetting, key: str, text: str):
    """An option's value, of its field's type (that of the base setting's value)."""
    kind = type(getattr(setting, key))
    try:
        value = kind(text) if kind is not int else int(text, 10)
    except ValueError:
        article = "an" if kind is int else "a"
        raise ValueError(f"env option {key}={text!r} must be {article} {kind.__name__}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"env option {key}={text!r} must be finite")
    return value


def _format(value) -> str:
    """An option's value in a name: short, and parsed back to the same value."""
    if not isinstance(value, float):
        return str(value)
    short = f"{value:.12g}"  # the names variants have always had, where it round-trips
    return short if float(short) == value else repr(value)


def _variant(name: str) -> EnvSetting:
    """The setting of a variant's name.

    Named canonically: options in field order, density last, those that change nothing
    left out.
    """
    base_name, *options = name.split(VARIANT)
    if base_name not in SETTINGS:
        raise ValueError(
            f"unknown env {base_name!r} in {name!r}; valid: {', '.join(ENV_NAMES)}{_plugin_hint()}"
        )
    base = SETTINGS[base_name]
    changes, ratio = {}, None
    for option in options:
        key, sep, text = option.partition("=")
        if not sep or not text:
            raise ValueError(f"env option {option!r} of {name!r} is not field=value")
        if key in changes or (key == "density" and ratio is not None):
            raise ValueError(f"env option {key} is given twice in {name!r}")
        if key == "density":
            ratio = _value(base, "map_size", text)
            if not ratio > 0:
                raise ValueError(f"env option density={text} must be positive")
        elif key in _FIELDS:
            changes[key] = _value(base, key, text)
        else:
            valid = ", ".join([*_FIELDS, "density"])
            raise ValueError(f"unknown env option {key!r} in {name!r}; valid: {valid}")
    if ratio is not None:
        if "map_size" in changes:
            raise ValueError(f"{name!r}: give density or map_size, not both")
        bodies = changes.get("num_obstacles", base.num_obstacles) + 1
        # bodies per area (per volume at a fixed height) scale as 1 / side^2
        changes["map_size"] = base.map_size * math.sqrt(bodies / (base.num_obstacles + 1) / ratio)
    kept = [k for k in _FIELDS if k in changes and changes[k] != getattr(base, k)]
    obstacles = changes.get("num_obstacles", base.num_obstacles)
    if "num_observed" in kept and changes["num_observed"] > max(obstacles, base.num_observed):
        raise ValueError(
            f"env option num_observed={changes['num_observed']} of {name!r} exceeds both its "
            f"{obstacles} obstacles and {base_name}'s {base.num_observed} slots: the slots past "
            "them would always be empty"
        )
    words = [f"{k}={_format(changes[k])}" for k in kept if k != "map_size" or ratio is None]
    if ratio is not None and "map_size" in kept:
        words.append(f"density={_format(ratio)}")
    canonical = VARIANT.join([base_name, *words])
    setting = dataclasses.replace(base, name=canonical, **{k: changes[k] for k in kept})
    _check_setting(setting)
    return setting


def variant(base: str, **options) -> str:
    """The canonical name of a variant of setting ``base`` with ``options``.

    ``variant("racecar-8", num_obstacles=32, density=1)`` is
    ``racecar-8:num_obstacles=32:density=1``. ``base`` may be a variant itself, whose
    options ``options`` then change: ``variant("racecar-8:behaviour=noisy",
    behaviour="pursuit")`` is ``racecar-8:behaviour=pursuit``.
    """
    base_name, *words = base.split(VARIANT)
    given = dict(word.partition("=")[::2] for word in words)
    if "density" in options or "map_size" in options:  # one of the two sets the map's size
        for key in ("density", "map_size"):
            given.pop(key, None)
    given |= {k: _format(v) for k, v in options.items()}
    return get_setting(VARIANT.join([base_name, *(f"{k}={v}" for k, v in given.items())])).name


def base_setting(name: str) -> str:
    """The registered setting a variant (or a setting itself) is of."""
    return name.split(VARIANT)[0]


def density(setting: EnvSetting) -> float:
    """Bodies (agent and obstacles) per unit of map area, or of volume for a 3-D robot."""
    d = ROBOTS[setting.robot].dim
    return (setting.num_obstacles + 1) / setting.map_size**2 / (setting.map_height if d == 3 else 1)


def _check_setting(setting: EnvSetting) -> None:
    where = f"env setting {setting.name!r}"
    if not setting.name or any(c.isspace() or c == "," for c in setting.name):
        raise ValueError(f"{where}: a name must be non-empty, without spaces or commas")
    if setting.behaviour not in BEHAVIOURS:
        raise ValueError(
            f"{where}: behaviour must be one of {', '.join(BEHAVIOURS)}, got {setting.behaviour!r}"
        )
    for name in ("goal_switches", "obstacle_noise", "start_separation", "clearance"):
        value = getattr(setting, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{where}: {name} must be a non-negative number, got {value!r}")
    if not isinstance(setting.observed_limit, int) or setting.observed_limit < 0:
        limit = setting.observed_limit
        raise ValueError(f"{where}: observed_limit must be a non-negative integer, got {limit!r}")
    if not 0 <= setting.pursuers <= 1:
        raise ValueError(f"{where}: pursuers must be a share in [0, 1], got {setting.pursuers!r}")
    if setting.robot not in ROBOTS:
        raise ValueError(
            f"{where}: robot {setting.robot!r} is not registered; valid: {', '.join(ROBOTS)}"
        )
    for name in ("num_obstacles", "horizon", "num_observed"):
        value = getattr(setting, name)
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{where}: {name} must be a positive integer, got {value!r}")
    for name in ("collision_radius", "success_radius", "observation_radius", "map_size"):
        value = getattr(setting, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(f"{where}: {name} must be a positive number, got {value!r}")
    if ROBOTS[setting.robot].dim == 3 and setting.map_height <= 0:
        raise ValueError(f"{where}: a 3-D robot needs a positive map_height")
    if setting.obstacle_noise > MAX_NOISE:
        raise ValueError(
            f"{where}: obstacle_noise must be at most {MAX_NOISE:g} (times the input bound), "
            f"got {setting.obstacle_noise!r}"
        )
    _check_reachable(setting)
    d, r = ROBOTS[setting.robot].dim, setting.start_separation / 2
    if (problem := memory_problem(_start_bytes(d, 1, setting.num_obstacles))) is not None:
        raise ValueError(f"{where}: one episode's start among its obstacles {problem}")
    ball = math.pi * r**2 if d == 2 else 4 / 3 * math.pi * r**3
    if (packing := density(setting) * ball) > MAX_PACKING:
        raise ValueError(
            f"{where}: the bodies' start discs would cover {packing:.0%} of the map, more "
            f"than {MAX_PACKING:.0%} (the starts could not be drawn); use a larger map"
        )


def _check_reachable(setting: EnvSetting) -> None:
    """A ValueError for start conditions no draw can meet (:func:`sample_episodes`)."""
    d = ROBOTS[setting.robot].dim
    extent = [setting.map_size, setting.map_size, setting.map_height][:d]
    # a goal is its start plus at most goal_offset per axis, inside the map
    reach = math.hypot(*(min(setting.goal_offset, e) for e in extent))
    where = f"env setting {setting.name!r}"
    for name in ("min_agent_travel", "min_obstacle_travel"):
        if (travel := getattr(setting, name)) > reach:
            raise ValueError(
                f"{where}: {name}={_format(travel)} can never be met: a goal is at most "
                f"{reach:.3g} from its start (goal_offset={_format(setting.goal_offset)} per "
                f"axis, in a map of {_format(setting.map_size)})"
            )
    floor = setting.min_agent_travel or math.hypot(*extent)
    if setting.success_radius >= floor:
        what = "min_agent_travel" if setting.min_agent_travel else "the map's diagonal"
        raise ValueError(
            f"{where}: success_radius={_format(setting.success_radius)} must be below {what} "
            f"({floor:.3g}): else an episode may start at its goal"
        )
    if setting.clearance >= (diagonal := math.hypot(*extent)):
        raise ValueError(
            f"{where}: clearance={_format(setting.clearance)} can never be met: no two goals "
            f"in the map are more than {diagonal:.3g} apart"
        )


def gym_id(name: str) -> str:
    """The gymnasium id of a setting: ``racecar-16`` is ``cbfirl/Racecar16-v0``."""
    return "cbfirl/" + "".join(part.capitalize() for part in name.split("-")) + "-v0"


def register_setting(setting: EnvSetting, *, replace: bool = False) -> EnvSetting:
    """Check a setting and register it, and its gymnasium id; returns it.

    Raises a one-line ``ValueError`` naming what is wrong, or when the name is taken by
    another setting and ``replace`` is off.
    """
    if not isinstance(setting, EnvSetting):
        raise ValueError(f"a setting must be an EnvSetting, got {type(setting).__name__}")
    if setting.name in SETTINGS and SETTINGS[setting.name] != setting and not replace:
        raise ValueError(f"an env setting named {setting.name!r} is already registered")
    if VARIANT in setting.name:
        raise ValueError(f"a setting's name may not hold {VARIANT!r} (it names variants)")
    _check_setting(setting)
    SETTINGS[setting.name] = setting
    GYM_ID[setting.name] = gym_id(setting.name)
    if GYM_ID[setting.name] not in gymnasium.registry:
        # entry points as strings, so that a spec serialises (Minari stores it with a dataset)
        gymnasium.register(
            id=GYM_ID[setting.name],
            entry_point="cbfirl.envs:GymEnv",
            vector_entry_point="cbfirl.envs:GymVectorEnv",
            kwargs={"name": setting.name},
        )
    return setting


def env_key(name: str) -> str | dict:
    """What a cache key holds of an env: a built-in setting's name, else its definition.

    A researcher's setting (or a built-in one a plugin replaced) may change between runs
    under one name, so its key content is the setting's fields, its robot's definition
    and the source of the module defining the robot.
    """
    setting = get_setting(name)
    robot, base = ROBOTS[setting.robot], base_setting(setting.name)
    shipped = SETTINGS.get(base) == _SHIPPED.get(base)
    if shipped and robot is BUILT_IN_ROBOTS.get(setting.robot):
        return setting.name  # a variant of a shipped setting is its canonical name
    module = sys.modules.get(type(robot).__module__)
    try:
        source = inspect.getsource(module) if module is not None else ""
    except (OSError, TypeError):
        source = ""
    return {
        "name": name,
        "setting": asdict(setting),
        "robot": repr(robot),
        "source": digest(source.encode()),
    }


def observe(
    system: FullSystem, setting: EnvSetting, x: torch.Tensor, sq_dist: torch.Tensor | None = None
) -> torch.Tensor:
    """Observation s [B, obs_dim] of full states x [B, nx] (see the module docstring).

    ``sq_dist`` [B, N], the squared agent-obstacle distances, saves recomputing them.
    """
    n = system.robot.readout_dim
    z = system.readouts(x)
    agent = z[..., 0, :]
    own = system.agent_error(x)
    if sq_dist is None:
        sq_dist = squared_distances(system, x)
    k = min(setting.num_observed, system.num_obstacles, setting.observed_limit or math.inf)
    nearest, order = torch.sort(sq_dist, dim=-1)
    nearest, order = nearest[..., :k], order[..., :k]
    rows = order.unsqueeze(-1).expand(*order.shape, n)
    rel = torch.gather(z[..., 1:, :], -2, rows) - agent.unsqueeze(-2)
    mask = (nearest < setting.observation_radius**2).to(x.dtype).unsqueeze(-1)
    slots = torch.cat([rel * mask, mask], dim=-1)
    if k < setting.num_observed:
        pad = slots.new_zeros(*slots.shape[:-2], setting.num_observed - k, n + 1)
        slots = torch.cat([slots, pad], dim=-2)
    return torch.cat([own, slots.flatten(-2)], dim=-1)


def squared_distances(system: FullSystem, x: torch.Tensor) -> torch.Tensor:
    """Squared distance [B, N] from the agent to every obstacle."""
    z = system.bodies(x)
    total = None
    for i in range(system.robot.dim):  # per coordinate: ~2x faster than a reduction over 2-3
        d = z[..., 1:, i] - z[..., :1, i]
        total = d * d if total is None else total + d * d
    return total


def obstacle_distances(system: FullSystem, x: torch.Tensor) -> torch.Tensor:
    """Distance [B, N] from the agent to every obstacle."""
    return squared_distances(system, x).sqrt()


MAX_REDRAWS = 1000
"""Rounds of redraws of :func:`sample_episodes` before it gives up on a setting's start
conditions: 20,000 episodes of any built-in setting took at most an eighth of it
(``docs/experiments.md``)."""


class SceneError(UsageError, ValueError):
    """Episodes a setting cannot give: start conditions no redraw meets, or too many to draw.

    Bad input, so a one-line error of every command.
    """


def _start_bytes(dim: int, episodes: int, obstacles: int) -> int:
    """The bytes :func:`sample_episodes` needs: its pairwise gaps and their vectors, float32."""
    return 4 * (dim + 2) * episodes * (obstacles + 1) ** 2


def _cannot_draw(setting: EnvSetting, short, crowded, parked, episodes: int):
    """The SceneError of start conditions that :data:`MAX_REDRAWS` rounds did not meet."""
    bodies = {
        "min_agent_travel": int(short[:, 0].sum()),
        "min_obstacle_travel": int(short[:, 1:].sum()),
        "start_separation": int(crowded.sum()),
        "clearance": int(parked.sum()),
    }
    failing = sorted((n, name) for name, n in bodies.items() if n)[::-1]  # the worst first
    words = [f"{name}={_format(getattr(setting, name))} ({n} bodies)" for n, name in failing]
    raise SceneError(
        f"env {setting.name!r}: after {MAX_REDRAWS} rounds of redraws {episodes} episodes' "
        f"starts still fail {', '.join(words)}, with goal_offset="
        f"{_format(setting.goal_offset)} in a map of {_format(setting.map_size)}: "
        "relax them or enlarge the map"
    )


def sample_episodes(
    system: FullSystem, setting: EnvSetting, num: int, generator: torch.Generator
) -> torch.Tensor:
    """Draw ``num`` initial full states [num, nx], all bodies at rest.

    As in MACBF, every body starts uniformly in the map, at least ``start_separation``
    from every other, and its goal is its start plus a uniform offset in
    [-goal_offset, goal_offset] per axis, kept inside the map. The agent travels at least
    ``min_agent_travel`` and every obstacle at least ``min_obstacle_travel``; no obstacle
    goal lies within ``clearance`` of the agent's goal (an obstacle parked there would
    make the task infeasible). Rejected bodies are redrawn until all are valid, for at
    most :data:`MAX_REDRAWS` rounds: conditions that cannot be met are a
    :class:`SceneError` naming them.
    """
    robot, n_obs = system.robot, system.num_obstacles
    L = setting.map_size
    d = robot.dim
    if (problem := memory_problem(_start_bytes(d, num, n_obs))) is not None:
        raise SceneError(
            f"env {setting.name!r}: drawing {num} episodes' starts among {n_obs} obstacles "
            f"{problem}; draw fewer episodes at once, or use fewer obstacles"
        )
    extent = torch.tensor([L, L, setting.map_height][:d])

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=generator)

    start = uniform(num, n_obs + 1, d) * extent
    goal = (start + (2 * uniform(num, n_obs + 1, d) - 1) * setting.goal_offset).clamp(
        torch.zeros(d), extent
    )
    min_travel = torch.full((n_obs + 1,), setting.min_obstacle_travel)
    min_travel[0] = setting.min_agent_travel
    earlier_or_self = torch.ones(n_obs + 1, n_obs + 1, dtype=torch.bool).triu()
    # Only episodes with a body redrawn in the last round are checked again (kept apart,
    # compacted every round): the others are valid for good. The redrawn bodies, in
    # episode-major order, are those of a check of every episode, so the draws (and the
    # episodes of a seed) do not depend on it.
    active, s, g = torch.arange(num), start, goal
    for round_ in range(MAX_REDRAWS + 1):
        # a body too close to an earlier one is redrawn (random sequential addition)
        gap = (s[:, :, None] - s[:, None, :]).norm(dim=-1)
        gap = gap.masked_fill(earlier_or_self, math.inf)
        short = (g - s).norm(dim=-1) < min_travel
        crowded = gap.min(-1).values < setting.start_separation
        # the agent's goal must stay free: no obstacle may park on it
        parked = torch.zeros_like(short)
        parked[:, 1:] = (g[:, 1:] - g[:, :1]).norm(dim=-1) < setting.clearance
        bad = short | crowded | parked
        retry = bad.any(-1)
        valid = ~retry
        start[active[valid]], goal[active[valid]] = s[valid], g[valid]
        active, s, g, bad = active[retry], s[retry], g[retry], bad[retry]
        k = int(bad.sum())
        if k == 0:
            break
        if round_ == MAX_REDRAWS:
            _cannot_draw(setting, short[retry], crowded[retry], parked[retry], len(active))
        s[bad] = uniform(k, d) * extent
        g[bad] = (s[bad] + (2 * uniform(k, d) - 1) * setting.goal_offset).clamp(
            torch.zeros(d), extent
        )

    body = torch.zeros(num, system.num_bodies, system.body_dim)
    body[..., robot.pos] = start
    body[..., robot.n :] = goal
    return body.reshape(num, system.nx)


class ObstacleMotion:
    """The obstacles' steps under a behaviour other than ``lqr-to-goal`` (the module docstring).

    Its random draws come from a generator of its own, seeded from the env's seed, and
    are the same in number at every step, so that a seed gives the same episodes.
    ``goal_switches`` [B] counts each episode's new goals.
    """

    def __init__(self, system: FullSystem, setting: EnvSetting, num_envs: int, seed: int) -> None:
        self.system, self.setting = system, setting
        robot = system.robot
        self.extent = torch.tensor([setting.map_size] * 2 + [setting.map_height])[: robot.dim]
        self.switch_probability = min(1.0, setting.goal_switches / setting.horizon)
        pursuers = max(1, round(setting.pursuers * system.num_obstacles))
        self.pursuers = pursuers if setting.pursuers > 0 else 0
        self.generator = torch.Generator()
        self.reseed(seed)
        self.goal_switches = torch.zeros(num_envs, dtype=torch.long)

    def reseed(self, seed: int) -> None:
        """Seed the draws from the env's seed (a stream apart from the episodes')."""
        self.generator.manual_seed(int(np.random.SeedSequence([seed, 1]).generate_state(1)[0]))

    def reset(self, num_envs: int) -> None:
        """Count the goal switches of new episodes from zero."""
        self.goal_switches = torch.zeros(num_envs, dtype=torch.long)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The next full state [B, nx] under the agent's inputs u [B, nu]."""
        system, setting, robot = self.system, self.setting, self.system.robot
        n, pos = robot.n, robot.pos
        z = system.bodies(x).clone()
        if setting.behaviour == "goal-switching":
            b, m = z.shape[0], system.num_obstacles
            switch = torch.rand(b, m, generator=self.generator) < self.switch_probability
            offset = 2 * torch.rand(b, m, robot.dim, generator=self.generator) - 1
            goal = (z[:, 1:, pos] + offset * setting.goal_offset).clamp(
                torch.zeros(robot.dim), self.extent
            )
            # the agent's goal stays free, as at the start (sample_episodes); a draw that
            # the map's edge clamps back onto the old goal is no switch
            switch &= (goal - z[:, :1, n:]).norm(dim=-1) >= setting.clearance
            switch &= (goal != z[:, 1:, n:]).any(-1)
            z[:, 1:, n:] = torch.where(switch[..., None], goal, z[:, 1:, n:])
            self.goal_switches += switch.sum(-1)
        elif setting.behaviour == "pursuit":
            z[:, 1 : 1 + self.pursuers, n:] = z[:, :1, pos]
        nxt = system.bodies(system.step(z.reshape(x.shape), u)).clone()
        if setting.behaviour == "pursuit":  # the pursuers' inputs within the bound
            chase = z[:, 1 : 1 + self.pursuers]
            s = chase[..., :n]
            f, g = robot.dynamics_torch(s)
            command = robot.controller_torch(s, chase[..., n:])
            command = torch.maximum(torch.minimum(command, system.u_max), system.u_min)
            rate = f + (g @ command.unsqueeze(-1)).squeeze(-1)
            nxt[:, 1 : 1 + self.pursuers, :n] = s + system.dt * rate
        elif setting.behaviour == "noisy":
            s = z[:, 1:, :n]
            _, g = robot.dynamics_torch(s)
            w = torch.randn(*s.shape[:-1], system.nu, generator=self.generator)
            w = w * setting.obstacle_noise * system.u_max
            nxt[:, 1:, :n] += system.dt * (g @ w.unsqueeze(-1)).squeeze(-1)
        return nxt.reshape(x.shape)


class BatchedEnv:
    """B episodes of one setting, simulated as one tensor.

    Parameters
    ----------
    setting
        The environment setting.
    num_envs
        Number of episodes B simulated together.
    seed
        Seed of the episode generator; :meth:`reset` draws the next B episodes from it.
        It seeds the obstacles' random behaviours too (:class:`ObstacleMotion`).
    device
        Torch device of the state.
    """

    def __init__(
        self, setting: EnvSetting, *, num_envs: int = 1, seed: int = 0, device: str = "cpu"
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        check_seed(seed)
        self.setting = setting
        self.system = make_system(setting.robot, num_obstacles=setting.num_obstacles)
        self.num_envs = num_envs
        self.device = torch.device(device)
        r = self.system.robot.readout_dim
        self.obs_dim = r + setting.num_observed * (r + 1)
        self.horizon = setting.horizon
        self._generator = torch.Generator().manual_seed(seed)
        self.motion = None
        if setting.behaviour != "lqr-to-goal":
            self.motion = ObstacleMotion(self.system, setting, num_envs, seed)
        self.state: torch.Tensor | None = None
        self.t = 0

    def __repr__(self) -> str:
        return f"BatchedEnv({self.setting.name!r}, num_envs={self.num_envs})"

    def observe(self, x: torch.Tensor, sq_dist: torch.Tensor | None = None) -> torch.Tensor:
        """Observation [B, obs_dim] of full states x [B, nx]."""
        return observe(self.system, self.setting, x, sq_dist)

    def reset(self, *, seed: int | None = None, state: torch.Tensor | None = None) -> torch.Tensor:
        """Start B new episodes and return their observations [B, obs_dim].

        ``seed`` reseeds the episode generator first; ``state`` [B, nx] starts from given
        full states instead of drawing them.
        """
        if seed is not None:
            self._generator.manual_seed(check_seed(seed))
            if self.motion is not None:
                self.motion.reseed(seed)
        if state is None:
            state = sample_episodes(self.system, self.setting, self.num_envs, self._generator)
        elif state.shape != (self.num_envs, self.system.nx):
            raise ValueError(
                f"state must have shape ({self.num_envs}, {self.system.nx}), "
                f"got {tuple(state.shape)}"
            )
        elif not bool(torch.isfinite(state).all()):
            raise ValueError("state contains NaN or infinite values")
        self.state = state.to(self.device, torch.float32)
        self.t = 0
        if self.motion is not None:
            self.motion.reset(self.num_envs)
        # a contact present at the start counts as one event, at the first step
        self._contact = torch.zeros(self.num_envs, self.system.num_obstacles, dtype=torch.bool)
        return self.observe(self.state)

    def check_action(self, action: torch.Tensor) -> torch.Tensor:
        """Validate an action batch (any real dtype, as float32) and clip it to the bounds."""
        expected = (self.num_envs, self.system.nu)
        if not isinstance(action, torch.Tensor):
            action = torch.as_tensor(np.asarray(action))
        if action.is_complex() or action.dtype == torch.bool:
            raise ValueError(f"action must be real numbers, got {action.dtype}")
        action = action.to(self.device, torch.float32)
        if tuple(action.shape) != expected:
            raise ValueError(f"action must have shape {expected}, got {tuple(action.shape)}")
        if not bool(torch.isfinite(action).all()):
            raise ValueError("action contains NaN or infinite values")
        return torch.maximum(torch.minimum(action, self.system.u_max), self.system.u_min)

    def step(self, action: torch.Tensor):
        """Apply ``action`` [B, nu] (clipped to the input bounds) for one step.

        Returns
        -------
        obs, reward, terminated, truncated, info
            ``reward`` is a reference task reward, minus the goal distance times dt
            minus one per new contact; the learners never use it. ``terminated`` is
            always False and ``truncated`` becomes True for all episodes at the horizon.
            ``info`` holds, for this step, ``collision`` (any obstacle in contact),
            ``contacts`` (contacts that began at this step), ``success`` (agent within
            the success radius of its goal).
        """
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        if self.t >= self.horizon:
            raise RuntimeError(f"episodes ended at the horizon ({self.horizon}); call reset()")
        u = self.check_action(action)
        step = self.system.step if self.motion is None else self.motion.step
        state = step(self.state, u)
        if not bool(torch.isfinite(state).all()):  # a robot's dynamics that blow up there
            raise SceneError(
                f"env {self.setting.name!r}: a step from finite states gave non-finite ones at "
                f"t = {self.t}: robot {self.setting.robot!r}'s f or g is not finite there"
            )
        self.state = state
        self.t += 1
        sq_dist = squared_distances(self.system, self.state)
        contact = sq_dist < self.setting.collision_radius**2
        new = (contact & ~self._contact).sum(-1)
        self._contact = contact
        obs = self.observe(self.state, sq_dist)
        goal_dist = obs[:, self.system.robot.pos].norm(dim=-1)  # the agent's own slot
        info = {
            "collision": contact.any(-1),
            "contacts": new,
            "success": goal_dist < self.setting.success_radius,
        }
        reward = -goal_dist * self.system.dt - new
        terminated = torch.zeros(self.num_envs, dtype=torch.bool)
        truncated = torch.full((self.num_envs,), self.t >= self.horizon)
        return obs, reward, terminated, truncated, info


def make_env(
    env: str | EnvSetting, *, num_envs: int = 1, seed: int = 0, device: str = "cpu"
) -> BatchedEnv:
    """Build the batched environment of a setting: a name of :data:`ENV_NAMES`, or one.

    A setting given as itself need not be registered (its robot must be); it is checked
    as :func:`register_setting` checks one.
    """
    if isinstance(env, EnvSetting):
        _check_setting(env)
        return BatchedEnv(env, num_envs=num_envs, seed=seed, device=device)
    return BatchedEnv(get_setting(env), num_envs=num_envs, seed=seed, device=device)


class GymEnv(gymnasium.Env):
    """One episode of a setting as a standard gymnasium environment (numpy in and out)."""

    metadata = {"render_modes": []}

    def __init__(self, name: str) -> None:
        self._env = make_env(name, num_envs=1)
        self.observation_space, self.action_space = self.spaces(self._env)

    @staticmethod
    def spaces(env: BatchedEnv) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Box]:
        """The observation and action spaces of one episode of ``env``."""
        system = env.system
        obs = gymnasium.spaces.Box(-np.inf, np.inf, shape=(env.obs_dim,), dtype=np.float32)
        act = gymnasium.spaces.Box(system.u_min.numpy(), system.u_max.numpy(), dtype=np.float32)
        return obs, act

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``seed`` makes it reproducible."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31))
        obs = self._env.reset(seed=seed)
        return obs[0].numpy(), {}

    def step(self, action):
        """Advance one step with a numpy action of shape (nu,), real numbers."""
        act = np.asarray(action)
        if act.dtype.kind not in "iuf":  # a complex part or a string would be dropped or read
            raise ValueError(f"action must be real numbers, got dtype {act.dtype}")
        if act.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {act.shape}")
        act = torch.as_tensor(act.astype(np.float32)).reshape(1, -1)
        obs, reward, terminated, truncated, info = self._env.step(act)
        info = {k: v[0].item() for k, v in info.items()}
        return obs[0].numpy(), float(reward[0]), bool(terminated[0]), bool(truncated[0]), info


_GYMNASIUM = tuple(int(p) for p in gymnasium.__version__.split(".")[:2])
# gymnasium >= 1.1 names its autoreset modes; 1.0 autoresets at the next step by default
_NEXT_STEP = getattr(getattr(gymnasium.vector, "AutoresetMode", None), "NEXT_STEP", "next_step")


class GymVectorEnv(gymnasium.vector.VectorEnv):
    """B episodes of a setting as one gymnasium vector env (numpy in and out).

    A thin layer over :class:`BatchedEnv`, so that other libraries step B episodes as one
    batch instead of B single envs. Every episode runs to the horizon (none terminates),
    so all B are truncated at the same step; by gymnasium's next-step autoreset, the step
    after that one ignores its actions and returns the first observations of B new
    episodes, with zero rewards, nothing terminated or truncated and an empty info.
    ``info`` otherwise holds per-env arrays ``collision``, ``contacts`` and ``success``;
    ``batched`` is the :class:`BatchedEnv` it steps.
    """

    metadata = {"render_modes": [], "autoreset_mode": _NEXT_STEP}

    def __init__(self, name: str, num_envs: int = 1) -> None:
        if _GYMNASIUM < (1, 0):
            raise UsageError(
                f"the vector env needs gymnasium >= 1.0 (its vector API); this is "
                f"{gymnasium.__version__}: use GymEnv, or BatchedEnv itself"
            )
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.batched = make_env(name, num_envs=int(num_envs))
        self.num_envs = int(num_envs)
        single = GymEnv.spaces(self.batched)
        self.single_observation_space, self.single_action_space = single
        self.observation_space = gymnasium.vector.utils.batch_space(single[0], num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(single[1], num_envs)
        self._ended = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start B episodes; ``seed`` makes them, and the ones after them, reproducible."""
        super().reset(seed=seed)
        self._ended = False
        return self.batched.reset(seed=self._next_seed(seed)).numpy(), {}

    def _next_seed(self, seed: int | None = None) -> int:
        return seed if seed is not None else int(self.np_random.integers(2**31))

    def step(self, actions):
        """Advance the B episodes one step with actions [B, nu] (or autoreset them)."""
        if self._ended:  # the previous step truncated every episode: start new ones
            self._ended = False
            obs = self.batched.reset(seed=self._next_seed())
            none = np.zeros(self.num_envs, dtype=bool)
            return obs.numpy(), np.zeros(self.num_envs, np.float32), none, none.copy(), {}
        actions = np.asarray(actions)
        if actions.dtype.kind not in "iuf":
            raise ValueError(f"actions must be real numbers, got dtype {actions.dtype}")
        obs, reward, terminated, truncated, info = self.batched.step(torch.as_tensor(actions))
        self._ended = bool(truncated.all())
        info = {k: v.numpy() for k, v in info.items()}
        return obs.numpy(), reward.numpy(), terminated.numpy(), truncated.numpy(), info


GYM_ID: dict[str, str] = {}
"""The gymnasium id of each registered setting (:func:`gym_id`)."""
for _setting in _SETTINGS:
    register_setting(_setting)


def _load_plugins_for_gymnasium() -> None:
    """Import ``$CBFIRL_PLUGINS`` with this module, so ``gymnasium.make`` finds their ids.

    ``gymnasium.make("cbfirl.envs:cbfirl/Bicycle8-v0")`` imports this module and looks
    the id up, with no other occasion to load a plugin. One that fails is left for the
    commands to report in their one line (their parser imports the plugins again); for
    gymnasium its ids stay unknown.
    """
    try:
        load_plugins()
    except UsageError:
        pass


_load_plugins_for_gymnasium()
