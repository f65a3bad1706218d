r"""Why our CBFIRL's reductions differ from the paper's: the authors' choices, one by one.

Four two-level factors of the CBFIRL stage, each our choice against the one in the
authors' public code (YY-GX/CBFIRL at 16e85a1):

- ``loss``: equation 4 at w = 1 (ours) / their look-ahead form at w = 1000 over 32
  random states per update, drawn with replacement (theirs:
  :func:`cbfirl.cbf_loss.authors_penalties`);
- ``generator``: PPO (ours) / TRPO as garage ran it (:data:`AUTHORS_GENERATOR`): 10 steps
  per iteration in a KL bound of 0.01, entropy 0.01, advantages centred per time step, the
  line search's draws redrawn, an unbounded Gaussian policy;
- ``cloning``: the stage keeps AIRL's behaviour-cloning term (ours) / none (theirs);
- ``barrier``: ours / theirs as they trained it (:data:`AUTHORS_BARRIER`: positions only,
  zero beyond the observation radius R_obs, the minimum over the 12 nearest, 64-128-64,
  their per-obstacle loss on their all-contact dangerous set, their optimiser and steps).

The cells are the half fraction 2^(4-1) with barrier = loss x generator x cloning
(resolution IV: no main effect is confounded with a two-factor interaction), 8 cells, on
racecar-8 and racecar-16; on drone-32 the decisive two, ours and the authors' (every
factor at their level), and the authors' at two further levels (:data:`DRONE_CELLS`):
R_obs as the cars' 1.0 rather than scaled to the drone's collision radius (``r_obs``), and
a three-step look-ahead rather than their two (``lookahead``: with positions alone the two
steps reach only the drone's vertical input, three reach every input). Every cell starts
from each seed's AIRL run (the ablation's own, from the shared cache) and has its control
beside it: the same stage at w = 0, so that its effect is told apart from that of training
on (at w = 0 neither the loss nor the barrier acts, so the cells that share a generator
and a cloning level share one control). On racecar-8, ours and the authors' cell also run
with the stage's training episodes drawn from the demonstrations' scenarios, the pool the
paper's protocol evaluates on (:data:`POOLED`), and beside this paired design runs the
paper's: ours and the authors' cell in every respect as fine-tunes of ONE AIRL checkpoint
(the first seed's), one per seed, compared with the independent AIRL runs and no control.
Every run is evaluated on the validation episodes (evaluation seed 1, where settings are
chosen) and the reported ones (seed 0), by our protocol and by the paper's
(:mod:`cbfirl.rollout`).

The effect of a cell is its collisions per episode relative to its control's, and to
AIRL's; the main effect of a factor is the mean effect of the cells at the authors'
level minus that at ours, with a 95% bootstrap interval over seeds. The paper's design
is read as the fine-tunes' mean against the AIRL runs' mean (the paper's arithmetic),
split into the luck of the checkpoint (its own collisions against the AIRL mean) and
what the fine-tuning adds.

    python -m studies.fidelity --profile smoke     # racecar-8, 1 seed, tiny budgets
    python -m studies.fidelity                     # racecar-8/16 and drone-32, 5 seeds

Outputs (under ``--out``): ``results/fidelity.{csv,json,md}``, ``paper/tables/fidelity.tex``.
"""

from __future__ import annotations

import itertools
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, fields, replace

import numpy as np
import pandas as pd

from cbfirl.cbf_loss import AUTHORS_LOSS
from cbfirl.data import REFERENCE_RADIUS
from cbfirl.envs import get_setting
from cbfirl.io import write_text_atomic
from cbfirl.train import PROFILES as TRAIN_PROFILES
from studies.command import every_node, own_study_main, run_own_study
from studies.nodes import (
    BarrierSpec,
    airl_node,
    barrier_node,
    data_node,
    evaluation_node,
    run_evaluation,
    stage_node,
)
from studies.profiles import StudyProfile
from studies.report import provenance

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
    "generator": "trpo", "trpo_steps": 10, "entropy_coef": 0.01, "advantages": "per-step",
    "line_search": "redrawn", "policy": "gaussian",
}  # fmt: skip
"""The CBFIRL stage's generator as the authors' code runs it (garage's TRPO,
``irl_trpo_comb.py``): ``CBFIRLConfig`` fields."""
AUTHORS_DRAWS = {"replacement": True}
"""Their derivative loss's 32 states, drawn with replacement (``irl_npo_comb.py``); kept
out of :data:`cbfirl.cbf_loss.AUTHORS_LOSS`, whose frontier runs draw without."""
CARS_RADIUS = 1.0
"""The authors' R_obs, for their cars (collision radius 0.07)."""
PROFILES = {
    "paper": StudyProfile(seeds=5, out="."),
    "smoke": StudyProfile(
        train_profile="smoke", seeds=1, episodes=20, bootstrap=200, out="runs/fidelity-smoke"
    ),
}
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


