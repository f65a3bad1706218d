r"""Why our CBFIRL's reductions differ from the paper's: the authors' choices, one by one.

Four two-level factors of the CBFIRL stage, each our choice against the one in the
authors' code (``../shared/REFERENCE.md``, "The paper's code, read again"):

- ``loss``: equation 4 at w = 1 (ours) / their look-ahead form at w = 1000 over 32
  random states per update (theirs: :func:`cbfirl.cbf_loss.authors_penalties`);
- ``generator``: PPO (ours) / TRPO, 10 steps per iteration in a KL bound of 0.01;
- ``cloning``: the stage keeps AIRL's behaviour-cloning term (ours) / none (theirs);
- ``barrier``: ours / theirs (positions only, zero beyond the observation radius, 64-128-64,
  trained on their all-contact dangerous set).

The cells are the half fraction 2^(4-1) with barrier = loss x generator x cloning
(resolution IV: no main effect is confounded with a two-factor interaction), 8 cells.
Every cell starts from each seed's AIRL run (the ablation's own, from the shared cache)
and has its control beside it: the same stage at w = 0, so that its effect is told apart
from that of training on (at w = 0 neither the loss nor the barrier acts, so the two
cells that share a generator and a cloning level share one control). Every run is
evaluated on the validation episodes (evaluation seed 1, where settings are chosen) and
the reported ones (seed 0), by our protocol and by the paper's (:mod:`cbfirl.rollout`).

The effect of a cell is its collisions per episode relative to its control's, and to
AIRL's; the main effect of a factor is the mean effect of the cells at the authors'
level minus that at ours, with a 95% bootstrap interval over seeds.

    python -m studies.fidelity --profile smoke     # racecar-8, 1 seed, tiny budgets
    python -m studies.fidelity                     # racecar-8 and racecar-16, 5 seeds

Outputs (under ``--out``): ``results/fidelity.{csv,json,md}``, ``paper/tables/fidelity.tex``.
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from cbfirl.barrier import BarrierConfig
from cbfirl.cli import Parser, UsageError, check_choice, writable_cache, writable_folder
from cbfirl.envs import ENV_NAMES
from cbfirl.io import key_content, write_text_atomic
from studies.grid import (
    ROOT,
    TRAIN_PROFILES,
    Node,
    StudyProfile,
    choose,
    connect,
    interruptible,
    parse_seeds,
    run_study,
    study_cache,
)
from studies.report import provenance

FACTORS = ("loss", "generator", "cloning", "barrier")
"""The factors, each at level 0 (ours) or 1 (the authors')."""
CELLS = tuple((a, b, c, a ^ b ^ c) for a, b, c in itertools.product((0, 1), repeat=3))
"""The half fraction: barrier = loss x generator x cloning (in +-1 coding, I = ABCD)."""
AUTHORS_BARRIER = BarrierConfig(variant="positions", dangerous_set="contact", hidden=(64, 128, 64))
"""The authors' barrier, trained by our optimiser on their dangerous set."""
PROFILES = {
    "paper": StudyProfile(seeds=5, out="."),
    "smoke": StudyProfile(
        train_profile="smoke", seeds=1, episodes=20, bootstrap=200, out="runs/fidelity-smoke"
    ),
}
ENVS = {"paper": ("racecar-8", "racecar-16"), "smoke": ("racecar-8",)}
"""The envs of each profile (the drone's decisive cells are the next step)."""
PROTOCOLS = ("ours", "paper")
VALIDATION, REPORTED = 1, 0
"""Evaluation seeds: settings are chosen on 1, the tables report 0."""


def cell_stage(base, cell: tuple[int, ...]):
    """The CBFIRL stage of a cell, from the profile's stage ``base``."""
    loss, generator, cloning, _ = cell
    stage = base
    if loss:
        stage = replace(stage, loss="authors", weight=1000.0, states=32)
    if generator:
        stage = replace(stage, generator="trpo", trpo_steps=10)
    if cloning:
        stage = replace(stage, bc_coef=0.0)
    return stage


def cell_name(cell: tuple[int, ...]) -> str:
    """``loss=authors generator=ppo ...``: the cell's levels, for tables."""
    levels = {
        "loss": ("eq4", "authors"),
        "generator": ("ppo", "trpo"),
        "cloning": ("kept", "none"),
        "barrier": ("ours", "authors"),
    }
    return " ".join(f"{f}={levels[f][v]}" for f, v in zip(FACTORS, cell, strict=True))


def build_nodes(profile: StudyProfile, envs: list[str], seeds: list[int]) -> tuple[list, list]:
    """The study's nodes, and its evaluations as rows.

    A row is (env, cell, role, seed, protocol, evaluation seed, node), role ``airl``,
    ``cbfirl`` or ``control``. The default cell (all ours), its control and every AIRL run
    are the ablation's own nodes (same keys), so a finished ablation is reused.
    """
    train = TRAIN_PROFILES[profile.train_profile]
    base = {"train_profile": profile.train_profile}
    evaluation = {**base, "episodes": profile.episodes, "eval_seed": profile.eval_seed}
    nodes, rows = [], []
    for env in envs:
        data = Node("data", env, config={**base, "data_episodes": train.data_episodes})
        barriers = {
            level: Node("barrier", env, config={**base, "barrier": key_content(c)}, deps=(data,))
            for level, c in ((0, train.barrier), (1, AUTHORS_BARRIER))
        }
        nodes += [data, *barriers.values()]
        for seed in seeds:
            cfg = {**evaluation, "airl": key_content(train.airl)}
            airl = Node("airl", env, seed, config=cfg, deps=(data,))
            runs = [((), "airl", airl)]
            for cell in CELLS:
                extra = {"barrier": key_content(AUTHORS_BARRIER)} if cell[3] else {}
                cfg = {**evaluation, "cbfirl": key_content(cell_stage(train.cbfirl, cell)), **extra}
                run = Node("cbfirl", env, seed, config=cfg, deps=(airl, barriers[cell[3]]))
                # at w = 0 neither the loss nor the barrier acts: the control of a cell is
                # the stage of its generator and cloning alone, shared by two cells
                control = replace(cell_stage(train.cbfirl, (0, *cell[1:3], 0)), weight=0.0)
                cfg = {**evaluation, "cbfirl": key_content(control)}
                control = Node("cbfirl-w0", env, seed, config=cfg, deps=(airl, barriers[0]))
                runs += [(cell, "cbfirl", run), (cell, "control", control)]
            nodes += [run for _, _, run in runs]
            for (cell, role, run), protocol, eval_seed in itertools.product(
                runs, PROTOCOLS, (VALIDATION, REPORTED)
            ):
                cfg = {**base, "protocol": protocol, "episodes": profile.episodes}
                cfg["eval_seed"] = eval_seed
                ev = Node("evaluation", env, seed, config=cfg, deps=(run,))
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
                **{f: (cell[i] if cell else -1) for i, f in enumerate(FACTORS)},
            }
            for env, cell, role, seed, protocol, eval_seed, ev in rows
        ]
    )


