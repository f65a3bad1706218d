r"""The safety-success frontier: each method's success against its collisions as its knob moves.

Table 1 compares one operating point per method (CBFIRL at w = 1, the filter at
alpha = 5), but a method with a safety knob buys safety with success. Each curve here is
one method with its knob swept (:func:`curves`):

- CBFIRL (equation 4) over w in {0, 0.3, 1, 3, 10, 30}: w = 0 is the ablation's control,
  w = 1 its CBFIRL;
- CBFIRL with the authors' loss (:data:`cbfirl.cbf_loss.AUTHORS_LOSS`: their form over 32
  states; our stage otherwise: PPO, behaviour cloning, our barrier) over w in {10, 100, 1000};
- AIRL + QP over alpha in {1, 2, 5, 10, 20}, and over the slack weight rho in
  {10, 100, 1e3, 1e4} at alpha = 5 (Table 1's point: alpha = 5, rho = 1e3);
- CBFIRL + QP, CBFIRL's policy (w = 1) behind the filter, over alpha;
- each registered training stage deployed behind its filter (:mod:`cbfirl.stages` lists
  them), its policy trained with and evaluated behind the filter, over the stage's
  ``sweep`` of the filter's alpha;
- AIRL + predictive, AIRL behind the predictive safety filter
  (:mod:`solvers.predictive_filter`), over its alpha in {1, 2, 5, 10} (at most 1 / dt).

Every point is evaluated on the validation episodes (evaluation seed 1, the runs' 100)
and on the reported ones (seed 0; the paper profile's 500, the ablation's), and gets 95%
intervals on both axes of what a new training run gives on new scenarios
(:func:`studies.stats.interval`: the seeds crossed with the scenarios every run shares).
A method's operating point on an env is chosen on validation: the knob value with the
fewest collisions per episode among those whose success is at least AIRL's - 0.02
(:data:`TOLERANCE`). It is reported on seed 0 and compared, paired on
the same seeds and scenarios, with AIRL + QP at Table 1's point, the safest method we had:
the claim that it collides less is established or not after Holm's correction over the
table (:func:`against_table_1`). Every run is the ablation's own node where the ablation
has it (same keys), so a finished ablation is reused.

    python -m studies.frontier --profile smoke     # racecar-8, 1 seed, tiny budgets
    python -m studies.frontier                     # 3 envs, 5 seeds

Outputs (under ``--out``): ``results/frontier.{csv,json,md}``, every episode
(``results/frontier.episodes.csv.gz``), the claims (``results/frontier.claims.csv``),
``paper/figures/frontier.{pdf,png}`` and ``paper/tables/frontier.tex``.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from cbfirl.cbf_loss import AUTHORS_LOSS  # noqa: E402
from cbfirl.envs import ENV_NAMES, PAPER_ENVS  # noqa: E402
from cbfirl.io import write_text_atomic  # noqa: E402
from cbfirl.stages import stages  # noqa: E402
from cbfirl.train import PROFILES as TRAIN_PROFILES  # noqa: E402
from studies.claims import ESTABLISHED, Claim, evaluate_available, holds, write_claims  # noqa: E402
from studies.command import every_node, own_study_main, register_study, run_own_study  # noqa: E402
from studies.episodes import interval_columns, rows_frame, write_episodes  # noqa: E402
from studies.figures import save_figure  # noqa: E402
from studies.methods import METHODS, FilteredMethod, Scope, TrainedMethod  # noqa: E402
from studies.nodes import (  # noqa: E402
    airl_node,
    barrier_node,
    data_node,
    evaluation_node,
    report_node,
    reported_evaluation,
    run_evaluation,
)
from studies.profiles import StudyProfile, reported_episodes, smoke_profile  # noqa: E402
from studies.report import ENV_LABELS, provenance  # noqa: E402
from studies.tables import Section, latex_table  # noqa: E402


@dataclass(frozen=True)
class Curve:
    """One method with its safety knob: the runs of one line of the frontier."""

    name: str
    """Identifier in the results (``cbfirl-authors``)."""
    label: str
    """How tables and the figure name it."""
    method: str
    """The ablation's method: a trained one (``cbfirl``) or a filtered one (``airl+qp``, ...)."""
    knob: str
    """The swept field: of ``CBFIRLConfig`` (a trained method) or of the filter's config."""
    values: tuple[float, ...]
    """The knob's values, in the order the curve joins them."""
    stage: dict = field(default_factory=dict)
    """Changes of the CBFIRL stage beyond the knob (the authors' loss)."""