def cell_stage(base, cell: tuple[int, ...], minibatch: int | None = None):
    """The CBFIRL stage of a cell, from the profile's stage ``base``.

    Equation 4 averages over the states of one update: a PPO minibatch (``minibatch``,
    AIRL's), and as many drawn from TRPO's whole batch, so that the generator does not
    change how many states the loss sees (and a TRPO step's line search stays cheap).
    None: no draw (a control, at w = 0, computes no loss).
    """
    loss, generator, cloning, _, pool, _, lookahead = levels(cell)
    stage = base
    if loss:
        stage = replace(stage, **AUTHORS_LOSS, **AUTHORS_DRAWS)
    if generator:
        stage = replace(stage, **AUTHORS_GENERATOR)
        if not loss and minibatch is not None:
            stage = replace(stage, states=minibatch)
    if cloning:
        stage = replace(stage, bc_coef=0.0)
    if pool:
        stage = replace(stage, scenarios="demonstrations")
    if lookahead:
        stage = replace(stage, lookahead=3)
    return stage


def levels(cell: tuple[int, ...]) -> tuple[int, ...]:
    """A cell's seven levels: the four factors', then :data:`EXTRA`'s (0 where left out)."""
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


def build_nodes(profile: StudyProfile, envs: list[str], seeds: list[int]) -> tuple[list, list]:
    """The study's nodes, and its evaluations as rows.

    A row is (env, cell, role, seed, protocol, evaluation seed, node), role ``airl``,
    ``cbfirl``, ``control`` or ``finetune`` (the paper's design: the stage of seed
    ``seed`` on the first seed's AIRL run). The default cell (all ours), its control and
    every AIRL run are the ablation's own nodes (same keys), so a finished ablation is
    reused.
    """
    train = TRAIN_PROFILES[profile.train_profile]
    evaluation = run_evaluation(profile)
    nodes, rows = [], []
    for env in envs:
        data = data_node(profile, env)
        radii = sorted({levels(cell)[5] for cell in cells_of(env) if cell[3]})
        theirs = {level: authors_barrier(train.barrier, env, level) for level in radii}
        barriers = {(0, 0): barrier_node(data, train.barrier)}
        barriers |= {(1, level): barrier_node(data, config) for level, config in theirs.items()}
        nodes += [data, *barriers.values()]

        def stage(cell, seed, airl, barriers=barriers, theirs=theirs):
            which = (cell[3], levels(cell)[5] if cell[3] else 0)
            own = theirs[which[1]] if cell[3] else None  # a barrier other than the profile's
            cbfirl = cell_stage(train.cbfirl, cell, train.airl.minibatch)
            return stage_node(
                evaluation, cbfirl, airl, barriers[which], seed=seed, barrier_config=own
            )

        airls = {seed: airl_node(evaluation, train.airl, data, seed) for seed in seeds}
        runs = []
        for seed, airl in airls.items():
            runs.append(((), "airl", seed, airl))
            for cell in cells_of(env):
                control = replace(cell_stage(train.cbfirl, control_of(cell)), weight=0.0)
                control = stage_node(evaluation, control, airl, barriers[0, 0])
                runs += [(cell, "cbfirl", seed, stage(cell, seed, airl))]
                runs += [(cell, "control", seed, control)]
            if env in DESIGN_ENVS:
                runs += [(c, "finetune", seed, stage(c, seed, airls[seeds[0]])) for c in FINE_TUNED]
        nodes += [run for *_, run in runs]
        for (cell, role, seed, run), protocol, eval_seed in itertools.product(
            runs, PROTOCOLS, (VALIDATION, REPORTED)
        ):
            ev = evaluation_node(run, profile, protocol=protocol, eval_seed=eval_seed)
            nodes.append(ev)
            rows.append((env, cell, role, seed, protocol, eval_seed, ev))
    return list(dict.fromkeys(nodes)), rows  # each node once (Node equality is by key)