def effects(df: pd.DataFrame, resamples: int) -> pd.DataFrame:
    """Each cell's change against its control and AIRL, and each factor's main effect.

    Per env, protocol and evaluation seed; intervals are bootstraps over seeds.
    """
    metric = {"ours": "collisions_per_episode", "paper": "paper_collisions_per_episode"}
    out = []
    for (env, protocol, eval_seed), g in df.groupby(["env", "protocol", "eval_seed"], sort=True):
        col = metric[protocol]
        airl = g[g.role == "airl"].set_index("seed")[col]
        runs = g[g.role == "cbfirl"].set_index(["cell", "seed"])
        controls = g[g.role == "control"].set_index(["cell", "seed"])
        change = (runs[col] / controls[col] - 1).rename("vs_control")
        vs_airl = runs[col] / airl.reindex(runs.index.get_level_values("seed")).values - 1
        cells = runs.assign(vs_control=change, vs_airl=vs_airl.values).reset_index()
        for cell, c in cells.groupby("cell", sort=True):
            out.append({
                "env": env, "protocol": protocol, "eval_seed": eval_seed, "row": cell,
                "success_rate": c.success_rate.mean(), "collisions": c[col].mean(),
                "vs_control": c.vs_control.mean(), "vs_airl": c.vs_airl.mean(),
                **_interval(c.pivot_table(index="seed", values="vs_control").values.T, resamples),
            })  # fmt: skip
        for f in FACTORS:
            per_seed = cells.groupby(["seed", f]).vs_control.mean().unstack(f)
            diff = (per_seed[1] - per_seed[0]).to_numpy()
            out.append({
                "env": env, "protocol": protocol, "eval_seed": eval_seed,
                "row": f"main effect of {f}", "success_rate": np.nan, "collisions": np.nan,
                "vs_control": float(diff.mean()), "vs_airl": np.nan,
                **_interval(diff[None, :], resamples),
            })  # fmt: skip
    return pd.DataFrame(out)


def _interval(values: np.ndarray, resamples: int) -> dict:
    """95% percentile bootstrap over seeds of the mean of ``values`` [1, seeds]."""
    seeds = values.reshape(-1)
    if len(seeds) < 2:
        return {"lo": np.nan, "hi": np.nan}
    rng = np.random.default_rng(0)
    means = seeds[rng.integers(len(seeds), size=(resamples, len(seeds)))].mean(axis=1)
    lo, hi = np.quantile(means, [0.025, 0.975])
    return {"lo": float(lo), "hi": float(hi)}


