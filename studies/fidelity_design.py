"""The fidelity study's design: the authors' choices as factors, their cells and levels.

Four factors of the CBFIRL stage (:data:`FACTORS`: the loss, the generator, behaviour
cloning, the barrier), each at ours (0) or the authors' (1), in the half fraction
:data:`CELLS` with every cell's w = 0 control; the drone's extra cells; the paper's
reductions the study is read against. :mod:`studies.fidelity` runs them,
:mod:`studies.fidelity_report` writes them.
"""

from __future__ import annotations

import itertools
from dataclasses import replace

from cbfirl.cbf_loss import (
    AUTHORS_DISCRIMINATOR,
    AUTHORS_LOOKAHEAD,
    AUTHORS_LOSS,
    AUTHORS_SCRIPTS,
    AUTHORS_TRPO,
)
from cbfirl.data import REFERENCE_RADIUS
from cbfirl.envs import get_setting
from cbfirl.train import PROFILES as TRAIN_PROFILES
from studies.profiles import StudyProfile

FACTORS = ("loss", "generator", "cloning", "barrier")
"""The factors, each at level 0 (ours) or 1 (the authors')."""
CELLS = tuple((a, b, c, a ^ b ^ c) for a, b, c in itertools.product((0, 1), repeat=3))
"""The half fraction: barrier = loss x generator x cloning (in +-1 coding, I = ABCD)."""
AUTHORS_BARRIER = {
    "variant": "positions", "dangerous_set": "contact", "hidden": (64, 128, 64),
    "loss": "authors", "weight_decay": 1e-8, "lr": 1e-4, "steps": 220, "batch_size": 50,
    "draws": "cycled", "epsilon": 2e-4, "top_k": 12,
}  # fmt: skip
"""The authors' barrier as they trained it (``train_init_CBF_NN_new``): their network and
observed set, their per-obstacle loss on their labelled contact states, Adam 1e-4 for 220
steps of 50 safe and 51 dangerous states (11 epochs of their 1024 + 1024), whatever the
profile's budget; R_obs from :func:`authors_radius`."""
AUTHORS_GENERATOR = {
    "generator": "trpo", "trpo_steps": 10, "advantages": "per-step", "policy": "gaussian",
    **AUTHORS_TRPO, **AUTHORS_DISCRIMINATOR,
}  # fmt: skip
"""The CBFIRL stage's generator as the authors' code runs it (garage's TRPO around their
loss, ``irl_trpo_comb.py``; ``CBFIRLConfig`` fields): 10 TRPO steps per iteration,
advantages centred per time step, an unbounded Gaussian policy, their TRPO
(:data:`~cbfirl.cbf_loss.AUTHORS_TRPO`: the ratio against each step's start, the line
search on fixed states, GAE 0.98, the reward g(s), the linear baseline, 10 000 steps of
50-step episodes) and their discriminator (:data:`~cbfirl.cbf_loss.AUTHORS_DISCRIMINATOR`),
with their script's entropy, epochs and KL bound per env (:func:`authors_script`). Their
look-ahead's recorded obstacles and zero-padded last step are their loss's form, so the
loss's level (:func:`cell_stage`). Their policy, a 2x32 Gaussian on the raw absolute
states without the goal (:data:`~cbfirl.cbf_loss.AUTHORS_POLICY`), is AIRL's: a cell at
this level fine-tunes AIRL runs trained with it on that observation
(:func:`studies.fidelity.generator_env`)."""
SCRIPT_ENV = "racecar-8"
"""The env whose script settings an env without one takes: the drone, for which the
authors publish none, runs their cars' (``8obs_run_trpo_cbf.sh``)."""
AUTHORS_DRAWS = {"replacement": True}
"""Their derivative loss's 32 states, drawn with replacement (``irl_npo_comb.py``); kept
out of :data:`cbfirl.cbf_loss.AUTHORS_LOSS`, whose frontier runs draw without."""
CARS_RADIUS = 1.0
"""The authors' R_obs, for their cars (collision radius 0.07)."""
PROFILES = {
    "paper": StudyProfile(seeds=12, out="."),
    "smoke": StudyProfile(
        train_profile="smoke", seeds=1, episodes=20, bootstrap=200, out="runs/fidelity-smoke"
    ),
}
"""The study's profiles. The paper profile's 12 seeds detect a 15% change of a TRPO cell
against its control at 80% power (the cross-check of issue 44: a seed-level SD of about
16 points); the committed study's 5 could not."""
ENVS = {"paper": ("racecar-8", "racecar-16", "drone-32"), "smoke": ("racecar-8",)}
"""The envs of each profile."""
LEVELS = {
    "loss": ("eq4", "authors"),
    "generator": ("ppo", "trpo"),
    "cloning": ("kept", "none"),
    "barrier": ("ours", "authors"),
    "scenarios": ("fresh", "demonstrations"),
    "r_obs": ("scaled", "1.0"),
    "lookahead": ("2", "3"),
}
"""The names of each factor's levels, ours first (then the authors' further levels)."""
EXTRA = ("scenarios", "r_obs", "lookahead")
"""The levels a cell may carry after the four factors', 0 where left out: where the
stage's training episodes start, the authors' R_obs (scaled to the env / the cars' 1.0),
and their look-ahead (two steps / three)."""
DECISIVE = ((0, 0, 0, 0), (1, 1, 1, 1))
"""Ours and the authors': the cells of the drone (its runs cost 2-3x a car's)."""
DRONE_CELLS = (*DECISIVE, (1, 1, 1, 1, 0, 1, 0), (1, 1, 1, 1, 0, 0, 1), (1, 1, 1, 1, 0, 1, 1))
"""The drone's cells: the decisive two, and the authors' at R_obs = 1.0, with a three-step
look-ahead, and both."""
POOLED = ((0, 0, 0, 0, 1), (1, 1, 1, 1, 1))
"""Ours and the authors' with the stage's training episodes drawn from the
demonstrations' scenarios, the pool that the paper's protocol evaluates on (its code)."""
FINE_TUNED = ((0, 0, 0, 0), (1, 1, 1, 1, 1))
"""The cells of the paper's design: ours, and the authors' in every respect."""
FRACTION_ENVS = ("racecar-8", "racecar-16")
"""The envs that run the whole half fraction; any other runs the decisive cells."""
DESIGN_ENVS = ("racecar-8",)
"""The env that also runs the pooled cells and the paper's design (fine-tunes of one AIRL
checkpoint). There they moved the estimates by a few points (``results/fidelity.md``); on
the other envs they would add a third to the study's runs."""
PAPER = {"racecar-8": -0.155, "racecar-16": -0.20, "drone-32": -0.49}
"""The paper's reductions of collisions per episode, CBFIRL against AIRL (its Table 1)."""
DECISION = {"env": "racecar-8", "reduction": 0.15, "success": 0.05}
"""Issue 11's rule: a cell that cuts collisions by 15% against its control on racecar-8
(validation, our protocol) with success within 0.05 of its control's and of AIRL's (a cell
whose training on alone loses success is no replacement) replaces our CBFIRL."""
PROTOCOLS = ("ours", "paper")
VALIDATION, REPORTED = 1, 0
"""Evaluation seeds: settings are chosen on 1, the tables report 0."""