def frame(rows, results) -> pd.DataFrame:
    """One row per evaluation: env, cell, role, seed, protocol, eval seed, metrics."""
    return pd.DataFrame(
        [
            {
                "env": env,
                "cell": cell_name(cell) if cell else "airl",
                "role": role,
                "seed": seed,
                "protocol": protocol,
                "eval_seed": eval_seed,
                "success_rate": results[ev]["success_rate"],
                "collisions_per_episode": results[ev]["collisions_per_episode"],
                "paper_collisions_per_episode": results[ev]["paper_collisions_per_episode"],
                **dict(zip((*FACTORS, *EXTRA), levels(cell) if cell else (-1,) * 7, strict=True)),
            }
            for env, cell, role, seed, protocol, eval_seed, ev in rows
        ]
    )


METRIC = {"ours": "collisions_per_episode", "paper": "paper_collisions_per_episode"}
"""The collision count of each protocol: our onsets per obstacle, the paper's events."""


def effects(df: pd.DataFrame, resamples: int) -> pd.DataFrame:
    """Each cell's change against its control and AIRL, and each factor's main effect.

    Per env, protocol and evaluation seed; intervals are bootstraps over seeds. Main
    effects only where the env ran the whole fraction.
    """
    out = []
    for (env, protocol, eval_seed), g in df.groupby(["env", "protocol", "eval_seed"], sort=True):
        col = METRIC[protocol]
        airl = g[g.role == "airl"].set_index("seed")[col]
        airl_success = g[g.role == "airl"].success_rate.mean()
        runs = g[g.role == "cbfirl"].set_index(["cell", "seed"])
        controls = g[g.role == "control"].set_index(["cell", "seed"])
        change = (runs[col] / controls[col] - 1).rename("vs_control")
        vs_airl = runs[col] / airl.reindex(runs.index.get_level_values("seed")).values - 1
        cells = runs.assign(
            vs_control=change, vs_airl=vs_airl.values, control_success=controls.success_rate
        ).reset_index()
        for cell, c in cells.groupby("cell", sort=True):
            out.append({
                "env": env, "protocol": protocol, "eval_seed": eval_seed, "row": cell,
                "success_rate": c.success_rate.mean(), "collisions": c[col].mean(),
                "control_success": c.control_success.mean(), "airl_success": airl_success,
                "vs_control": c.vs_control.mean(), "vs_airl": c.vs_airl.mean(),
                **_interval(c.vs_control.to_numpy(), resamples),
                **_interval(c.vs_airl.to_numpy(), resamples, "airl_"),
            })  # fmt: skip
        cells = cells[(cells[list(EXTRA)] == 0).all(axis=1)]  # the fraction's cells
        if cells.cell.nunique() < len(CELLS):
            continue
        for f in FACTORS:
            per_seed = cells.groupby(["seed", f]).vs_control.mean().unstack(f)
            diff = (per_seed[1] - per_seed[0]).to_numpy()
            out.append({
                "env": env, "protocol": protocol, "eval_seed": eval_seed,
                "row": f"main effect of {f}", "vs_control": float(diff.mean()),
                **_interval(diff, resamples),
            })  # fmt: skip
    return pd.DataFrame(out).reindex(columns=EFFECT_COLUMNS)


EFFECT_COLUMNS = (
    "env", "protocol", "eval_seed", "row", "success_rate", "collisions", "control_success",
    "airl_success", "vs_control", "lo", "hi", "vs_airl", "airl_lo", "airl_hi",
)  # fmt: skip


