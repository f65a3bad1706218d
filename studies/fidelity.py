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
  and KL bound on the env (the drone: their cars', :func:`authors_script`);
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
from dataclasses import replace

import numpy as np
import pandas as pd

from cbfirl.io import write_text_atomic
from cbfirl.train import PROFILES as TRAIN_PROFILES
from studies.command import every_node, own_study_main, register_study, run_own_study
from studies.fidelity_design import (
    CELLS,
    DECISION,
    DECISIVE,
    DESIGN_ENVS,
    ENVS,
    EXTRA,
    FACTORS,
    FINE_TUNED,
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

        def stage(cell, seed, airl, barriers=barriers, theirs=theirs, env=env):
            which = (cell[3], levels(cell)[5] if cell[3] else 0)
            own = theirs[which[1]] if cell[3] else None  # a barrier other than the profile's
            cbfirl = cell_stage(train, cell, env)
            return stage_node(
                evaluation, cbfirl, airl, barriers[which], seed=seed, barrier_config=own
            )

        airls = {seed: airl_node(evaluation, train.airl, data, seed) for seed in seeds}
        runs = []
        for seed, airl in airls.items():
            runs.append(((), "airl", seed, airl))
            for cell in cells_of(env):
                control = cell_stage(train, control_of(cell), env, control=True)
                control = replace(control, weight=0.0)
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


register_study("fidelity", PROFILES, reachable)

if __name__ == "__main__":
    sys.exit(main())
