"""Env settings: the named scenes, their variants and their registry.

A setting (:class:`EnvSetting`) is a robot, its obstacles, a map and an episode; the
built-in ones are :data:`SETTINGS`, and a researcher's own is one
:func:`register_setting` call. A *variant* of a setting is named ``BASE:field=value:...``,
any field of :class:`EnvSetting` but the name and the robot, and ``density=D``: the map's
side scaled so that the bodies per unit of area (of volume, for the drone) are D times the
base's. ``racecar-8:num_obstacles=32:density=1`` is racecar-8 with 32 obstacles on a map of
its density; ``racecar-8:behaviour=pursuit`` its obstacles chasing the agent. A variant is
valid wherever a setting's name is (:func:`get_setting`), unregistered. Every registered
setting is also a gymnasium id (:func:`gym_id`), whose entry points are
:mod:`cbfirl.envs.gym`'s.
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

from cbfirl.cli import PLUGINS_VARIABLE
from cbfirl.io import digest
from cbfirl.systems import BUILT_IN_ROBOTS, ROBOTS
from solvers.config import memory_problem

GYM_ID: dict[str, str] = {}
"""The gymnasium id of each registered setting (:func:`gym_id`)."""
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
    observation: Observation = "relative"
    """What the observation holds (the package docstring): ``relative``, the agent
    relative to its goal and its K nearest obstacles relative to it, masked beyond the
    observation radius (ours); ``absolute``, the K nearest obstacles' and then the agent's
    own states as they are, no goal and no mask (the authors' ``carEnv.py``:87-88,
    117-118, 223-225)."""


Observation = Literal["relative", "absolute"]
"""The observations' names (:attr:`EnvSetting.observation`)."""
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


def format_value(value) -> str:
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
    words = [f"{k}={format_value(changes[k])}" for k in kept if k != "map_size" or ratio is None]
    if ratio is not None and "map_size" in kept:
        words.append(f"density={format_value(ratio)}")
    canonical = VARIANT.join([base_name, *words])
    setting = dataclasses.replace(base, name=canonical, **{k: changes[k] for k in kept})
    check_setting(setting)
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
    given |= {k: format_value(v) for k, v in options.items()}
    return get_setting(VARIANT.join([base_name, *(f"{k}={v}" for k, v in given.items())])).name


def base_setting(name: str) -> str:
    """The registered setting a variant (or a setting itself) is of."""
    return name.split(VARIANT)[0]


def density(setting: EnvSetting) -> float:
    """Bodies (agent and obstacles) per unit of map area, or of volume for a 3-D robot."""
    d = ROBOTS[setting.robot].dim
    return (setting.num_obstacles + 1) / setting.map_size**2 / (setting.map_height if d == 3 else 1)


def start_bytes(dim: int, episodes: int, obstacles: int) -> int:
    """The bytes drawing episodes' starts needs: their pairwise gaps and vectors, float32."""
    return 4 * (dim + 2) * episodes * (obstacles + 1) ** 2


def check_setting(setting: EnvSetting) -> None:
    """A ValueError naming what of ``setting`` no episode could have, else nothing."""
    where = f"env setting {setting.name!r}"
    if not setting.name or any(c.isspace() or c == "," for c in setting.name):
        raise ValueError(f"{where}: a name must be non-empty, without spaces or commas")
    if setting.behaviour not in BEHAVIOURS:
        raise ValueError(
            f"{where}: behaviour must be one of {', '.join(BEHAVIOURS)}, got {setting.behaviour!r}"
        )
    if setting.observation not in get_args(Observation):
        raise ValueError(f"{where}: observation must be relative or absolute, got "
                         f"{setting.observation!r}")  # fmt: skip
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
    if (problem := memory_problem(start_bytes(d, 1, setting.num_obstacles))) is not None:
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
                f"{where}: {name}={format_value(travel)} can never be met: a goal is at most "
                f"{reach:.3g} from its start (goal_offset={format_value(setting.goal_offset)} per "
                f"axis, in a map of {format_value(setting.map_size)})"
            )
    floor = setting.min_agent_travel or math.hypot(*extent)
    if setting.success_radius >= floor:
        what = "min_agent_travel" if setting.min_agent_travel else "the map's diagonal"
        raise ValueError(
            f"{where}: success_radius={format_value(setting.success_radius)} must be below {what} "
            f"({floor:.3g}): else an episode may start at its goal"
        )
    if setting.clearance >= (diagonal := math.hypot(*extent)):
        raise ValueError(
            f"{where}: clearance={format_value(setting.clearance)} can never be met: no two goals "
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
    check_setting(setting)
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




for _setting in _SETTINGS:
    register_setting(_setting)