def paper_design(df: pd.DataFrame, resamples: int) -> pd.DataFrame:
    r"""The paper's arithmetic on our runs: one checkpoint's fine-tunes against AIRL.

    ``design_vs_airl`` = mean(fine-tunes) / mean(AIRL runs) - 1, the paper's reduction,
    with a 95% bootstrap interval resampling both rows' seeds; it splits into
    ``checkpoint_luck`` = c_1 / mean(AIRL) - 1 (c_1: the collisions of the checkpoint
    itself) and ``finetune_vs_checkpoint`` = mean(fine-tunes) / c_1 - 1. Every env also
    gets ``one_per_checkpoint_lo/hi``: the least and the most that the paper's arithmetic
    shows with one paired run of the cell per checkpoint, c_k^cell / mean(AIRL) - 1.
    """
    out = []
    for (env, protocol, eval_seed), g in df.groupby(["env", "protocol", "eval_seed"], sort=True):
        col = METRIC[protocol]
        airl = g[g.role == "airl"].set_index("seed")[col].sort_index()
        for cell in dict.fromkeys(DECISIVE + POOLED):
            name = cell_name(cell)
            paired = g[(g.role == "cbfirl") & (g.cell == name)][col].to_numpy()
            if not len(paired):
                continue
            row = {"env": env, "protocol": protocol, "eval_seed": eval_seed, "row": name}
            row["one_per_checkpoint_lo"] = float(paired.min() / airl.mean() - 1)
            row["one_per_checkpoint_hi"] = float(paired.max() / airl.mean() - 1)
            tunes = g[(g.role == "finetune") & (g.cell == name)][col].to_numpy()
            if len(tunes):
                checkpoint = airl.iloc[0]
                row["design_vs_airl"] = float(tunes.mean() / airl.mean() - 1)
                row.update(_ratio_interval(tunes, airl.to_numpy(), resamples))
                row["checkpoint_luck"] = float(checkpoint / airl.mean() - 1)
                row["finetune_vs_checkpoint"] = float(tunes.mean() / checkpoint - 1)
            out.append(row)
    return pd.DataFrame(out).reindex(columns=DESIGN_COLUMNS)


DESIGN_COLUMNS = (
    "env", "protocol", "eval_seed", "row", "design_vs_airl", "lo", "hi", "checkpoint_luck",
    "finetune_vs_checkpoint", "one_per_checkpoint_lo", "one_per_checkpoint_hi",
)  # fmt: skip


def decision(eff: pd.DataFrame) -> dict:
    """Issue 11's rule (:data:`DECISION`) on the validation episodes, our protocol."""
    cells = eff[
        (eff.env == DECISION["env"]) & (eff.protocol == "ours") & (eff.eval_seed == VALIDATION)
        & eff.control_success.notna()
    ]  # fmt: skip
    passing = cells[
        (cells.vs_control <= -DECISION["reduction"])
        & ((cells.success_rate - cells.control_success).abs() <= DECISION["success"])
        & ((cells.success_rate - cells.airl_success).abs() <= DECISION["success"])
    ]
    best = passing.sort_values("vs_control").row.iloc[0] if len(passing) else None
    return {
        **DECISION,
        "evaluated": bool(len(cells)),
        "passing": passing.row.tolist(),
        "replaces_our_cbfirl": best,
    }


def _interval(values: np.ndarray, resamples: int, prefix: str = "") -> dict:
    """95% percentile bootstrap over seeds of the mean of ``values``."""
    seeds = np.asarray(values, dtype=float).reshape(-1)
    if len(seeds) < 2:
        return {f"{prefix}lo": np.nan, f"{prefix}hi": np.nan}
    rng = np.random.default_rng(0)
    means = seeds[rng.integers(len(seeds), size=(resamples, len(seeds)))].mean(axis=1)
    lo, hi = np.quantile(means, [0.025, 0.975])
    return {f"{prefix}lo": float(lo), f"{prefix}hi": float(hi)}


def _ratio_interval(a: np.ndarray, b: np.ndarray, resamples: int) -> dict:
    """95% bootstrap of mean(a) / mean(b) - 1, resampling the two samples independently."""
    if len(a) < 2 or len(b) < 2:
        return {"lo": np.nan, "hi": np.nan}
    rng = np.random.default_rng(0)
    ma = a[rng.integers(len(a), size=(resamples, len(a)))].mean(axis=1)
    mb = b[rng.integers(len(b), size=(resamples, len(b)))].mean(axis=1)
    lo, hi = np.quantile(ma / mb - 1, [0.025, 0.975])
    return {"lo": float(lo), "hi": float(hi)}