def authors_script(env: str) -> dict:
    """The stage's settings the authors' shell script passes on ``env``.

    w, entropy, epochs and KL bound (:data:`cbfirl.cbf_loss.AUTHORS_SCRIPTS`);
    :data:`SCRIPT_ENV`'s where the env has no script.
    """
    return AUTHORS_SCRIPTS.get(env, AUTHORS_SCRIPTS[SCRIPT_ENV])


def cell_stage(train, cell: tuple[int, ...], env: str, *, control: bool = False):
    """The CBFIRL stage of a cell on ``env``, from the training profile ``train``'s.

    The authors' loss takes their look-ahead (:data:`~cbfirl.cbf_loss.AUTHORS_LOOKAHEAD`)
    and their script's w on the env; their generator the script's other settings
    (:func:`authors_script`), its epochs and batch scaled by the profile's budget against
    the paper profile's (the paper profile: theirs as they are; the smoke profile stays
    small). Equation 4 averages over the states of one update: a PPO
    minibatch (AIRL's), and as many drawn from TRPO's whole batch, so that the generator
    does not change how many states the loss sees (and a TRPO step's line search stays
    cheap); a ``control``, at w = 0, computes no loss and draws none.
    """
    loss, generator, cloning, _, pool, _, lookahead = levels(cell)
    script = authors_script(env)
    stage = train.cbfirl
    if loss:
        stage = replace(stage, **(AUTHORS_LOSS | AUTHORS_DRAWS | AUTHORS_LOOKAHEAD
                                  | {"weight": script["weight"]}))  # fmt: skip
    if generator:
        paper = TRAIN_PROFILES["paper"]
        epochs = script["iterations"] * train.cbfirl.iterations / paper.cbfirl.iterations
        batch = (AUTHORS_GENERATOR["steps_per_iteration"] * train.airl.steps_per_iteration
                 / paper.airl.steps_per_iteration)  # fmt: skip
        stage = replace(stage, **(AUTHORS_GENERATOR | {
            "entropy_coef": script["entropy_coef"], "max_kl": script["max_kl"],
            "iterations": max(1, round(epochs)),
            "steps_per_iteration": max(AUTHORS_GENERATOR["train_horizon"], round(batch)),
        }))  # fmt: skip
        if not loss and not control:
            stage = replace(stage, states=train.airl.minibatch)
    if cloning:
        stage = replace(stage, bc_coef=0.0)
    if pool:
        stage = replace(stage, scenarios="demonstrations")
    if lookahead:
        stage = replace(stage, lookahead=3)
    return stage


