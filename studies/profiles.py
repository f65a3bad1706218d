"""The study profiles: the budgets and settings a study runs on, by name.

A profile names a training profile of :mod:`cbfirl.train` (the budgets of the data, the
barrier, AIRL and CBFIRL), the seeds, the evaluation episodes and the safety filters of
the filtered methods. ``paper`` is what the committed results ran on; ``smoke`` runs
every node on tiny budgets in a minute or two, for tests and a first look.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from cbfirl.train import PROFILES as TRAIN_PROFILES
from solvers.config import ConfigError, require
from solvers.predictive_filter import PredictiveConfig
from solvers.qp_filter import FilterConfig

ROOT = Path(__file__).resolve().parents[1]
"""The repository root: the default output folder of the paper profile."""
MAX_SEEDS = 10_000
"""The most seeds one study takes (each is a full set of training runs)."""


@dataclass(frozen=True)
class StudyProfile:
    """Budgets and settings of one study profile."""

    train_profile: str = "paper"
    """Profile of ``cbfirl.train`` (AIRL, CBFIRL, barrier and data budgets)."""
    seeds: int = 10
    """Training seeds 1..seeds."""
    episodes: int = 100
    """Evaluation episodes per run, shared by every method."""
    eval_seed: int = 0
    """Seed of the evaluation episodes (training episodes never use it)."""
    report_episodes: int | None = None
    """Episodes of the reported numbers where not ``episodes``: each training run evaluated
    again on them (an evaluation node: its training and key unchanged) and each filtered
    method on them; None: the runs' own. The scenarios' share of an interval falls as one
    over their number (``studies.stats``)."""
    filter: FilterConfig = field(default_factory=FilterConfig)
    """The QP filter of AIRL + QP (and of CBFIRL + QP, and in AIRL + QP-loop's loop)."""
    predictive: PredictiveConfig = field(default_factory=PredictiveConfig)
    """The predictive safety filter of AIRL + predictive."""
    bootstrap: int = 2000
    """Bootstrap resamples of the confidence-interval table."""
    out: str = "."
    """Default output folder (relative to the repository root)."""

    def __post_init__(self) -> None:
        if self.train_profile not in TRAIN_PROFILES:
            raise ConfigError(
                "train_profile",
                f"must be one of {', '.join(TRAIN_PROFILES)}, got {self.train_profile!r}",
            )
        require(self, positive=("seeds", "episodes", "bootstrap"), seeds=("eval_seed",))
        if self.report_episodes is not None and self.report_episodes < 1:
            raise ConfigError("report_episodes", f"must be positive, got {self.report_episodes}")
        if self.seeds > MAX_SEEDS:
            raise ConfigError("seeds", f"must be at most {MAX_SEEDS}, got {self.seeds}")


SMOKE_PREDICTIVE = PredictiveConfig(horizon=5)
"""The smoke profiles' predictive filter: half the horizon, about half the time of a
state, where the weak smoke policies keep it planning on most states."""


def smoke_profile(study: str) -> StudyProfile:
    """A study's smoke profile, written under ``runs/STUDY-smoke``.

    The smoke training budgets, one seed, 20 episodes, the smoke predictive filter.
    """
    return StudyProfile(train_profile="smoke", seeds=1, episodes=20, predictive=SMOKE_PREDICTIVE,
                        bootstrap=200, out=f"runs/{study}-smoke")  # fmt: skip


PROFILES = {"paper": StudyProfile(report_episodes=500), "smoke": smoke_profile("ablation")}
"""The ablation's profiles (``studies.fidelity`` and ``studies.frontier`` have their own).

The paper's reports on 500 scenarios: on 100, shared by every run, the scenarios' draw
was the larger part of a paired difference's interval (``docs/experiments.md``)."""


def reported_episodes(profile: StudyProfile) -> int:
    """The episodes a study reports on: ``report_episodes`` where set, else the runs' own."""
    return profile.episodes if profile.report_episodes is None else profile.report_episodes
