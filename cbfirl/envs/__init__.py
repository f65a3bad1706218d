"""Batched moving-obstacle environments: one agent crosses the map while N obstacles move.

Three modules: the settings and their variants (:mod:`cbfirl.envs.settings`), the batched
env (:mod:`cbfirl.envs.batched`), its gymnasium adapters (:mod:`cbfirl.envs.gym`); their
public names are this package's.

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
slots, when N < K or beyond ``observed_limit``, are zero with m_k = 0). A setting's
``observation = absolute`` gives the authors' instead: the min(K, N) nearest obstacles'
states, nearest first, then the agent's, as they are (no goal, no mask).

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

from cbfirl.cli import load_plugins
from cbfirl.envs.batched import (
    MAX_REDRAWS,
    BatchedEnv,
    ObstacleMotion,
    SceneError,
    make_env,
    observe,
    obstacle_distances,
    sample_episodes,
    squared_distances,
)
from cbfirl.envs.gym import GymEnv, GymVectorEnv
from cbfirl.envs.settings import (
    BEHAVIOURS,
    BUILT_IN,
    ENV_NAMES,
    GYM_ID,
    MAX_NOISE,
    MAX_PACKING,
    PAPER_ENVS,
    SETTINGS,
    VARIANT,
    Behaviour,
    EnvSetting,
    base_setting,
    density,
    env_key,
    get_setting,
    gym_id,
    register_setting,
    variant,
)
from solvers.config import UsageError

__all__ = [
    "BEHAVIOURS", "BUILT_IN", "ENV_NAMES", "GYM_ID", "MAX_NOISE", "MAX_PACKING", "MAX_REDRAWS",
    "PAPER_ENVS", "SETTINGS", "VARIANT", "BatchedEnv", "Behaviour", "EnvSetting", "GymEnv",
    "GymVectorEnv", "ObstacleMotion", "SceneError", "base_setting", "density", "env_key",
    "get_setting", "gym_id", "make_env", "observe", "obstacle_distances", "register_setting",
    "sample_episodes", "squared_distances", "variant",
]  # fmt: skip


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