def markdown(eff: pd.DataFrame) -> str:
    """The effects, reported seed, both protocols, one table per env."""
    lines = ["# CBFIRL as its authors ran it: the factors", ""]
    lines += [
        "Collisions per episode of each cell against its w = 0 control and against AIRL",
        f"(evaluation seed {REPORTED}; settings are chosen on seed {VALIDATION}); main effects",
        "are the change against the control at the authors' level minus at ours, with 95%",
        "bootstrap intervals over seeds.",
        "",
    ]
    for (env, protocol), g in eff[eff.eval_seed == REPORTED].groupby(["env", "protocol"]):
        lines += [f"## {env}, {protocol} protocol", ""]
        lines += ["| cell | success | collisions | vs control [95%] | vs AIRL |"]
        lines += ["| --- | --- | --- | --- | --- |"]
        for r in g.itertuples():
            ci = "" if np.isnan(r.lo) else f" [{r.lo:+.1%}, {r.hi:+.1%}]"
            lines.append(
                f"| {r.row} | {_num(r.success_rate)} | {_num(r.collisions)} | "
                f"{r.vs_control:+.1%}{ci} | {_pct(r.vs_airl)} |"
            )
        lines.append("")
    return "\n".join(lines)


def latex(eff: pd.DataFrame) -> str:
    """The reported seed's effects under our protocol as a booktabs table."""
    rows = []
    for r in eff[(eff.eval_seed == REPORTED) & (eff.protocol == "ours")].itertuples():
        ci = "" if np.isnan(r.lo) else f" [{r.lo:+.2f}, {r.hi:+.2f}]"
        rows.append(f"{r.env} & {r.row} & {r.vs_control:+.2f}{ci} & {_pct(r.vs_airl)} \\\\")
    body = "\n".join(rows).replace("%", "\\%").replace("_", "\\_")
    return (
        "\\begin{table}[t]\\centering\\small\n\\begin{tabular}{llll}\n\\toprule\n"
        "env & cell & vs control & vs AIRL \\\\\n\\midrule\n"
        f"{body}\n\\bottomrule\n\\end{{tabular}}\n"
        "\\caption{Relative change of collisions per episode of each CBFIRL cell against its "
        "$w=0$ control and against AIRL, and main effects of the authors' choices.}\n"
        "\\label{tab:fidelity}\n\\end{table}\n"
    )


def _num(x: float) -> str:
    return "" if np.isnan(x) else f"{x:.3f}"


def _pct(x: float) -> str:
    return "" if np.isnan(x) else f"{x:+.1%}"


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m studies.fidelity",
        description="Train the CBFIRL stage in the 8 cells of the authors' choices (loss, "
        "generator, behaviour cloning, barrier) with their w=0 controls from the ablation's "
        "AIRL runs, evaluate every run by our protocol and the paper's, and write each "
        "cell's and factor's effect on collisions (results/fidelity.*, "
        "paper/tables/fidelity.tex). Runs are cached with the ablation's.",
    )
    parser.add_argument("--profile", default="paper", help="paper (default) or smoke")
    parser.add_argument(
        "--envs", default=None, help="comma-separated envs (default: the profile's)"
    )
    parser.add_argument(
        "--seeds", default=None, help="N for seeds 1..N, or a list (default: the profile's)"
    )
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel workers")
    parser.add_argument("--scheduler", default=None, help="a dask.distributed scheduler address")
    parser.add_argument("--out", type=Path, default=None, help="folder for results/ and paper/")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    return interruptible(lambda: _run(args))


def _run(args) -> int:
    check_choice(args.profile, tuple(PROFILES), "profile")
    profile = PROFILES[args.profile]
    envs = choose(args.envs, ENV_NAMES, "env") if args.envs else list(ENVS[args.profile])
    seeds = parse_seeds(args.seeds) if args.seeds else list(range(1, profile.seeds + 1))
    if args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    out = args.out if args.out is not None else ROOT / profile.out
    client = connect(args.scheduler) if args.scheduler else None
    writable_folder(out, "--out")
    writable_cache()
    nodes, rows = build_nodes(profile, envs, seeds)
    t0 = time.perf_counter()
    results, ran = run_study(
        nodes, study_cache(), jobs=args.jobs, client=client, progress=not args.quiet,
        desc="fidelity",
    )  # fmt: skip
    df = frame(rows, results)
    eff = effects(df, profile.bootstrap)
    meta = provenance(profile, args.profile, nodes, results, time.perf_counter() - t0, len(ran))
    meta["design"] = {"factors": FACTORS, "cells": [cell_name(c) for c in CELLS]}
    meta["envs"], meta["seeds"] = envs, seeds
    write_text_atomic(out / "results/fidelity.csv", df.to_csv(index=False, float_format="%.6g"))
    write_text_atomic(out / "results/fidelity.json", json.dumps(meta, indent=1, default=str) + "\n")
    write_text_atomic(out / "results/fidelity.md", markdown(eff) + "\n")
    write_text_atomic(out / "paper/tables/fidelity.tex", latex(eff))
    print(markdown(eff))
    print(f"{len(nodes)} nodes ({len(ran)} run now) -> {out / 'results'}, {out / 'paper'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