_FIRST = [
    Curve("cbfirl", "CBFIRL", "cbfirl", "weight", (0.0, 0.3, 1.0, 3.0, 10.0, 30.0)),
    Curve("cbfirl-authors", "CBFIRL, authors' loss", "cbfirl", "weight", (10.0, 100.0, 1000.0),
          stage={k: v for k, v in AUTHORS_LOSS.items() if k != "weight"}),
    Curve("airl+qp", "AIRL+QP", "airl+qp", "alpha", (1.0, 2.0, 5.0, 10.0, 20.0)),
    Curve("airl+qp-slack", "AIRL+QP, slack weight", "airl+qp", "slack_weight",
          (10.0, 100.0, 1e3, 1e4)),
    Curve("cbfirl+qp", "CBFIRL+QP", "cbfirl+qp", "alpha", (1.0, 2.0, 5.0, 10.0, 20.0)),
]  # fmt: skip
_LAST = [
    Curve("airl+predictive", "AIRL+predictive", "airl+predictive", "alpha", (1.0, 2.0, 5.0, 10.0)),
]  # fmt: skip
_REGISTERED: list[Curve] = []


def curves() -> list[Curve]:
    """The frontier's curves: ours, each deployed stage's ``sweep``, then registered ones."""
    deployed = [
        Curve(f"airl+{s.name}", s.deployed_label, f"airl+{s.name}", *s.sweep)
        for s in stages().values()
        if s.sweep is not None
    ]
    return [*_FIRST, *deployed, *_LAST, *_REGISTERED]


def register_curve(curve: Curve) -> None:
    """Add a curve to the frontier: a method's knob swept (of :mod:`studies.methods`)."""
    if curve.name in {c.name for c in curves()}:
        raise ValueError(f"the frontier already has a curve {curve.name!r}")
    _REGISTERED.append(curve)


SYMBOLS = {"weight": "w", "alpha": "alpha", "slack_weight": "rho"}
"""How a knob is written in tables."""
AIRL = "airl"
"""The reference point: AIRL, no knob."""
TABLE_1 = ("airl+qp", 5.0)
"""AIRL + QP at Table 1's point (the filter's default alpha and slack weight)."""
TOLERANCE = 0.02
"""A method's operating point keeps success at least AIRL's minus this: within noise of it."""
VALIDATION, REPORTED = 1, 0
"""Evaluation seeds: operating points are chosen on 1, the tables report 0."""
READINGS = (
    *(Claim(f"frontier.predictive-succeeds-more-than-table-1.{env}", "AIRL+predictive at "
            "alpha = 2 succeeds more than AIRL+QP at Table 1's point", env, "airl+predictive@2",
            "airl+qp@5", "success", "greater") for env in PAPER_ENVS),
    Claim("frontier.qp-loop-succeeds-more.racecar-16", "AIRL+QP-loop succeeds more than AIRL+QP, "
          "both at alpha = 1", "racecar-16", "airl+qp-loop@1", "airl+qp@1", "success", "greater"),
)  # fmt: skip
"""The claims the docs' frontier readings make beyond :func:`against_table_1`'s."""
PROFILES = {
    "paper": StudyProfile(seeds=5, report_episodes=500, out="."),  # the ablation's scenarios
    "smoke": smoke_profile("frontier"),
}
ENVS = {"paper": PAPER_ENVS, "smoke": ("racecar-8",)}
"""The envs of each profile (the smoke profile's one env keeps it under two minutes)."""