def _ci(lo: float, hi: float) -> str:
    return "" if np.isnan(lo) else f" [{lo:+.1%}, {hi:+.1%}]"


OURS, THEIRS, THEIRS_POOLED = (0, 0, 0, 0), (1, 1, 1, 1), (1, 1, 1, 1, 1)
THEIRS_CARS_RADIUS, THEIRS_THREE_STEPS, THEIRS_BOTH = DRONE_CELLS[2:]
ESTIMATES = (
    ("ours (paired) vs AIRL", "cell", OURS, "vs_airl"),
    ("ours vs its w=0 control", "cell", OURS, "vs_control"),
    ("the authors' cell (paired) vs AIRL", "cell", THEIRS, "vs_airl"),
    ("the authors' cell vs its w=0 control", "cell", THEIRS, "vs_control"),
    ("the authors' cell trained on the demonstrations' scenarios vs AIRL", "cell",
     THEIRS_POOLED, "vs_airl"),
    ("the same vs its w=0 control (trained on them too)", "cell", THEIRS_POOLED, "vs_control"),
    ("the authors' cell at R_obs = 1.0 (the cars') vs AIRL", "cell", THEIRS_CARS_RADIUS,
     "vs_airl"),
    ("the same vs its w=0 control", "cell", THEIRS_CARS_RADIUS, "vs_control"),
    ("the authors' cell with a three-step look-ahead vs AIRL", "cell", THEIRS_THREE_STEPS,
     "vs_airl"),
    ("the same vs its w=0 control", "cell", THEIRS_THREE_STEPS, "vs_control"),
    ("the authors' cell at R_obs = 1.0 with three steps vs AIRL", "cell", THEIRS_BOTH,
     "vs_airl"),
    ("the same vs its w=0 control", "cell", THEIRS_BOTH, "vs_control"),
    ("paper's design: that cell, fine-tunes of AIRL seed 1 vs AIRL", "design", THEIRS_POOLED,
     "design_vs_airl"),
    ("paper's design: ours, fine-tunes of AIRL seed 1 vs AIRL", "design", OURS,
     "design_vs_airl"),
    ("of which the checkpoint's luck (AIRL seed 1 vs AIRL)", "design", OURS, "checkpoint_luck"),
    ("the authors' cell, one fine-tune per checkpoint vs AIRL: range", "design", THEIRS,
     "one_per_checkpoint"),
    ("the same trained on the demonstrations' scenarios: range", "design", THEIRS_POOLED,
     "one_per_checkpoint"),
)  # fmt: skip
"""The estimates of the paper's reduction: label, table, decisive cell, column."""
BOUNDS = {"vs_airl": ("airl_lo", "airl_hi"), "vs_control": ("lo", "hi"),
          "design_vs_airl": ("lo", "hi")}  # fmt: skip
"""The 95% interval of each estimate that has one."""


def estimate(table: pd.DataFrame, env: str, protocol: str, row: str, what: str):
    """One estimate on the reported episodes as text, and its interval (or None)."""
    r = table[(table.env == env) & (table.protocol == protocol) & (table.eval_seed == REPORTED)]
    r = r[r.row == row]
    if what == "one_per_checkpoint":
        if not len(r):
            return "", None
        lo, hi = r.iloc[0].one_per_checkpoint_lo, r.iloc[0].one_per_checkpoint_hi
        return f"{lo:+.1%} to {hi:+.1%}", None
    if not len(r) or np.isnan(r.iloc[0][what]):
        return "", None
    r = r.iloc[0]
    if what not in BOUNDS:
        return f"{r[what]:+.1%}", None
    lo, hi = (r[b] for b in BOUNDS[what])
    return f"{r[what]:+.1%}{_ci(lo, hi)}", (lo, hi)