def levels(cell: tuple[int, ...]) -> tuple[int, ...]:
    """A cell's levels: the four factors', then :data:`EXTRA`'s (0 where left out)."""
    return (*cell, *(0,) * (len(FACTORS) + len(EXTRA) - len(cell)))


def authors_barrier(base, env: str, level: int):
    """The authors' barrier config on ``env`` at R_obs level ``level``, from ``base``."""
    return replace(base, **AUTHORS_BARRIER, observation_radius=authors_radius(env, level))


def authors_radius(env: str, level: int) -> float:
    """The authors' R_obs on ``env``.

    Level 0: theirs scaled by the env's collision radius over the cars' (1.0 on the cars,
    8.6 on the drone, whose collision radius is 0.6); level 1: their 1.0 as it is.
    """
    if level:
        return CARS_RADIUS
    return CARS_RADIUS * get_setting(env).collision_radius / REFERENCE_RADIUS


def control_of(cell: tuple[int, ...]) -> tuple[int, ...]:
    """The cell whose stage at w = 0 is a cell's control: its generator, cloning, scenarios.

    At w = 0 neither the loss nor the barrier acts, so two cells may share one control.
    """
    _, generator, cloning, _, pool, *_ = levels(cell)
    return (0, generator, cloning, 0, pool) if pool else (0, generator, cloning, 0)


def cell_name(cell: tuple[int, ...]) -> str:
    """``loss=authors generator=ppo ...``: the cell's levels, for tables."""
    names = [f"{f}={LEVELS[f][v]}" for f, v in zip(FACTORS, cell[: len(FACTORS)], strict=True)]
    extra = levels(cell)[len(FACTORS) :]
    names += [f"{f}={LEVELS[f][1]}" for f, v in zip(EXTRA, extra, strict=True) if v]
    return " ".join(names)


def cells_of(env: str) -> tuple[tuple[int, ...], ...]:
    """The cells an env runs: the half fraction (and the pooled two), or the drone's."""
    if env not in FRACTION_ENVS:
        return DRONE_CELLS
    return CELLS + POOLED if env in DESIGN_ENVS else CELLS


