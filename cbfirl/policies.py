"""The policies every command and study evaluates, built from one spec string.

A spec is ``nominal`` (the LQR of :meth:`cbfirl.systems.FullSystem.nominal`), ``expert``
(:class:`cbfirl.expert.Expert`) or the path of a training run (its policy, on its mean
action). With a barrier, :func:`policy_factory` wraps the policy in the safety filter of its
config, as :mod:`solvers.filters` registers them: the QP safety filter
(:class:`solvers.qp_filter.SafetyFilter`), which is how AIRL + QP is evaluated, the
predictive safety filter (AIRL + predictive), or a researcher's own.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch

from cbfirl.barrier import Barrier
from cbfirl.checkpoints import load_policy
from cbfirl.envs import BatchedEnv, EnvSetting, base_setting, get_setting
from cbfirl.expert import Expert, ShieldConfig
from cbfirl.io import default_cache_dir
from cbfirl.nets import GaussianPolicy
from cbfirl.rollout import Policy
from solvers.config import UsageError
from solvers.filters import make_filter
from solvers.qp_filter import FilterConfig

POLICIES = ("nominal", "expert")
"""The named policies; any other spec is a training run's path."""


def observing(policy: GaussianPolicy, env: BatchedEnv, *, stochastic: bool = False) -> Policy:
    """A learned policy (on observations) as a policy on full states.

    Its mean action by default (our evaluation); ``stochastic``: sampled actions, as the
    paper's evaluation ran its policies (from torch's generator).
    """
    if policy.normalizer.mean.numel() != env.obs_dim:
        raise UsageError(
            f"a policy of {policy.normalizer.mean.numel()} observation features cannot act on "
            f"{env.setting.name}, whose observation has {env.obs_dim} (another num_observed)"
        )

    @torch.no_grad()
    def act(x: torch.Tensor) -> torch.Tensor:
        return policy.act(env.observe(x), deterministic=not stochastic)

    return act


class FilteredPolicy:
    """A policy x -> u whose inputs pass through a safety filter (QP or predictive).

    Keeps running filter statistics over every state it filters: the infeasible and the
    unsolved fraction, the mean intervention |u - u_ref| and the time per filtered state.
    """

    def __init__(self, policy, safety_filter) -> None:
        self.policy, self.filter = policy, safety_filter
        self.states = self.infeasible = self.unsolved = 0
        self.intervention = self.seconds = 0.0

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """The filtered input at full states x [B, nx]."""
        u, info = self.filter(x, self.policy(x))
        self.states += len(info["slack"])
        self.infeasible += int((~info["feasible"]).sum())
        self.unsolved += int((~info["solved"]).sum())
        self.intervention += float(info["intervention"].sum())
        self.seconds += info["lie_s"] + info["build_s"] + info["solve_s"]
        return u

    def stats(self) -> dict:
        """Totals so far: states, infeasible, unsolved, intervention (sum) and seconds."""
        return {
            "states": self.states,
            "infeasible": self.infeasible,
            "unsolved": self.unsolved,
            "intervention": self.intervention,
            "seconds": self.seconds,
        }


def check_policy(spec: str, env: str) -> None:
    """Raise a UsageError unless ``spec`` is a named policy or a training run on ``env``.

    A run may be evaluated on a variant of its setting (:mod:`cbfirl.envs`).
    """
    if spec in POLICIES:
        return
    if not Path(spec).exists():
        raise UsageError(f"unknown policy {spec!r}; valid: {', '.join(POLICIES)} or a checkpoint")
    _, policy_env = load_policy(Path(spec))
    if policy_env != base_setting(env):
        raise UsageError(f"policy {spec} was trained on {policy_env}, not {env}")
    check_observed(get_setting(policy_env), get_setting(env), f"policy {spec}")


def check_observed(trained: EnvSetting, scene: EnvSetting, what: str) -> None:
    """A UsageError where a policy trained on ``trained`` cannot observe ``scene``.

    Its input has ``num_observed`` slots; a scene of another K would hand it observations
    of another size, while ``observed_limit`` shows it fewer obstacles in the same slots.
    """
    if scene.num_observed != trained.num_observed:
        raise UsageError(
            f"{what} observes num_observed={trained.num_observed} obstacles, as {trained.name} "
            f"does; {scene.name} has {scene.num_observed}: keep num_observed="
            f"{trained.num_observed} (observed_limit=N shows it only the nearest N)"
        )


def policy_factory(
    spec: str,
    *,
    barrier: Barrier | None = None,
    filter_config: object | None = None,
    stochastic: bool = False,
    shield: ShieldConfig | None = None,
) -> Callable[[BatchedEnv], Policy]:
    """The policy of ``spec`` for any env; with a ``barrier``, behind a safety filter.

    The filter is the registered one whose config ``filter_config`` is
    (:mod:`solvers.filters`; default: the QP filter's ``FilterConfig()``). A run's
    checkpoint is read once, here; the returned function builds the policy for each batch
    of episodes from its env. ``stochastic``: a run's policy samples its actions
    (:func:`observing`). ``shield``: the expert's (default: ``ShieldConfig()``).
    """
    learned = None if spec in POLICIES else load_policy(Path(spec))[0]
    config = filter_config or FilterConfig()

    def make(env: BatchedEnv) -> Policy:
        if spec == "nominal":
            policy = env.system.nominal
        elif spec == "expert":
            policy = Expert.for_env(env, config=shield)
        else:
            policy = observing(learned, env, stochastic=stochastic)
        if barrier is None:
            return policy
        # the barrier of the run's setting, on the scene's obstacles (a variant may have more)
        return FilteredPolicy(
            policy,
            make_filter(env.system, barrier.on(env.system), config, cache_dir=default_cache_dir()),
        )

    return make
