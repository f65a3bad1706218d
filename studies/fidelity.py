r"""Why our CBFIRL's reductions differ from the paper's: the authors' choices, one by one.

Four two-level factors of the CBFIRL stage, each our choice against the one in the
authors' public code (YY-GX/CBFIRL at 16e85a1):

- ``loss``: equation 4 at w = 1 (ours) / their look-ahead form over 32 random states per
  update, drawn with replacement, with the recorded obstacles' next step and each path's
  last step zero-padded, at their script's w (1000 on racecar-8 and the drone, 7500 on
  racecar-16) (theirs: :func:`cbfirl.cbf_loss.authors_penalties`);
- ``generator``: PPO (ours) / TRPO as their code runs it (:data:`AUTHORS_GENERATOR`): 10
  steps per iteration with the ratio against each step's start, the line search on fixed
  states, advantages centred per time step with GAE 0.98 and a linear baseline, the
  reward g(s), an unbounded Gaussian policy, 10 000 steps of 50-step episodes, their
  discriminator (Adam 1e-2, batch 32, 2 000 paths), and their script's entropy, epochs
  and KL bound on the env (the drone: their cars', :func:`authors_script`), fine-tuning
  AIRL runs of their policy (a 2x32 Gaussian on the raw absolute states, no goal: the
  env's ``observation=absolute``) rather than ours;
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
AIRL's, paired on the same seeds and scenarios; the main effect of a factor is how its
authors' level changes its cells' ratios to their controls (the contrast of mean log
ratios); every interval is of a new training run on new scenarios (:mod:`studies.stats`,
the seeds crossed with the scenarios every run shares). The paper's design is read as
the fine-tunes' mean against the AIRL runs' mean (the paper's arithmetic), split into
the luck of the checkpoint (its own collisions against the AIRL mean) and what the
fine-tuning adds. Issue 11's decision rule is applied to interval bounds, and the
study's claims (:func:`claims`: each cell against its control, ours and the authors'
against the paper's reduction, each main effect) are computed with Holm's correction
over all of them. The paper profile runs 12 seeds: the power its TRPO cells need to
detect a 15% change against their controls (a seed-level SD of about 16 points).

    python -m studies.fidelity --profile smoke     # racecar-8, 1 seed, tiny budgets
    python -m studies.fidelity                     # racecar-8/16 and drone-32, 12 seeds

Outputs (under ``--out``): ``results/fidelity.{csv,json,md}``, every episode
(``results/fidelity.episodes.csv.gz``), the claims (``results/fidelity.claims.csv``),
``paper/tables/fidelity.tex``.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import pandas as pd

from cbfirl.cbf_loss import AUTHORS_OBSERVATION, AUTHORS_POLICY
from cbfirl.envs import variant
from cbfirl.io import write_text_atomic
from cbfirl.train import PROFILES as TRAIN_PROFILES
from studies import stats
from studies.claims import Claim, Contrast, evaluate_available, write_claims
from studies.claims import markdown as claims_markdown
from studies.command import every_node, own_study_main, register_study, run_own_study
from studies.episodes import crossed, episode_frame, write_episodes
from studies.fidelity_design import (
    CELLS,
    DECISION,
    DECISIVE,
    DESIGN_ENVS,
    ENVS,
    EXTRA,
    FACTORS,
    FINE_TUNED,
    FRACTION_ENVS,
    PAPER,
    POOLED,
    PROFILES,
    PROTOCOLS,
    REPORTED,
    VALIDATION,
    authors_barrier,
    cell_name,
    cell_stage,
    cells_of,
    control_of,
    levels,
)
from studies.fidelity_report import barrier_table, deviations, latex, markdown
from studies.nodes import (
    airl_node,
    barrier_node,
    data_node,
    evaluation_node,
    run_evaluation,
    stage_node,
)
from studies.profiles import StudyProfile
from studies.report import provenance


def build_nodes(profile: StudyProfile, envs: list[str], seeds: list[int]) -> tuple[list, list]:
    """The study's nodes, and its evaluations as rows.

    A row is (env, cell, role, seed, protocol, evaluation seed, node), role ``airl``,
    ``cbfirl``, ``control`` or ``finetune`` (the paper's design: the stage of seed
    ``seed`` on the first seed's AIRL run). The default cell (all ours), its control and
    every AIRL run of ours are the ablation's own nodes (same keys), so a finished ablation
    is reused; the cells of the authors' generator fine-tune AIRL runs of their policy on
    their observation (:func:`generator_env`), labelled ``airl, the authors' policy``.
    """
    train = TRAIN_PROFILES[profile.train_profile]
    evaluation = run_evaluation(profile)
    nodes, rows = [], []
    for env in envs:
        radii = sorted({levels(cell)[5] for cell in cells_of(env) if cell[3]})
        theirs = {level: authors_barrier(train.barrier, env, level) for level in radii}
        worlds = {}  # per generator level: its AIRL runs, on their env's data, and barriers
        for generator in sorted({cell[1] for cell in cells_of(env)}):
            data = data_node(profile, generator_env(env, generator))
            barriers = {(0, 0): barrier_node(data, train.barrier)}
            barriers |= {(1, level): barrier_node(data, c) for level, c in theirs.items()}
            airl = replace(train.airl, **AUTHORS_POLICY) if generator else train.airl
            airls = {seed: airl_node(evaluation, airl, data, seed) for seed in seeds}
            worlds[generator] = (barriers, airls, airl if generator else None)
            nodes += [data, *barriers.values()]

        def stage(cell, seed, airl, theirs=theirs, env=env, worlds=worlds):
            which = (cell[3], levels(cell)[5] if cell[3] else 0)
            own = theirs[which[1]] if cell[3] else None  # a barrier other than the profile's
            barriers, _, airl_config = worlds[cell[1]]
            return stage_node(evaluation, cell_stage(train, cell, env), airl, barriers[which],
                              seed=seed, barrier_config=own, airl_config=airl_config)  # fmt: skip

        runs = []
        for seed in seeds:
            for generator, (_, airls, _) in worlds.items():
                runs.append((AIRL_CELLS[generator], "airl", seed, airls[seed]))
            for cell in cells_of(env):
                barriers, airls, airl_config = worlds[cell[1]]
                control = cell_stage(train, control_of(cell), env, control=True)
                control = replace(control, weight=0.0)
                control = stage_node(evaluation, control, airls[seed], barriers[0, 0],
                                     airl_config=airl_config)  # fmt: skip
                runs += [(cell, "cbfirl", seed, stage(cell, seed, airls[seed]))]
                runs += [(cell, "control", seed, control)]
            if env in DESIGN_ENVS:
                runs += [(c, "finetune", seed, stage(c, seed, worlds[c[1]][1][seeds[0]]))
                         for c in FINE_TUNED]  # fmt: skip
        nodes += [run for *_, run in runs]
        for (cell, role, seed, run), protocol, eval_seed in itertools.product(
            runs, PROTOCOLS, (VALIDATION, REPORTED)
        ):
            ev = evaluation_node(run, profile, protocol=protocol, eval_seed=eval_seed)
            nodes.append(ev)
            rows.append((env, cell, role, seed, protocol, eval_seed, ev))
    return list(dict.fromkeys(nodes)), rows  # each node once (Node equality is by key)


AIRL_CELLS = {0: (), 1: (0, 1)}
"""The rows of AIRL's runs, per generator level: ours, and those with the authors' policy
that the cells at their generator's level fine-tune (:func:`label`)."""


def generator_env(env: str, generator: int) -> str:
    """The env a cell of ``generator`` level runs on: the authors' observes as their code."""
    return variant(env, **AUTHORS_OBSERVATION) if generator else env


def label(cell: tuple[int, ...], role: str) -> str:
    """A row's cell in the tables: the cell's name, or AIRL's.

    ``airl``, or ``airl, the authors' policy`` for the runs the authors' generator
    fine-tunes.
    """
    if role == "airl":
        return "airl, the authors' policy" if cell else "airl"
    return cell_name(cell)


def airl_of(cell: tuple[int, ...]) -> str:
    """The label of the AIRL runs a cell fine-tunes (:func:`label`)."""
    return label(AIRL_CELLS[cell[1]], "airl")


def frame(rows, results) -> pd.DataFrame:
    """One row per evaluation: env, cell, role, seed, protocol, eval seed, metrics."""
    return pd.DataFrame(
        [
            {
                "env": env,
                "cell": label(cell, role),
                "role": role,
                "seed": seed,
                "protocol": protocol,
                "eval_seed": eval_seed,
                "success_rate": results[ev]["success_rate"],
                "collisions_per_episode": results[ev]["collisions_per_episode"],
                "paper_collisions_per_episode": results[ev]["paper_collisions_per_episode"],
                **dict(zip((*FACTORS, *EXTRA), levels(cell) if role != "airl" else (-1,) * 7,
                           strict=True)),
            }
            for env, cell, role, seed, protocol, eval_seed, ev in rows
        ]
    )


METRIC = {"ours": "collisions_per_episode", "paper": "paper_collisions_per_episode"}
"""The collision count of each protocol: our onsets per obstacle, the paper's events."""


def episodes(rows, results) -> pd.DataFrame:
    """Every episode of every evaluation (:mod:`studies.episodes`), in the order of ``rows``.

    Its cells: env, cell (``airl`` for AIRL's runs), role, training seed, protocol,
    evaluation seed; ``contacts`` is the protocol's count (ours: onsets per obstacle; the
    paper's: its events, :data:`METRIC`).
    """
    cells = []
    for env, cell, role, seed, protocol, eval_seed, ev in rows:
        per = dict(results[ev]["per_episode"])
        if protocol == "paper":
            per["contacts"] = per["paper_contacts"]
        labels = {"env": env, "cell": label(cell, role), "role": role,
                  "seed": seed, "protocol": protocol, "eval_seed": eval_seed}  # fmt: skip
        cells.append((labels, per))
    return episode_frame(cells)


def effects(table: pd.DataFrame) -> pd.DataFrame:
    """Each cell's change against its control and AIRL, and each factor's main effect.

    Per env, protocol and evaluation seed, from the episodes (:func:`episodes`). A cell's
    change is the relative change of collisions per episode, paired on the same seeds and
    scenarios (:func:`studies.stats.compare`); a factor's main effect, where the env ran
    the whole fraction, is how the authors' level changes its cells' ratios to their
    controls, the contrast of mean log ratios (:func:`studies.stats.ratio_contrast`). 95%
    intervals of a new training run on new scenarios; none with one seed.
    """
    out = []
    for (env, protocol, eval_seed), g in table.groupby(["env", "protocol", "eval_seed"], sort=True):
        runs = {k: x for k, x in g.groupby(["cell", "role"], sort=False)}
        y = {k: crossed(x, "contacts") for k, x in runs.items()}
        won = {k: crossed(x, "success") for k, x in runs.items()}
        named = {cell_name(c): c for c in (*CELLS, *cells_of(env))}
        for name in sorted(n for n, r in runs if r == "cbfirl"):
            run, control = (name, "cbfirl"), (name, "control")
            airl = (airl_of(named[name]), "airl")
            vs_c, vs_a = _compare(y[run], y[control]), _compare(y[run], y[airl])
            keeps_c, keeps_a = _compare(won[run], won[control]), _compare(won[run], won[airl])
            out.append({
                "env": env, "protocol": protocol, "eval_seed": eval_seed, "row": name,
                "success_rate": won[run].mean(), "collisions": y[run].mean(),
                "control_success": won[control].mean(), "airl_success": won[airl].mean(),
                "vs_control": vs_c.ratio, "lo": vs_c.ratio_low, "hi": vs_c.ratio_high,
                "vs_airl": vs_a.ratio, "airl_lo": vs_a.ratio_low, "airl_hi": vs_a.ratio_high,
                "success_vs_control_lo": keeps_c.difference.low,
                "success_vs_airl_lo": keeps_a.difference.low,
            })  # fmt: skip
        fraction = [c for c in CELLS if (cell_name(c), "cbfirl") in y]
        if len(fraction) < len(CELLS):
            continue
        for i, f in enumerate(FACTORS):
            plus, minus = ([(y[cell_name(c), "cbfirl"], y[cell_name(c), "control"])
                            for c in fraction if c[i] == level] for level in (1, 0))  # fmt: skip
            main = _contrast(plus, minus)
            out.append({
                "env": env, "protocol": protocol, "eval_seed": eval_seed,
                "row": f"main effect of {f}", "vs_control": main.ratio, "lo": main.ratio_low,
                "hi": main.ratio_high,
            })  # fmt: skip
    return pd.DataFrame(out).reindex(columns=EFFECT_COLUMNS)


EFFECT_COLUMNS = (
    "env", "protocol", "eval_seed", "row", "success_rate", "collisions", "control_success",
    "airl_success", "vs_control", "lo", "hi", "vs_airl", "airl_lo", "airl_hi",
    "success_vs_control_lo", "success_vs_airl_lo",
)  # fmt: skip


def _compare(a: np.ndarray, b: np.ndarray) -> stats.Comparison:
    """:func:`studies.stats.compare`, or the bare relative change with one seed.

    One seed measures no spread between runs, so its interval is NaN.
    """
    if a.shape[0] > 1:
        return stats.compare(a, b)
    nan = stats.Interval(float((a - b).mean()), math.nan, math.nan, math.nan, math.nan, None)
    ratio = a.mean() / b.mean() - 1 if b.mean() > 0 else math.nan
    return stats.Comparison(nan, float(ratio), math.nan, math.nan, math.nan)


def _contrast(plus: stats.Pairs, minus: stats.Pairs) -> stats.Comparison:
    """:func:`studies.stats.ratio_contrast`, or its bare estimate with one seed."""
    if plus[0][0].shape[0] > 1:
        return stats.ratio_contrast(plus, minus)
    nan = stats.Interval(math.nan, math.nan, math.nan, math.nan, math.nan, None)
    if min(x.mean() for pair in (*plus, *minus) for x in pair) <= 0:
        return stats.Comparison(nan, math.nan, math.nan, math.nan, math.nan)
    logs = [math.log(a.mean() / b.mean()) for a, b in (*plus, *minus)]
    change = math.exp(np.mean(logs[: len(plus)]) - np.mean(logs[len(plus) :])) - 1
    return stats.Comparison(nan, float(change), math.nan, math.nan, math.nan)


def paper_design(table: pd.DataFrame) -> pd.DataFrame:
    r"""The paper's arithmetic on our runs: one checkpoint's fine-tunes against AIRL.

    ``design_vs_airl`` = mean(fine-tunes) / mean(AIRL runs) - 1, the paper's reduction,
    with its 95% interval (the fine-tune of seed k beside AIRL's run k on the same
    scenarios: independent runs, so the seeds' term is of both); it splits into
    ``checkpoint_luck`` = c_1 / mean(AIRL) - 1 (c_1: the collisions of the checkpoint
    itself) and ``finetune_vs_checkpoint`` = mean(fine-tunes) / c_1 - 1. Every env also
    gets ``one_per_checkpoint_lo/hi``: the least and the most that the paper's arithmetic
    shows with one paired run of the cell per checkpoint, c_k^cell / mean(AIRL) - 1.
    """
    out = []
    for (env, protocol, eval_seed), g in table.groupby(["env", "protocol", "eval_seed"], sort=True):
        for cell in dict.fromkeys(DECISIVE + POOLED):
            name = cell_name(cell)
            airl = g[(g.role == "airl") & (g.cell == airl_of(cell))]
            if not len(airl):
                continue
            airl = crossed(airl, "contacts")
            paired = g[(g.role == "cbfirl") & (g.cell == name)]
            if not len(paired):
                continue
            runs = crossed(paired, "contacts").mean(axis=1)
            row = {"env": env, "protocol": protocol, "eval_seed": eval_seed, "row": name}
            row["one_per_checkpoint_lo"] = float(runs.min() / airl.mean() - 1)
            row["one_per_checkpoint_hi"] = float(runs.max() / airl.mean() - 1)
            tunes = g[(g.role == "finetune") & (g.cell == name)]
            if len(tunes):
                tunes = crossed(tunes, "contacts")
                checkpoint = airl[0].mean()  # the first seed's AIRL run
                design = _compare(tunes, airl)
                row["design_vs_airl"] = design.ratio
                row["lo"], row["hi"] = design.ratio_low, design.ratio_high
                row["checkpoint_luck"] = float(checkpoint / airl.mean() - 1)
                row["finetune_vs_checkpoint"] = float(tunes.mean() / checkpoint - 1)
            out.append(row)
    return pd.DataFrame(out).reindex(columns=DESIGN_COLUMNS)


DESIGN_COLUMNS = (
    "env", "protocol", "eval_seed", "row", "design_vs_airl", "lo", "hi", "checkpoint_luck",
    "finetune_vs_checkpoint", "one_per_checkpoint_lo", "one_per_checkpoint_hi",
)  # fmt: skip


def decision(eff: pd.DataFrame) -> dict:
    """Issue 11's rule (:data:`DECISION`) on the validation episodes, our protocol, on bounds.

    A cell passes where its cut of at least the reduction is established (the upper end of
    its change against its control at most -reduction) and a loss of success of more
    than ``success`` is excluded (the lower ends of its success difference from its
    control and from AIRL at least -success).
    """
    cells = eff[
        (eff.env == DECISION["env"]) & (eff.protocol == "ours") & (eff.eval_seed == VALIDATION)
        & eff.control_success.notna()
    ]  # fmt: skip
    passing = cells[
        (cells.hi <= -DECISION["reduction"])
        & (cells.success_vs_control_lo >= -DECISION["success"])
        & (cells.success_vs_airl_lo >= -DECISION["success"])
    ]
    best = passing.sort_values("vs_control").row.iloc[0] if len(passing) else None
    return {
        **DECISION,
        "evaluated": bool(len(cells)),
        "passing": passing.row.tolist(),
        "replaces_our_cbfirl": best,
    }


def claims(envs: Sequence[str]) -> list[Claim | Contrast]:
    """The study's claims on each env (our protocol and the paper's, reported episodes).

    Every cell against its control; ours and the authors' cell against AIRL, against the
    paper's reduction; each factor's main effect where the env runs the whole fraction.
    A run is named ``cell/role/protocol`` (:func:`computed_claims`).
    """
    out: list[Claim | Contrast] = []
    for env, protocol in itertools.product(envs, PROTOCOLS):
        def run(cell, role, protocol=protocol):
            return f"{label(cell, role)}/{role}/{protocol}"

        for cell in cells_of(env):
            digits = "".join(map(str, cell))
            out.append(Claim(
                f"fidelity.cell-{digits}-fewer-than-control.{env}.{protocol}",
                f"the cell {cell_name(cell)} cuts collisions against its w = 0 control",
                env, run(cell, "cbfirl"), run(cell, "control"), "contacts", "less"))  # fmt: skip
        paper = [("ours", DECISIVE[0]), ("authors", DECISIVE[1])] if env in PAPER else []
        for who, cell in paper:  # against the paper's reduction, where it reports one
            out.append(Claim(
                f"fidelity.{who}-not-the-papers.{env}.{protocol}",
                f"{'our' if who == 'ours' else 'the authors'} cell's change of AIRL's collisions "
                "is not the paper's reduction", env, run(cell, "cbfirl"),
                run(AIRL_CELLS[cell[1]], "airl"), "contacts", "excludes", PAPER[env]))  # fmt: skip
        if env not in FRACTION_ENVS:
            continue
        for i, f in enumerate(FACTORS):
            plus, minus = (tuple((run(c, "cbfirl"), run(c, "control")) for c in CELLS
                                 if c[i] == level) for level in (1, 0))  # fmt: skip
            out.append(Contrast(
                f"fidelity.{f}-main-effect.{env}.{protocol}",
                f"the authors' {f} changes a cell's collisions against its control", env,
                plus, minus, "contacts"))  # fmt: skip
    return out


def computed_claims(table: pd.DataFrame) -> pd.DataFrame:
    """:func:`claims` on the reported episodes, Holm over all of them."""
    reported = table[table.eval_seed == REPORTED]
    named = reported.assign(run=reported.cell + "/" + reported.role + "/" + reported.protocol)
    return evaluate_available(claims(list(dict.fromkeys(table.env))), named, column="run")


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
    table = episodes(rows, results)
    eff, design = effects(table), paper_design(table)
    chosen = decision(eff)
    found = computed_claims(table)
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
    write_episodes(out / "results/fidelity.episodes.csv.gz", table)
    write_claims(out / "results/fidelity.claims.csv", found)
    write_text_atomic(out / "results/fidelity.json", json.dumps(meta, indent=1, default=str) + "\n")
    text = markdown(
        eff, design, chosen, deviations(TRAIN_PROFILES[profile.train_profile], envs),
        barrier_table(nodes, results),
    ) + "\n## The claims (paired on seeds and scenarios, Holm over the study)\n\n" + (
        claims_markdown(found))  # fmt: skip
    write_text_atomic(out / "results/fidelity.md", text + "\n")
    write_text_atomic(out / "paper/tables/fidelity.tex", latex(eff, design))
    print(text)
    print(study.summary())
    return 0


register_study("fidelity", PROFILES, reachable)

if __name__ == "__main__":
    sys.exit(main())