def build_nodes(profile: StudyProfile, envs: list[str], seeds: list[int]) -> tuple[list, list]:
    """The study's nodes, and its points as rows (env, curve, value, seed, eval seed, node).

    A training run's reported point is its evaluation on the profile's reported episodes of
    seed 0 (its own where the profile sets no ``report_episodes``: the ablation's runs
    evaluate on seed 0); an ``evaluation`` node gives its validation point. A filtered
    point is its own node per evaluation seed, on the validation episodes or the reported.
    """
    train = TRAIN_PROFILES[profile.train_profile]
    evaluation = run_evaluation(profile, REPORTED)
    on = {VALIDATION: run_evaluation(profile, VALIDATION),
          REPORTED: reported_evaluation(profile, REPORTED)}  # fmt: skip
    nodes, rows = [], []
    for env in envs:
        data = data_node(profile, env)
        barrier = barrier_node(data, train.barrier)
        nodes += [data, barrier]
        for seed in seeds:
            airl = airl_node(evaluation, train.airl, data, seed)
            runs = [(AIRL, math.nan, airl)]  # (curve, value, training run)
            scope = Scope(profile, train, evaluation, data, barrier, seed)
            for curve in curves():
                method = METHODS[curve.method]
                for value in curve.values:
                    if isinstance(method, TrainedMethod):  # the knob is of its stage
                        stage = replace(train.cbfirl, **curve.stage, **{curve.knob: value})
                        at = replace(scope, train=replace(train, cbfirl=stage))
                        runs.append((curve.name, value, method.build(at, {"airl": airl})))
                        continue
                    flt = replace(method.config(profile), **{curve.knob: value})
                    # a stage with a filter is trained with the one it is evaluated behind
                    needed = METHODS[method.policy]
                    policy = needed.build(replace(scope, filter=flt), {"airl": airl})
                    nodes.append(policy)
                    for eval_seed in (VALIDATION, REPORTED):
                        node = method.node_for(flt, on[eval_seed], policy, barrier)
                        nodes.append(node)
                        rows.append((env, curve.name, value, seed, eval_seed, node))
            for curve, value, run in runs:
                check = evaluation_node(run, profile, protocol="ours", eval_seed=VALIDATION)
                reported = report_node(run, profile)
                nodes += [run, check, reported]
                rows += [(env, curve, value, seed, REPORTED, reported)]
                rows += [(env, curve, value, seed, VALIDATION, check)]
    return list(dict.fromkeys(nodes)), rows  # each node once (Node equality is by key)


def frame(rows, results) -> pd.DataFrame:
    """One row per point and seed: env, curve, knob value, seed, eval seed, metrics."""
    return pd.DataFrame([
        {"env": env, "curve": curve, "value": value, "seed": seed, "eval_seed": eval_seed,
         "success_rate": results[node]["success_rate"],
         "collisions_per_episode": results[node]["collisions_per_episode"]}
        for env, curve, value, seed, eval_seed, node in rows
    ])  # fmt: skip


def episodes(rows, results) -> pd.DataFrame:
    """Every episode of every point (:mod:`studies.episodes`), in the order of ``rows``.

    Its cells: env, curve, the knob's value (none for AIRL), training seed, evaluation seed.
    """
    return rows_frame(("env", "curve", "value", "seed", "eval_seed"), rows, results)


def points(table: pd.DataFrame) -> pd.DataFrame:
    """Each point's means with 95% intervals on both axes (:func:`studies.stats.interval`).

    A point is one (env, curve, value, evaluation seed) of ``table`` (:func:`episodes`); its
    interval is of a new training run on new scenarios, from the seeds crossed with the
    scenarios; one seed gives none (NaN).
    """
    out = []
    for (env, curve, value, eval_seed), cell in table.groupby(
        ["env", "curve", "value", "eval_seed"], sort=False, dropna=False
    ):
        row = {"env": env, "curve": curve, "value": value, "eval_seed": eval_seed,
               "seeds": cell.seed.nunique()}  # fmt: skip
        row |= interval_columns(cell, "success", "success_rate", "success")
        row |= interval_columns(cell, "contacts", "collisions_per_episode", "collisions")
        out.append(row)
    # envs as ENV_NAMES, curves as curves(), knob values in their curve's order
    order = {name: i for i, name in enumerate([*ENV_NAMES, AIRL, *(c.name for c in curves())])}
    pts = pd.DataFrame(out).sort_values(["env", "curve"], key=lambda c: c.map(order), kind="stable")
    return pts.reset_index(drop=True)