def reductions(eff: pd.DataFrame, design: pd.DataFrame) -> list[str]:
    """Markdown: each env's estimates of the paper's reduction, reported seed, both protocols.

    An estimate reaches the paper's figure when its 95% interval holds it or lies below it.
    """
    lines = ["## The paper's reductions", ""]
    lines += [
        "Each estimate of the paper's reduction of collisions per episode (its Table 1) on the",
        "reported episodes. *reaches* marks an estimate whose 95% interval holds the paper's",
        "figure or lies below it.",
        "",
    ]
    tables = {"cell": eff, "design": design}
    for env in sorted(set(eff.env)):
        paper = PAPER.get(env, np.nan)
        lines += [f"### {env}: the paper reports {paper:+.1%}", ""]
        lines += ["| estimate | our protocol | paper's protocol |", "| --- | --- | --- |"]
        reached = []
        for label, table, cell, what in ESTIMATES:
            texts = []
            for protocol in PROTOCOLS:
                text, ci = estimate(tables[table], env, protocol, cell_name(cell), what)
                if ci is not None and not np.isnan(ci[0]) and ci[0] <= paper:
                    text += " *reaches*"
                    reached.append(f"{label} ({protocol} protocol)")
                texts.append(text)
            if any(texts):
                lines.append(f"| {label} | {texts[0]} | {texts[1]} |")
        lines += ["", f"Reached by: {'; '.join(reached)}." if reached else "Reached by none.", ""]
    return lines


def deviations(train, envs: list[str]) -> list[tuple[str, str, str]]:
    """Every setting in which the authors' cell differs from ours: (setting, ours, theirs).

    Read off the two cells' configs: the generator as the stage runs it (AIRL's config
    with the stage's overrides), the stage's own fields and the barrier's (R_obs per env).
    """
    ours, theirs = (cell_stage(train.cbfirl, c, train.airl.minibatch) for c in (OURS, THEIRS))
    generators = (asdict(c.stage_airl(train.airl)) for c in (ours, theirs))
    overridden = {f.name for f in fields(train.airl)}
    stages = ({k: v for k, v in asdict(c).items() if k not in overridden} for c in (ours, theirs))
    radii = {env: authors_radius(env, 0) for env in envs}
    barriers = (asdict(train.barrier), asdict(authors_barrier(train.barrier, envs[0], 0)))
    rows = []
    for prefix, (a, b) in (("training", generators), ("stage", stages), ("barrier", barriers)):
        rows += [(f"{prefix}.{k}", _setting(a[k]), _setting(b[k])) for k in a if a[k] != b[k]]
    radius = ", ".join(f"{r:.3g} ({env})" for env, r in radii.items())
    rows = [r for r in rows if r[0] != "barrier.observation_radius"]  # per env, below
    rows.append(("barrier.observation_radius", _setting(train.barrier.observation_radius), radius))
    return rows


def _setting(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, tuple | list) else str(value)


def barrier_table(nodes, results) -> list[str]:
    """Markdown: each barrier's R1 and R2' on the held-out states (its barrier node's)."""
    lines = ["## The barriers on held-out states", ""]
    lines += [
        "R1: safe states with h >= 0; R2': dangerous states with h < 0, on our set (contacts",
        "and approaches) and on the authors' (contacts, each labelled with its obstacle).",
        "",
        "| env | barrier | R1 | R2' ours | R2' theirs |",
        "| --- | --- | --- | --- | --- |",
    ]
    for node in nodes:
        if not isinstance(node.spec, BarrierSpec):
            continue
        config, result = node.spec.barrier, results[node]
        name = "ours"
        if config.loss == "authors":
            name = f"the authors' at R_obs {config.observation_radius:.3g}"
        theirs = result.get("heldout_contact", {}).get("r2_dangerous")
        lines.append(
            f"| {node.env} | {name} | {result['heldout']['r1_safe']:.3f} | "
            f"{result['heldout']['r2_dangerous']:.3f} | "
            f"{'' if theirs is None else f'{theirs:.3f}'} |"
        )
    return [*lines, ""]


