r"""Outputs of the ablation study: CSV, provenance JSON, LaTeX tables, terminal table.

Table 1 (``ablation.tex``) shows, per env, the success rate and the collisions per
episode as mean (std) over training seeds for AIRL, CBFIRL and AIRL + QP, the best value
of each row in bold, and the reduction of collisions per episode against AIRL,

    improvement = (c_AIRL - c_method) / c_AIRL,

as in the paper. ``ablation_ci.tex`` gives success rate, collision rate and collisions
per episode with 95% bootstrap intervals that resample both levels of the experiment:
training seeds with replacement, then evaluation episodes within each drawn seed; it,
the CSV and the Markdown also hold the control CBFIRL w=0 (CBFIRL's stage without the
derivative loss), and the Markdown gives, per method, the command that reproduces its
seed-1 run from the cache.
Everything written here is a pure function of the cached results, so two studies with
the same seeds write byte-identical CSV and LaTeX.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import pandas as pd

from cbfirl.envs import ENV_NAMES
from cbfirl.io import machine, versions, write_text_atomic
from cbfirl.rollout import Metrics
from cbfirl.train import PROFILES as TRAIN_PROFILES
from solvers.filters import FILTERS
from studies.claims import Claim, evaluate_available, write_claims
from studies.claims import markdown as claims_markdown
from studies.cluster import RECORDED_PACKAGES, git_state
from studies.episodes import cell_interval, crossed, episode_frame, write_episodes
from studies.grid import reported_results
from studies.methods import METHODS
from studies.nodes import FilteredSpec
from studies.profiles import reported_episodes
from studies.stats import compare, interval
from studies.tables import Section, latex_table

TABLE_1 = ("airl", "cbfirl", "airl+qp")
"""The methods of Table 1 (the paper's two and the filter); the others are controls."""
ENV_LABELS = {
    "racecar-8": "2D racecar -- 8 obstacles",
    "racecar-16": "2D racecar -- 16 obstacles",
    "drone-32": "3D drone -- 32 obstacles",
    "unicycle-8": "Unicycle -- 8 obstacles",
    "unicycle-16": "Unicycle -- 16 obstacles",
    "quadrotor-16": "Planar quadrotor -- 16 obstacles",
}
COLUMNS = (
    "env",
    "method",
    "seed",
    *(f.name for f in fields(Metrics) if f.name not in ("episodes", "filter_us_per_step")),
)
"""The CSV's columns: every metric but timings (in the JSON), so reruns are byte-identical."""
PAPER_TABLE_1 = {
    # The paper's Table 1: success rate and collisions per episode, mean (std) over seeds.
    "racecar-8": {"airl": (0.97, 0.02, 0.58, 0.07), "cbfirl": (0.95, 0.03, 0.49, 0.09)},
    "racecar-16": {"airl": (0.63, 0.28, 1.00, 0.12), "cbfirl": (0.64, 0.07, 0.80, 0.09)},
    "drone-32": {"airl": (0.34, 0.37, 0.61, 0.40), "cbfirl": (0.30, 0.33, 0.31, 0.19)},
}


def change(base: float, value: float) -> float:
    """Relative change of ``value`` against ``base`` in percent (nan when base is 0)."""
    return 100 * (value - base) / base if base > 0 else math.nan


def runs_frame(nodes, results) -> pd.DataFrame:
    """One row per env x method x seed, in grid order."""
    rows = [
        {
            "env": n.env,
            "method": n.kind,
            "seed": n.seed,
            **{k: results[n].get(k) for k in COLUMNS[3:]},
        }
        for n in nodes
        if n.kind in METHODS
    ]
    frame = pd.DataFrame(rows, columns=list(COLUMNS))
    order = {m: i for i, m in enumerate(METHODS)}
    envs = {e: i for i, e in enumerate([*ENV_LABELS, *ENV_NAMES])}
    return frame.sort_values(
        ["env", "method", "seed"], key=lambda c: c.map(order | envs) if c.name != "seed" else c
    ).reset_index(drop=True)


def episodes(frame: pd.DataFrame, nodes, results, eval_seed: int) -> pd.DataFrame:
    """Every episode of the methods' runs, in the order of ``frame`` (:func:`runs_frame`)."""
    order = {(r.env, r.method, r.seed): i for i, r in enumerate(frame.itertuples())}
    shown = sorted(
        (n for n in nodes if n.kind in METHODS), key=lambda n: order[n.env, n.kind, n.seed]
    )
    labels = [{"env": n.env, "method": n.kind, "seed": n.seed, "eval_seed": eval_seed}
              for n in shown]  # fmt: skip
    return episode_frame(zip(labels, (results[n]["per_episode"] for n in shown), strict=True))


def summary(frame: pd.DataFrame) -> pd.DataFrame:
    """Mean and std (over seeds, ddof 1) of every metric per env and method."""
    metrics = ["success_rate", "collision_rate", "collisions_per_episode"]
    g = frame.groupby(["env", "method"], sort=False)[metrics]
    out = g.mean().join(g.std(ddof=1).add_suffix("_std")).join(g.size().rename("seeds"))
    return out


def bootstrap_interval(
    values: np.ndarray, resamples: int, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Two-level percentile bootstrap of the mean of ``values`` [seeds, episodes]."""
    rng = np.random.default_rng(seed)
    s, e = values.shape
    seeds = rng.integers(s, size=(resamples, s))
    episodes = rng.integers(e, size=(resamples, s, e))
    means = values[seeds[..., None], episodes].mean(axis=(1, 2))
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def outcome_intervals(episodes: list[dict], resamples: int) -> dict:
    """Success and collisions per episode of one cell: means and 95% bootstrap intervals.

    ``episodes``: one run's ``per_episode`` outcomes per seed
    (:meth:`cbfirl.rollout.Rollout.per_episode`), resampled seeds first, then episodes
    (:func:`bootstrap_interval`).
    """
    success = np.array([e["success"] for e in episodes], dtype=float)
    contacts = np.array([e["contacts"] for e in episodes], dtype=float)
    s_lo, s_hi = bootstrap_interval(success, resamples)
    c_lo, c_hi = bootstrap_interval(contacts, resamples)
    return {"seeds": len(episodes), "success_rate": success.mean(), "success_lo": s_lo,
            "success_hi": s_hi, "collisions_per_episode": contacts.mean(),
            "collisions_lo": c_lo, "collisions_hi": c_hi}  # fmt: skip


def _fmt(mean: float, std: float, bold: bool = False) -> str:
    text = f"{mean:.2f} ({std:.2f})" if not math.isnan(std) else f"{mean:.2f} (--)"
    return rf"\textbf{{{text}}}" if bold else text


def _estimate(values: np.ndarray, scale: float = 1.0, digits: int = 2) -> tuple[float, str]:
    """A cell's mean and its text with the 95% interval (:func:`studies.stats.interval`)."""
    mean = float(values.mean()) * scale
    if values.shape[0] < 2:
        return mean, f"{mean:.{digits}f} [--]"
    c = interval(values)
    return mean, f"{mean:.{digits}f} [{c.low * scale:.{digits}f}, {c.high * scale:.{digits}f}]"


def table1(episodes: pd.DataFrame, envs: list[str], methods: list[str], caption: str) -> str:
    """The paper's Table 1 with an AIRL+QP column, in booktabs, with 95% intervals.

    ``episodes``: the study's per-episode table. Success and collisions per episode: the
    mean and interval of a new run on new scenarios; the reduction of collisions against
    AIRL: the paired comparison on the same seeds and scenarios (:func:`studies.stats.compare`),
    its relative change's interval. The best of each row in bold (two decimals).
    """
    others = [m for m in methods if m != "airl"]
    k = len(methods)
    spec = "l" + "c" * k + "c" + "c" * k + ("c" + "c" * len(others) if others else "")
    head = (
        rf" & \multicolumn{{{k}}}{{c}}{{Success rate [95\% interval]}} &"
        rf" & \multicolumn{{{k}}}{{c}}{{Collisions per episode [95\% interval]}}"
    )
    rules = rf"\cmidrule(lr){{2-{k + 1}}} \cmidrule(lr){{{k + 3}-{2 * k + 2}}}"
    names = " & ".join(METHODS[m].label for m in methods)
    sub = f"Environment & {names} & & {names}"
    if others:
        head += rf" & & \multicolumn{{{len(others)}}}{{c}}{{Reduction of collisions vs AIRL}}"
        first = 2 * k + 4
        rules += rf" \cmidrule(lr){{{first}-{first + len(others) - 1}}}"
        sub += " & & " + " & ".join(METHODS[m].label for m in others)

    def bold(texts: dict[str, tuple[float, str]], best) -> list[str]:
        top = best(round(v, 2) for v, _ in texts.values())
        return [rf"\textbf{{{t}}}" if round(v, 2) == top else t for v, t in texts.values()]

    rows = []
    for env in envs:
        cell = episodes[episodes.env == env]
        tables = {m: {o: crossed(cell[cell.method == m], o) for o in ("success", "contacts")}
                  for m in methods}  # fmt: skip
        cells = [ENV_LABELS.get(env, env)]
        cells += bold({m: _estimate(tables[m]["success"]) for m in methods}, max)
        cells.append("")
        cells += bold({m: _estimate(tables[m]["contacts"]) for m in methods}, min)
        if others:
            gains = {}
            for m in others:
                a, b = tables[m]["contacts"], tables["airl"]["contacts"]
                if a.shape[0] < 2:
                    gain = -change(b.mean(), a.mean())
                    gains[m] = (gain, f"{gain:.1f}\\%")
                    continue
                c = compare(a, b)
                gains[m] = (-100 * c.ratio, f"{-100 * c.ratio:.1f}\\% [{-100 * c.ratio_high:.1f}, "
                            f"{-100 * c.ratio_low:.1f}]")  # fmt: skip
            cells.append("")
            cells += [t.replace("-", "$-$") for t in bold(gains, max)]
        rows.append(cells)
    return latex_table(spec, [head + r" \\", rules, sub + r" \\"], [Section(rows)],
                       caption=caption, label="tb:result", size="scriptsize",
                       column_separation="3pt")  # fmt: skip


def ci_table(episodes: pd.DataFrame, envs: list[str], methods: list[str], caption: str) -> str:
    """Mean and 95% interval (:func:`studies.stats.interval`) of each metric, per env and method.

    ``episodes``: the study's per-episode table (:func:`episodes`); a cell of one seed has
    no interval (``--``).
    """
    fields = {
        "success": "Success rate",
        "collided": "Collision rate",
        "contacts": "Collisions per episode",
    }
    sections = []
    for env in envs:
        rows = []
        for j, m in enumerate(methods):
            cell = episodes[(episodes.env == env) & (episodes.method == m)]
            cells = [ENV_LABELS.get(env, env) if j == 0 else "", METHODS[m].label]
            for f in fields:
                mean, c = cell_interval(cell, f)
                cells.append(f"{mean:.2f} [--]" if c is None
                             else f"{mean:.2f} [{c.low:.2f}, {c.high:.2f}]")  # fmt: skip
            rows.append(cells)
        sections.append(Section(rows))
    head = [["Environment", "Method", *fields.values()]]
    return latex_table("llccc", head, sections, caption=caption, label="tb:ci", size="scriptsize")


def terminal_table(stats: pd.DataFrame, envs: list[str], methods: list[str]) -> str:
    """The study's results as plain text, one line per env and method."""
    rows = []
    for env in envs:
        airl = stats.loc[(env, "airl"), "collisions_per_episode"]
        for m in methods:
            r = stats.loc[(env, m)]
            rows.append(
                {
                    "env": env,
                    "method": METHODS[m].label,
                    "seeds": int(r["seeds"]),
                    "success": _plain(r["success_rate"], r["success_rate_std"]),
                    "collision rate": _plain(r["collision_rate"], r["collision_rate_std"]),
                    "coll./episode": _plain(
                        r["collisions_per_episode"], r["collisions_per_episode_std"]
                    ),
                    "vs AIRL": ""
                    if m == "airl"
                    else f"{change(airl, r['collisions_per_episode']):+.1f}%",
                }
            )
    return pd.DataFrame(rows).to_string(index=False)


def markdown_table(stats: pd.DataFrame, envs: list[str], methods: list[str]) -> str:
    """Our results beside the paper's Table 1, as Markdown (for docs/results.md)."""
    lines = [
        "| env | method | success (ours) | success (paper) | collisions / episode (ours) "
        "| collisions / episode (paper) | change vs AIRL (ours) | (paper) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for env in envs:
        ours_airl = stats.loc[(env, "airl"), "collisions_per_episode"]
        paper = PAPER_TABLE_1.get(env, {})
        for m in methods:
            r = stats.loc[(env, m)]
            p = paper.get(m)
            ours = change(ours_airl, r["collisions_per_episode"])
            paper_change = (
                f"{change(paper['airl'][2], p[2]):+.1f}%" if p is not None and m != "airl" else ""
            )
            label = METHODS[m].label
            lines.append(
                f"| {env} | {label} | {_fmt(r['success_rate'], r['success_rate_std'])} | "
                f"{_fmt(p[0], p[1]) if p else 'n/a'} | "
                f"{_fmt(r['collisions_per_episode'], r['collisions_per_episode_std'])} | "
                f"{_fmt(p[2], p[3]) if p else 'n/a'} | "
                f"{'' if m == 'airl' else f'{ours:+.1f}%'} | {paper_change} |"
            )
    return "\n".join(lines) + "\n"


def _plain(mean: float, std: float) -> str:
    return f"{mean:.3f} ({std:.3f})" if not math.isnan(std) else f"{mean:.3f}"


def provenance(settings, profile: str, nodes, results, study_seconds: float, ran: int) -> dict:
    """Git commit, package versions, config, machine and wall times of a study.

    ``workers``: what computed its nodes (each distinct host, commit and versions, from
    the nodes' results), which on a dask cluster need not be this client's.
    """
    workers = {
        json.dumps(results[n]["worker"], sort_keys=True) for n in nodes if "worker" in results[n]
    }
    return {
        **git_state(),
        "versions": versions(*RECORDED_PACKAGES),
        "workers": [json.loads(w) for w in sorted(workers)],
        "profile": profile,
        "config": {
            "study": asdict(settings),
            "training": json.loads(json.dumps(asdict(TRAIN_PROFILES[settings.train_profile]))),
        },
        "machine": machine(),
        "study_wall_seconds": study_seconds,
        "runs_executed_now": ran,
        "runs": [
            {
                "kind": n.kind,
                "env": n.env,
                "seed": n.seed,
                "key": n.key,
                "seconds": results[n]["seconds"],
                **{
                    k: results[n][k]
                    for k in ("train_seconds", "filter_us_per_step", "heldout")
                    if results[n].get(k) is not None
                },
            }
            for n in nodes
        ],
    }


def reproduce(nodes, cache: Path, settings) -> str:
    """Markdown: per env and method, the command that reproduces its first seed's run.

    Each reads the run (and, for AIRL + QP, the barrier) from the study's cache; only
    the filter settings that differ from their config's defaults are flags.
    """
    first = min(n.seed for n in nodes if n.seed)

    def flags(spec: FilteredSpec) -> str:
        config = spec.config
        prefix = f"{FILTERS[spec.filter].slot}."
        return "".join(
            f" --{prefix}{name.replace('_', '-')} {value}"
            for name, value in asdict(config).items()
            if value != getattr(type(config)(), name)
        )

    lines = [
        f"Each cell above is a mean over seeds; seed {first}'s run of each method is "
        "reproduced from the study's cache by:",
        "",
    ]
    order = {kind: i for i, kind in enumerate(METHODS)}
    envs = list(dict.fromkeys(n.env for n in nodes))
    shown = [n for n in nodes if n.seed == first and n.kind in METHODS]
    for n in sorted(shown, key=lambda n: (envs.index(n.env), order[n.kind])):
        common = (f"--env {n.env} --episodes {reported_episodes(settings)} "
                  f"--seed {settings.eval_seed}")  # fmt: skip
        if isinstance(n.spec, FilteredSpec):
            deps = n.dep_folders(cache)
            policy = (
                f"--policy {deps[n.spec.policy]} "
                f"--filter {n.spec.filter} "
                f"--barrier {deps['barrier'] / 'barrier.pt'}{flags(n.spec)}"
            )
        else:
            policy = f"--policy {n.folder(cache)}"
        label = METHODS[n.kind].label
        lines.append(f"- {n.env}, {label}: `python -m cbfirl.evaluate {common} {policy}`")
    return "\n".join(lines) + "\n"


def latex_tables(frame: pd.DataFrame, table: pd.DataFrame, *, profile: str, episodes: int,
                 methods: list[str]) -> dict[str, str]:  # fmt: skip
    """The ablation's LaTeX tables by path under the output folder.

    Table 1 from ``frame`` (:func:`runs_frame`), the intervals from ``table``, its episodes.
    """
    envs = list(dict.fromkeys(frame.env))
    seeds = frame.seed.nunique()
    caption = (
        f"AIRL, CBFIRL and AIRL with the QP safety filter on the same learned barrier: "
        f"means over {seeds} training seed{'s' * (seeds > 1)} crossed with the same "
        f"{episodes} evaluation scenarios ({profile} profile), with 95\\% intervals of what a "
        f"new training run gives on new scenarios. Reduction: of collisions per episode "
        f"against AIRL, paired on the same seeds and scenarios, in percent."
    )
    ci_caption = (
        f"Means with 95\\% intervals of what a new training run gives on new scenarios: "
        f"{seeds} seeds crossed with the same {episodes} evaluation scenarios, "
        f"their variance components and Student-t degrees of freedom by Satterthwaite "
        f"({profile} profile)."
    )
    ci_caption += "".join(f" {METHODS[m].description}" for m in methods if METHODS[m].description)
    main = [m for m in methods if m in TABLE_1]
    return {
        "paper/tables/ablation.tex": table1(table, envs, main, caption),
        "paper/tables/ablation_ci.tex": ci_table(table, envs, methods, ci_caption),
    }


def write_outputs(
    out: Path,
    *,
    profile: str,
    settings,
    nodes,
    results,
    cache: Path,
    study_seconds: float,
    ran: int,
    methods: list[str],
    claims: tuple[Claim, ...] = (),
) -> None:
    """Write the study's CSV, JSON, tables and Markdown under ``out``; print its table.

    With them the per-episode table and ``claims``, those whose methods ran (on 2 seeds
    or more), computed.
    """
    envs = list(dict.fromkeys(n.env for n in nodes))
    shown = reported_results(nodes, results, settings)  # each method's reported numbers
    frame = runs_frame(nodes, shown)
    stats = summary(frame)
    write_text_atomic(
        out / "results" / "ablation.csv", frame.to_csv(index=False, float_format="%.6f")
    )
    table = episodes(frame, nodes, shown, settings.eval_seed)
    write_episodes(out / "results" / "ablation.episodes.csv.gz", table)
    claimed = evaluate_available(claims, table)
    write_claims(out / "results" / "ablation.claims.csv", claimed)
    meta = provenance(settings, profile, nodes, results, study_seconds, ran)
    write_text_atomic(out / "results" / "ablation.json", json.dumps(meta, indent=1) + "\n")
    for path, text in latex_tables(frame, table, profile=profile,
                                   episodes=reported_episodes(settings),
                                   methods=methods).items():  # fmt: skip
        write_text_atomic(out / path, text)
    markdown = markdown_table(stats, envs, methods) + "\n" + reproduce(nodes, cache, settings)
    markdown += "\n## The claims (paired on seeds and scenarios, Holm over the study)\n\n"
    markdown += claims_markdown(claimed)
    write_text_atomic(out / "results" / "ablation.md", markdown)
    print(terminal_table(stats, envs, methods))