def operating_points(pts: pd.DataFrame) -> pd.DataFrame:
    """Each method's chosen point per env (validation), and how it reports (seed 0).

    ``value`` is NaN where no knob value keeps success within :data:`TOLERANCE` of AIRL's
    on validation. The choice is a selection, on the validation episodes; what the chosen
    point is claimed to do is tested on the reported ones (:func:`against_table_1`, which
    fills the :data:`AGAINST_COLUMNS`).
    """
    out = []
    for env in dict.fromkeys(pts.env):
        p = pts[pts.env == env]
        airl_val, airl_rep = (p[(p.curve == AIRL) & (p.eval_seed == s)].iloc[0]
                              for s in (VALIDATION, REPORTED))  # fmt: skip
        p = p[p.curve != AIRL]
        val, rep = (
            p[p.eval_seed == s].set_index(["curve", "value"]) for s in (VALIDATION, REPORTED)
        )
        table_1 = rep.loc[TABLE_1] if TABLE_1 in rep.index else None
        for curve in curves():
            if curve.name not in val.index.get_level_values(0):
                continue
            v = val.loc[curve.name]
            kept = v[v.success_rate >= airl_val.success_rate - TOLERANCE]
            row = {"env": env, "curve": curve.name, "value": math.nan,
                   "airl_success": airl_rep.success_rate,
                   "airl_collisions": airl_rep.collisions_per_episode}  # fmt: skip
            if table_1 is not None:
                row["table_1_collisions"] = table_1.collisions_per_episode
                row["table_1_success"] = table_1.success_rate
            if len(kept):
                # the fewest collisions; a tie goes to the first of the curve's values
                value = kept.collisions_per_episode.idxmin()
                chosen = rep.loc[(curve.name, value)]
                row |= {"value": value, **chosen[list(POINT_COLUMNS)].to_dict()}
            out.append(row)
    return pd.DataFrame(out).reindex(columns=[*OPERATING_COLUMNS, *AGAINST_COLUMNS])


def _point(curve: str, value: float) -> str:
    """A point's name in the claims: ``airl+qp@5``."""
    return curve if curve == AIRL else f"{curve}@{value:g}"