def markdown(
    eff: pd.DataFrame,
    design: pd.DataFrame,
    chosen: dict,
    settings: tuple | list = (),
    barriers: tuple | list = (),
) -> str:
    """The study's report in markdown.

    The reductions, the decision, what the authors' cell sets (``settings``, from
    :func:`deviations`), the barriers' held-out rates (``barriers``) and every cell's
    effects (reported seed, both protocols).
    """
    lines = ["# CBFIRL as its authors ran it: the factors", ""]
    lines += [
        "Collisions per episode of each cell against its w = 0 control and against AIRL",
        f"(evaluation seed {REPORTED}; settings are chosen on seed {VALIDATION}); main effects",
        "are the change against the control at the authors' level minus at ours, with 95%",
        "bootstrap intervals over seeds.",
        "",
    ]
    lines += reductions(eff, design)
    lines += _decision_lines(chosen)
    if settings:
        lines += ["## What the authors' cell sets, against ours", ""]
        lines += ["| setting | ours | the authors' |", "| --- | --- | --- |"]
        lines += [f"| {k} | {a} | {b} |" for k, a, b in settings]
        lines += [
            "",
            "Each factor's level sets its own of these (``loss``: the stage's loss fields;",
            "``generator``: TRPO and its training settings; ``cloning``: bc_coef; ``barrier``: the",
            "barrier's). On the drone the authors' cell also runs at R_obs 1.0 and with",
            "lookahead 3. Inputs outside the box: our env clips them (the squashed policy",
            "never makes one, the unbounded Gaussian does); the authors' car env applies them",
            "as they are (it has no input bounds).",
            "",
        ]
    lines += list(barriers)
    for (env, protocol), g in eff[eff.eval_seed == REPORTED].groupby(["env", "protocol"]):
        lines += [f"## {env}, {protocol} protocol", ""]
        lines += ["| cell | success (control) | collisions | vs control [95%] | vs AIRL [95%] |"]
        lines += ["| --- | --- | --- | --- | --- |"]
        for r in g.itertuples():
            success = "" if np.isnan(r.success_rate) else (
                f"{r.success_rate:.3f} ({r.control_success:.3f})"
            )  # fmt: skip
            lines.append(
                f"| {r.row} | {success} | {_num(r.collisions)} | "
                f"{r.vs_control:+.1%}{_ci(r.lo, r.hi)} | {_pct(r.vs_airl)}"
                f"{_ci(r.airl_lo, r.airl_hi) if not np.isnan(r.vs_airl) else ''} |"
            )
        lines.append("")
    return "\n".join(lines)


def _decision_lines(chosen: dict) -> list[str]:
    """The report's decision section: the rule, and what passed it (:func:`decision`)."""
    rule = (
        f"A cell that cuts collisions per episode by at least {chosen['reduction']:.0%} against "
        f"its w=0 control on {chosen['env']} with success within {chosen['success']} of the "
        "control's and of AIRL's replaces our CBFIRL."
    )
    if not chosen["evaluated"]:
        verdict = f"{chosen['env']} was not in this run: no decision."
    elif chosen["replaces_our_cbfirl"]:
        verdict = f"Passing: {', '.join(chosen['passing'])}; best: {chosen['replaces_our_cbfirl']}."
    else:
        verdict = "No cell passes: our CBFIRL stays the study's."
    return ["## The decision (validation episodes, our protocol)", "", rule, verdict, ""]


def latex(eff: pd.DataFrame, design: pd.DataFrame) -> str:
    """Two booktabs tables: the estimates of the paper's reductions, and every cell's effects.

    Reported episodes; the cells' under both protocols.
    """
    tables = {"cell": eff, "design": design}
    reductions = []
    for env in sorted(set(eff.env)):
        reductions.append(
            f"\\midrule\n\\multicolumn{{3}}{{l}}{{{env}: the paper reports "
            f"{PAPER.get(env, np.nan):+.1%}}} \\\\"
        )
        for label, table, cell, what in ESTIMATES:
            texts = [estimate(tables[table], env, p, cell_name(cell), what)[0] for p in PROTOCOLS]
            if any(texts):
                reductions.append(f"{label} & {texts[0]} & {texts[1]} \\\\")
    cells = []
    ours, paper = (eff[(eff.eval_seed == REPORTED) & (eff.protocol == p)] for p in PROTOCOLS)
    for r in ours.itertuples():
        other = paper[(paper.env == r.env) & (paper.row == r.row)].iloc[0]
        success = "" if np.isnan(r.success_rate) else f"{r.success_rate:.2f}"
        cells.append(
            f"{r.env} & {r.row} & {success} & {r.vs_control:+.1%}{_ci(r.lo, r.hi)} & "
            f"{_pct(r.vs_airl)} & {other.vs_control:+.1%}{_ci(other.lo, other.hi)} \\\\"
        )

    def escape(rows: list[str]) -> str:
        return "\n".join(rows).replace("%", "\\%").replace("_", "\\_").replace("=", "$=$")

    return (
        "\\begin{table}[t]\\centering\\small\n\\resizebox{\\linewidth}{!}{%\n"
        "\\begin{tabular}{lll}\n\\toprule\n"
        "estimate of the reduction & our protocol & paper's protocol \\\\\n"
        f"{escape(reductions)}\n\\bottomrule\n\\end{{tabular}}}}\n"
        "\\caption{The paper's reductions of collisions per episode, CBFIRL against AIRL, "
        "estimated on our runs (reported episodes, 95\\% bootstrap intervals over seeds).}\n"
        "\\label{tab:fidelity-reductions}\n\\end{table}\n\n"
        "\\begin{table}[t]\\centering\\small\n\\resizebox{\\linewidth}{!}{%\n"
        "\\begin{tabular}{llllll}\n\\toprule\n"
        "env & cell & success & vs control & vs AIRL & vs control, paper's protocol \\\\\n"
        f"\\midrule\n{escape(cells)}\n\\bottomrule\n\\end{{tabular}}}}\n"
        "\\caption{Relative change of collisions per episode of each CBFIRL cell against its "
        "$w=0$ control and against AIRL, and the main effects of the authors' choices "
        "(reported episodes, our protocol unless named; 95\\% bootstrap intervals).}\n"
        "\\label{tab:fidelity}\n\\end{table}\n"
    )


def _num(x: float) -> str:
    return "" if np.isnan(x) else f"{x:.3f}"


def _pct(x: float) -> str:
    return "" if np.isnan(x) else f"{x:+.1%}"


def reachable(profile: str, envs: Sequence[str] | None = None) -> list:
    """Every node of the study on profile ``profile`` (:mod:`studies.cache` keeps them)."""
    return every_node(PROFILES, build_nodes, profile, envs)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    return own_study_main(
        argv,
        prog="python -m studies.fidelity",
        description="Train the CBFIRL stage in the 8 cells of the authors' choices (loss, "
        "generator, behaviour cloning, barrier; on drone-32 ours and the authors', theirs also "
        "at R_obs 1.0 and with a three-step look-ahead) with their w=0 controls from the "
        "ablation's AIRL runs, evaluate every run by our protocol and the paper's, and write each "
        "cell's and factor's effect on collisions (results/fidelity.*, "
        "paper/tables/fidelity.tex). Runs are cached with the ablation's.",
        profiles=PROFILES,
        envs=ENVS,
        run=_run,
    )


def _run(args) -> int:
    study = run_own_study(args, PROFILES, ENVS, build_nodes, "fidelity")
    profile, envs, seeds, out = study.profile, study.envs, study.seeds, study.out
    nodes, rows, results = study.nodes, study.rows, study.results
    df = frame(rows, results)
    eff = effects(df, profile.bootstrap)
    design = paper_design(df, profile.bootstrap)
    chosen = decision(eff)
    meta = provenance(profile, args.profile, nodes, results, study.seconds, len(study.ran))
    meta["design"] = {
        "factors": FACTORS,
        "cells": {env: [cell_name(c) for c in cells_of(env)] for env in envs},
        "paper_design": [cell_name(c) for c in FINE_TUNED],
    }
    meta["envs"], meta["seeds"] = envs, seeds
    meta["decision"] = chosen
    meta["paper_design"] = json.loads(design.to_json(orient="records"))
    write_text_atomic(out / "results/fidelity.csv", df.to_csv(index=False, float_format="%.6g"))
    write_text_atomic(out / "results/fidelity.json", json.dumps(meta, indent=1, default=str) + "\n")
    text = markdown(
        eff, design, chosen, deviations(TRAIN_PROFILES[profile.train_profile], envs),
        barrier_table(nodes, results),
    )  # fmt: skip
    write_text_atomic(out / "results/fidelity.md", text + "\n")
    write_text_atomic(out / "paper/tables/fidelity.tex", latex(eff, design))
    print(text)
    print(study.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