def against_table_1(ops: pd.DataFrame, table: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Each operating point against AIRL + QP at Table 1's point, paired, on reported episodes.

    The claim of each (:class:`studies.claims.Claim`): it collides less, on the same seeds
    and scenarios, Holm over these and the :data:`READINGS`. Returns ``ops`` with the
    difference of collisions per episode, its interval, the adjusted p and the verdict
    (``fewer``; ``more`` where the interval lies above 0 at that p; else ``not
    established``), and the claims' table.
    """
    reported = table[table.eval_seed == REPORTED]
    reported = reported.assign(point=[_point(c, v) for c, v in zip(reported.curve, reported.value,
                                                                   strict=True)])  # fmt: skip
    table_1 = _point(*TABLE_1)
    claims = {
        i: Claim(f"frontier.{r.curve}-fewer-than-table-1.{r.env}",
                 f"{_label(r.curve)} at its operating point collides less than AIRL+QP at "
                 "Table 1's point", r.env, _point(r.curve, r.value), table_1, "contacts", "less")
        for i, r in ops.iterrows() if not math.isnan(r.value) and (r.curve, r.value) != TABLE_1
    }  # fmt: skip
    # those whose two points ran on 2 seeds or more: a difference's interval
    verdicts = evaluate_available([*claims.values(), *READINGS], reported, column="point")
    by_id = verdicts.set_index("id")
    ops = ops.copy()
    ops["vs_table_1_verdict"] = ops.vs_table_1_verdict.astype(object)
    for i, claim in claims.items():
        if claim.id not in by_id.index:
            continue
        v = by_id.loc[claim.id]
        more = holds("greater", v)
        ops.loc[i, list(AGAINST_COLUMNS)] = (
            v.difference, v.difference_low, v.difference_high, v.p_holm,
            "fewer" if v.verdict == ESTABLISHED else "more" if more else "not established",
        )  # fmt: skip
    return ops, verdicts


POINT_COLUMNS = (
    "success_rate", "success_lo", "success_hi", "collisions_per_episode", "collisions_lo",
    "collisions_hi",
)  # fmt: skip
OPERATING_COLUMNS = (
    "env", "curve", "value", *POINT_COLUMNS, "airl_success", "airl_collisions",
    "table_1_success", "table_1_collisions",
)  # fmt: skip
AGAINST_COLUMNS = (
    "vs_table_1", "vs_table_1_lo", "vs_table_1_hi", "vs_table_1_p", "vs_table_1_verdict",
)  # fmt: skip
""":func:`against_table_1`'s: the paired difference of collisions per episode, its interval,
Holm's p and the verdict."""


def _knob(curve: str, value: float) -> str:
    spec = next(c for c in curves() if c.name == curve)
    return f"{SYMBOLS.get(spec.knob, spec.knob)} = {value:g}"


def _label(curve: str) -> str:
    return "AIRL" if curve == AIRL else next(c.label for c in curves() if c.name == curve)


def _axes(r) -> tuple[str, str]:
    """A point's success and collisions per episode, each with its interval."""
    return (
        f"{r.success_rate:.2f} [{r.success_lo:.2f}, {r.success_hi:.2f}]",
        f"{r.collisions_per_episode:.2f} [{r.collisions_lo:.2f}, {r.collisions_hi:.2f}]",
    )


def _versus(r) -> str:
    """An operating point against Table 1's AIRL + QP: the difference, its interval, verdict."""
    if (r.curve, r.value) == TABLE_1:
        return "Table 1's point"
    if not isinstance(r.vs_table_1_verdict, str):
        return ""
    return (f"{r.vs_table_1:+.2f} [{r.vs_table_1_lo:+.2f}, {r.vs_table_1_hi:+.2f}], "
            f"{r.vs_table_1_verdict}")  # fmt: skip


def markdown(pts: pd.DataFrame, ops: pd.DataFrame) -> str:
    """The operating points and every point of every curve (reported episodes)."""
    lines = ["# The safety-success frontier", ""]
    lines += [
        f"Each method's operating point, chosen on the validation episodes (evaluation seed "
        f"{VALIDATION}): the knob value with the fewest collisions per episode among those whose "
        f"success is at least AIRL's - {TOLERANCE}; reported on seed {REPORTED} with 95% "
        "intervals of a new training run on new scenarios (seeds crossed with scenarios). "
        "*Against Table 1's AIRL+QP*: the difference of collisions per episode from AIRL+QP "
        "at alpha = 5, paired on the same seeds and scenarios, with its interval and the "
        "verdict of the claim that it collides less (Holm over the table; *more* where the "
        "interval lies above 0; results/frontier.claims.csv).",
        "",
    ]
    lines += [
        "| env | method | chosen | success | collisions / episode | against Table 1's AIRL+QP |"
    ]
    lines += ["| --- | --- | --- | --- | --- | --- |"]
    for r in ops.itertuples():
        if math.isnan(r.value):
            lines.append(f"| {r.env} | {_label(r.curve)} | none keeps AIRL's success | | | |")
            continue
        lines.append(
            f"| {r.env} | {_label(r.curve)} | {_knob(r.curve, r.value)} | "
            f"{' | '.join(_axes(r))} | {_versus(r)} |"
        )
    lines.append("")
    for env in dict.fromkeys(ops.env):
        r = ops[ops.env == env].iloc[0]
        lines.append(
            f"{env}: AIRL {r.airl_success:.2f} success, {r.airl_collisions:.2f} collisions per "
            f"episode; AIRL+QP at Table 1's point {r.table_1_success:.2f} and "
            f"{r.table_1_collisions:.2f}."
        )
    lines.append("")
    for env, p in pts[pts.eval_seed == REPORTED].groupby("env", sort=False):
        lines += [f"## {env}: every point (reported episodes)", ""]
        lines += ["| method | knob | success | collisions / episode |", "| --- | --- | --- | --- |"]
        for r in p.itertuples():
            knob = "" if r.curve == AIRL else _knob(r.curve, r.value)
            lines.append(f"| {_label(r.curve)} | {knob} | {' | '.join(_axes(r))} |")
        lines.append("")
    return "\n".join(lines)


def latex(ops: pd.DataFrame, episodes: int, seeds: int) -> str:
    """A booktabs table of every method's operating point per env."""
    sections = []
    for env in dict.fromkeys(ops.env):
        first = ops[ops.env == env].iloc[0]
        title = (
            f"{ENV_LABELS.get(env, env)}: AIRL {first.airl_success:.2f} success, "
            f"{first.airl_collisions:.2f} collisions; AIRL+QP at $\\alpha = 5$: "
            f"{first.table_1_success:.2f}, {first.table_1_collisions:.2f}"
        )
        rows = []
        for r in ops[ops.env == env].itertuples():
            if math.isnan(r.value):
                rows.append([_label(r.curve), "none", "", "", ""])
                continue
            knob = _knob(r.curve, r.value).replace("alpha", "\\alpha").replace("rho", "\\rho")
            rows.append([_label(r.curve), f"${knob}$", *_axes(r),
                         _versus(r).replace("Table 1's point", "Table~1's point")])  # fmt: skip
        sections.append(Section(rows, title))
    head = [["method", "chosen", "success", "collisions / episode", "against AIRL+QP"]]
    caption = (
        "Each method's operating point: the knob value with the fewest collisions per episode "
        f"at success at least AIRL's $-\\,{TOLERANCE}$, chosen on validation episodes and "
        f"reported on {episodes} others per seed ({seeds} seeds; 95\\% intervals of a new "
        "training run on new scenarios). Last column: the difference of collisions per episode "
        "from AIRL+QP at Table~1's point on the same seeds and scenarios, its interval, and "
        "whether fewer is established (Holm over the table)."
    )
    return latex_table("lllll", head, sections, caption=caption, label="tab:frontier")


def figure(pts: pd.DataFrame, folder: Path) -> None:
    """Success (x) against collisions per episode (y), a column per env, a curve per method.

    The top row holds every curve; the bottom one the filtered methods alone, on axes
    fitted to them: they crowd one corner of the top row.
    """
    rep = pts[pts.eval_seed == REPORTED]
    envs = list(dict.fromkeys(rep.env))
    fig, axes = plt.subplots(2, len(envs), figsize=(4.2 * len(envs), 7.0), squeeze=False)
    every = curves()
    colours = dict(zip([c.name for c in every], plt.get_cmap("tab10").colors, strict=False))
    filtered = [c for c in every if isinstance(METHODS[c.method], FilteredMethod)]
    knob_labels = {}  # per axes, placed once the layout is final
    for column, env in enumerate(envs):
        p = rep[rep.env == env]
        airl = p[p.curve == AIRL].iloc[0]
        for ax, shown in ((axes[0][column], every), (axes[1][column], filtered)):
            bar = f"AIRL's success - {TOLERANCE:g} (the least an operating point keeps)"
            ax.axvline(airl.success_rate - TOLERANCE, color="0.6", ls="--", lw=0.8, label=bar)
            knob_labels[ax] = []
            for curve in shown:
                c = p[p.curve == curve.name]
                if len(c):
                    points = c.set_index("value").loc[list(curve.values)].reset_index()
                    knob_labels[ax] += _curve(ax, points, colours[curve.name], curve.label)
            ax.plot(airl.success_rate, airl.collisions_per_episode, "k*", ms=9, label="AIRL")
            ax.set_xlabel("success rate")
            ax.grid(alpha=0.3)
        axes[0][column].set_title(ENV_LABELS.get(env, env), fontsize=10)
        zoom = p[p.curve.isin([c.name for c in filtered])]
        if len(zoom):
            least = zoom.success_lo.fillna(zoom.success_rate).min()
            axes[1][column].set_xlim(min(least, airl.success_rate) - 0.02, 1.0)
            top = zoom.collisions_hi.fillna(zoom.collisions_per_episode).max() * 1.1 + 0.01
            axes[1][column].set_ylim(-0.03 * top, top)  # points at 0 shown whole
            axes[1][column].set_title("the filters", fontsize=9)
    for row in axes:
        row[0].set_ylabel("collisions per episode")
    handles, names = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=7, loc="lower center", ncol=4, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.canvas.draw()  # the final layout, in whose display units the labels are kept apart
    for ax, labels in knob_labels.items():
        _place_labels(ax, labels)
    save_figure(fig, folder, "frontier")


def _curve(ax, c: pd.DataFrame, colour, label: str) -> list[tuple]:
    """One curve: its points with both intervals; returns its knob values' labels."""
    ax.errorbar(
        c.success_rate, c.collisions_per_episode,
        # a point of one seed has no interval: no bar
        xerr=[(c.success_rate - c.success_lo).fillna(0), (c.success_hi - c.success_rate).fillna(0)],
        yerr=[(c.collisions_per_episode - c.collisions_lo).fillna(0),
              (c.collisions_hi - c.collisions_per_episode).fillna(0)],
        marker="o", ms=3.5, lw=1.2, elinewidth=0.6, capsize=1.5, color=colour, label=label,
    )  # fmt: skip
    return [(r.success_rate, r.collisions_per_episode, f"{r.value:g}", colour)
            for r in c.itertuples()]  # fmt: skip


LABEL_OFFSETS = [(3, 3), (3, -8), (-3, 3), (-3, -8), (3, 10), (-3, 10), (3, -15), (-3, -15),
                 (10, -2), (-10, -2), (12, 8), (-12, 8), (12, -12), (-12, -12)]  # fmt: skip
"""Where a knob value's label may go, in points from its point, in order of preference
(a negative x offset puts the label's right edge there)."""
LABEL_SIZE = 5.5
"""The labels' font size in points; a label is taken as 0.6 of it wide per character."""


def _place_labels(ax, labels: list[tuple]) -> None:
    """Write each knob value beside its point, in its curve's colour, clear of the others.

    Greedy, in the order given: a label takes the first of :data:`LABEL_OFFSETS` whose box
    overlaps no label placed before it (else the first offset). Boxes in display units,
    so that the rule holds at any axis scale.
    """
    scale = ax.figure.dpi / 72  # points to pixels
    placed: list[tuple[float, float, float, float]] = []
    for x, y, text, colour in labels:
        base = ax.transData.transform((x, y)) / scale  # in points
        width, height = 0.6 * LABEL_SIZE * len(text), LABEL_SIZE
        chosen, box = LABEL_OFFSETS[0], None
        for dx, dy in LABEL_OFFSETS:
            left = base[0] + dx - (width if dx < 0 else 0)
            candidate = (left, base[1] + dy, left + width, base[1] + dy + height)
            if not any(_overlap(candidate, other) for other in placed):
                chosen, box = (dx, dy), candidate
                break
        if box is None:
            left = base[0] + chosen[0]
            box = (left, base[1] + chosen[1], left + width, base[1] + chosen[1] + height)
        placed.append(box)
        ax.annotate(text, (x, y), fontsize=LABEL_SIZE, xytext=chosen, textcoords="offset points",
                    ha="right" if chosen[0] < 0 else "left", color=colour)  # fmt: skip


def _overlap(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Whether two boxes (left, bottom, right, top) overlap."""
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def reachable(profile: str, envs: Sequence[str] | None = None) -> list:
    """Every node of the study on profile ``profile`` (:mod:`studies.cache` keeps them)."""
    return every_node(PROFILES, build_nodes, profile, envs)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    return own_study_main(
        argv,
        prog="python -m studies.frontier",
        description="Sweep each method's safety knob (CBFIRL's w, with our loss and the "
        "authors'; the QP filter's alpha and slack weight, behind AIRL, behind CBFIRL and "
        "behind the policy trained with it; the predictive filter's alpha), evaluate "
        "every point on validation and reported episodes, choose each method's operating "
        "point at AIRL's success on validation and report it (results/frontier.*, "
        "paper/figures/frontier.*, paper/tables/frontier.tex). Runs are cached with the "
        "ablation's and reused from it.",
        profiles=PROFILES,
        envs=ENVS,
        run=_run,
    )


def _run(args) -> int:
    study = run_own_study(args, PROFILES, ENVS, build_nodes, "frontier")
    profile, rows, results, out, seeds = (
        study.profile, study.rows, study.results, study.out, study.seeds
    )  # fmt: skip
    df = frame(rows, results)
    table = episodes(rows, results)
    pts = points(table)
    ops, claims = against_table_1(operating_points(pts), table)
    meta = provenance(profile, args.profile, study.nodes, results, study.seconds, len(study.ran))
    meta["envs"], meta["seeds"] = study.envs, seeds
    meta["curves"] = [
        {"name": c.name, "method": c.method, "knob": c.knob, "values": c.values, "stage": c.stage}
        for c in curves()
    ]
    meta["operating_points"] = json.loads(ops.to_json(orient="records"))
    write_text_atomic(out / "results/frontier.csv", df.to_csv(index=False, float_format="%.6g"))
    write_episodes(out / "results/frontier.episodes.csv.gz", table)
    write_claims(out / "results/frontier.claims.csv", claims)
    write_text_atomic(out / "results/frontier.json", json.dumps(meta, indent=1) + "\n")
    write_text_atomic(out / "results/frontier.md", markdown(pts, ops) + "\n")
    tex = latex(ops, reported_episodes(profile), len(seeds))
    write_text_atomic(out / "paper/tables/frontier.tex", tex)
    figure(pts, out / "paper" / "figures")
    print(markdown(pts, ops))
    print(study.summary())
    return 0


register_study("frontier", PROFILES, reachable)

if __name__ == "__main__":
    sys.exit(main())
