r"""Safety without the oracle: obstacles whose intent is unknown, and scenes denser than training.

Every safety mechanism of Table 1 knows where the obstacles are going: each tracks its
goal, the goal is in the state, and the QP filter's L_f h, the predictive filter's plans
and the expert's shield use that drift. Here each is told only what a sensor gives, the
obstacles' positions and velocities (:mod:`solvers.obstacles`)::

    known              the obstacles' drift to their goals (the oracle; Table 1's)
    constant-velocity  each keeps the velocity it has now
    bounded            constant velocity and any acceleration up to a_max (robust)

and every method the ablation trains is evaluated again on *scenes* of its env it was not
trained on (:mod:`cbfirl.envs` variants): the obstacles' other behaviours (goal-switching,
noisy, pursuit; training's is lqr-to-goal), and more obstacles, on maps of the training
density and of twice it (:class:`Scenes`). The methods: AIRL and CBFIRL alone, AIRL behind
the QP filter and behind the predictive filter under each model, and the expert under
each model of its shield. No run is trained anew: the training runs are the ablation's
nodes (the same keys), and so are the evaluations of the known model on the training
scene, so a finished ablation is reused.

Every cell gets 95% intervals on success and on collisions per episode, of a new training
run on new scenarios (:mod:`studies.stats`: the seeds crossed with the scenarios every run
shares), on the ablation's reported episodes (evaluation seed 0); the study's findings are
claims (:func:`claims`), paired comparisons on the same seeds and scenarios with Holm's
correction over the study.

    python -m studies.robustness --profile smoke     # racecar-8, 1 seed, tiny budgets
    python -m studies.robustness                     # 3 envs, 5 seeds

Outputs (under ``--out``): ``results/robustness.{csv,json,md}``, every episode
(``results/robustness.episodes.csv.gz``), the claims (``results/robustness.claims.csv``),
``paper/tables/robustness.tex`` and ``paper/figures/robustness.{pdf,png}``.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from cbfirl.envs import BEHAVIOURS, PAPER_ENVS, density, get_setting, variant  # noqa: E402
from cbfirl.expert import ShieldConfig  # noqa: E402
from cbfirl.io import write_text_atomic  # noqa: E402
from cbfirl.train import PROFILES as TRAIN_PROFILES  # noqa: E402
from solvers.obstacles import DEFAULT_ACCELERATION, OBSTACLE_MODELS  # noqa: E402
from studies.claims import Claim, evaluate_available, write_claims  # noqa: E402
from studies.claims import markdown as claims_markdown  # noqa: E402
from studies.command import every_node, own_study_main, register_study, run_own_study  # noqa: E402
from studies.episodes import interval_columns, rows_frame, write_episodes  # noqa: E402
from studies.figures import save_figure  # noqa: E402
from studies.methods import METHODS  # noqa: E402
from studies.nodes import (  # noqa: E402
    airl_node,
    barrier_node,
    data_node,
    run_evaluation,
    scene_node,
    stage_node,
)
from studies.profiles import SMOKE_PREDICTIVE, StudyProfile  # noqa: E402
from studies.report import ENV_LABELS, provenance  # noqa: E402
from studies.tables import Section, latex_table  # noqa: E402

ALONE = "-"
"""The model column of a method with no safety mechanism of its own (AIRL, CBFIRL)."""
TRAINING = "lqr-to-goal"
"""The behaviour the runs were trained on."""
INTENT = "goal-switching"
"""The behaviour whose obstacles' intent no model can know: the headline question's."""
MODEL_LABELS = {"known": "known", "constant-velocity": "const. velocity",
                "bounded": f"bounded, a_max = {DEFAULT_ACCELERATION:g}", ALONE: ""}  # fmt: skip
BOUNDED = "bounded-"
"""The model name of the bounded QP filter at another a_max: ``bounded-0.5``."""


def labels() -> dict[str, str]:
    """How tables and the figure name the methods: the runs alone, the shielded, the expert."""
    shielded = [name for name, _ in Scenes().models if name in METHODS]
    return {**{m: METHODS[m].label for m in ("airl", "cbfirl", *shielded)}, "expert": "expert"}


def _model_label(model: str) -> str:
    if model.startswith(BOUNDED):
        return f"bounded, a_max = {model.removeprefix(BOUNDED)}"
    return MODEL_LABELS[model]


@dataclass(frozen=True)
class Scenes:
    """What the robustness study evaluates on: the scenes, and the obstacle models."""

    behaviours: tuple[str, ...] = BEHAVIOURS
    """The obstacles' behaviours, each a scene of every env at its training N."""
    denser: tuple[tuple[str, int, float], ...] = (
        ("racecar-8", 16, 1.0), ("racecar-8", 32, 1.0), ("racecar-8", 64, 1.0),
        ("racecar-8", 16, 2.0), ("racecar-8", 32, 2.0), ("racecar-8", 64, 2.0),
        ("drone-32", 64, 1.0),
    )  # fmt: skip
    """(env, obstacles, density relative to the env's): the denser scenes, each under the
    training behaviour. MACBF's test of scale: the same policy and barrier, more bodies.
    Where the env has fewer obstacles than observation slots (racecar-8: 8 of 12) the
    scene fills no more slots than training did (``observed_limit``): the policy never saw
    the others filled (docs/results.md)."""
    models: tuple[tuple[str, tuple[str, ...]], ...] = (
        ("airl+qp", OBSTACLE_MODELS),
        ("airl+predictive", ("known", "constant-velocity")),
        ("expert", OBSTACLE_MODELS),
    )
    """Each mechanism's obstacle models. The predictive filter's bounded model is left out:
    its tube, a_max t^2 / 2, is 1 map unit wide after its 1 s horizon at a_max = 2, and no
    plan keeps the condition on it (docs/results.md)."""
    bounds: tuple[float, ...] = (0.25, 0.5, 1.0)
    """Other a_max of the bounded QP filter than its default, on the training scene and the
    goal-switching one: what the robust filter costs in success as its bound shrinks."""


@dataclass(frozen=True)
class RobustnessProfile(StudyProfile):
    """A study profile (:class:`studies.profiles.StudyProfile`) with its scenes."""

    scenes: Scenes = field(default_factory=Scenes)
    """The scenes and the obstacle models evaluated."""


PROFILES = {
    "paper": RobustnessProfile(seeds=5, out="."),
    "smoke": RobustnessProfile(
        train_profile="smoke",
        seeds=1,
        episodes=20,
        predictive=SMOKE_PREDICTIVE,
        bootstrap=200,
        out="runs/robustness-smoke",
        scenes=Scenes(denser=(("racecar-8", 16, 1.0), ("racecar-8", 32, 1.0))),
    ),  # fmt: skip
}
ENVS = {"paper": PAPER_ENVS, "smoke": ("racecar-8",)}
"""The envs of each profile (the smoke profile's one env keeps it under two minutes)."""


def scenes_of(profile: RobustnessProfile, env: str) -> list[str]:
    """The scenes of ``env``: its behaviours, then its denser maps (canonical names).

    A denser map fills as many observation slots as the env's own did (:class:`Scenes`).
    """
    s, setting = profile.scenes, get_setting(env)
    names = [variant(env, behaviour=b) for b in s.behaviours]
    seen = (
        {"observed_limit": setting.num_obstacles}
        if setting.num_obstacles < setting.num_observed
        else {}
    )
    names += [variant(env, num_obstacles=n, density=d, **seen) for e, n, d in s.denser if e == env]
    return list(dict.fromkeys(names))


def build_nodes(profile: RobustnessProfile, envs: list[str], seeds: list[int]):
    """The study's nodes, and its cells as rows (env, scene, method, model, seed, node).

    On the training scene the known model's cells, and the runs alone, are the ablation's
    own nodes; every other cell is a scene node (:class:`studies.nodes.SceneSpec`).
    """
    train = TRAIN_PROFILES[profile.train_profile]
    evaluation = run_evaluation(profile)
    models = dict(profile.scenes.models)
    configs = {name: METHODS[name].config(profile) for name in models if name in METHODS}
    nodes, rows = [], []
    for env in envs:
        data = data_node(profile, env)
        barrier = barrier_node(data, train.barrier)
        nodes += [data, barrier]
        scenes = scenes_of(profile, env)
        for scene in scenes:
            for model in models.get("expert", ()):
                shield = ShieldConfig(obstacle_model=model)
                node = scene_node(scene, "expert", evaluation, env=env, config=shield)
                nodes.append(node)
                rows.append((env, scene, "expert", model, 0, node))
        for seed in seeds:
            airl = airl_node(evaluation, train.airl, data, seed)
            cbfirl = stage_node(evaluation, train.cbfirl, airl, barrier)
            nodes += [airl, cbfirl]
            for scene in scenes:
                for name, run in (("airl", airl), ("cbfirl", cbfirl)):
                    node = (
                        run
                        if scene == env
                        else scene_node(scene, name, evaluation, env=env, run=run)
                    )
                    nodes.append(node)
                    rows.append((env, scene, name, ALONE, seed, node))
                for name, config in configs.items():
                    method = METHODS[name]
                    for model in models.get(name, ()):
                        flt = replace(config, obstacle_model=model)
                        if scene == env and model == "known":  # the ablation's own
                            node = method.node_for(flt, evaluation, airl, barrier)
                        else:
                            node = scene_node(
                                scene, name, evaluation, env=env, run=airl, barrier=barrier,
                                filter=method.filter, config=flt,
                            )  # fmt: skip
                        nodes.append(node)
                        rows.append((env, scene, name, model, seed, node))
                if scene not in (env, variant(env, behaviour=INTENT)):
                    continue
                for a_max in profile.scenes.bounds:  # the robust QP filter's price in success
                    flt = replace(profile.filter, obstacle_model="bounded",
                                  obstacle_acceleration=a_max)  # fmt: skip
                    node = scene_node(
                        scene, "airl+qp", evaluation, env=env, run=airl, barrier=barrier,
                        filter="qp", config=flt,
                    )  # fmt: skip
                    nodes.append(node)
                    rows.append((env, scene, "airl+qp", f"{BOUNDED}{a_max:g}", seed, node))
    return list(dict.fromkeys(nodes)), rows  # each node once (Node equality is by key)


def describe(scene: str, env: str) -> dict:
    """A scene's behaviour, obstacle count and density relative to its env's."""
    setting = get_setting(scene)
    ratio = density(setting) / density(get_setting(env))
    return {"behaviour": setting.behaviour, "obstacles": setting.num_obstacles,
            "density": round(ratio, 9)}  # fmt: skip


def frame(rows, results) -> pd.DataFrame:
    """One row per cell and seed: env, scene (described), method, model, seed, metrics."""
    return pd.DataFrame(
        [
            {"env": env, "scene": scene, **describe(scene, env), "method": method,
             "model": model, "seed": seed,
             "success_rate": results[node]["success_rate"],
             "collisions_per_episode": results[node]["collisions_per_episode"]}
            for env, scene, method, model, seed, node in rows
        ]
    )  # fmt: skip


def episodes(rows, results, eval_seed: int) -> pd.DataFrame:
    """Every episode of every cell (:mod:`studies.episodes`), in the order of ``rows``.

    Its cells: env, scene, method, obstacle model, training seed (0: the expert's one run).
    """
    columns = ("env", "scene", "method", "model", "seed")
    return rows_frame(columns, rows, results, eval_seed=eval_seed)


def cells(table: pd.DataFrame) -> pd.DataFrame:
    """Each cell's means with 95% intervals of success and collisions per episode.

    A trained method's interval is of a new training run on new scenarios
    (:func:`studies.stats.interval`, NaN for one seed); the expert's, one run with no
    training seed, of new scenarios (:func:`studies.stats.scenario_interval`).
    """
    out = []
    for (env, scene, method, model), cell in table.groupby(["env", "scene", "method", "model"],
                                                           sort=False):  # fmt: skip
        row = {"env": env, "scene": scene, **describe(scene, env), "method": method,
               "model": model, "seeds": cell.seed.nunique()}  # fmt: skip
        row |= interval_columns(cell, "success", "success_rate", "success")
        row |= interval_columns(cell, "contacts", "collisions_per_episode", "collisions")
        out.append(row)
    return pd.DataFrame(out)


def _cell_name(method: str, model: str, scene: str) -> str:
    """A cell's name in the claims: ``airl+qp/known@racecar-8:behaviour=goal-switching``."""
    return f"{method}/{model}@{scene}"


def claims(envs: Sequence[str]) -> list[Claim]:
    """The study's claims on each env, each a paired comparison on the same seeds and scenarios.

    Under goal-switching obstacles: each filter with constant velocity against the known
    model, the predictive filter against the QP filter (both constant velocity), the
    bounded QP filter against Table 1's AIRL+QP (known model, training scene) in collisions
    and success, CBFIRL against AIRL; under noise, the QP filter against the training scene.
    """
    out = []
    for env in envs:
        switching, noisy = variant(env, behaviour=INTENT), variant(env, behaviour="noisy")
        qp, qp_cv = _cell_name("airl+qp", "known", switching), _cell_name(
            "airl+qp", "constant-velocity", switching)  # fmt: skip
        pred, pred_cv = (_cell_name("airl+predictive", m, switching)
                         for m in ("known", "constant-velocity"))  # fmt: skip
        bounded, table_1 = _cell_name("airl+qp", "bounded", switching), _cell_name(
            "airl+qp", "known", env)  # fmt: skip
        intent = "under goal-switching obstacles"
        out += [Claim(f"robustness.{name}.{env}", text, env, a, b, outcome, kind) for
                name, text, a, b, outcome, kind in (
            ("qp-constant-velocity-vs-known", f"{intent} the QP filter collides more with "
             "constant velocity than with the known model", qp_cv, qp, "contacts", "greater"),
            ("predictive-constant-velocity-vs-known", f"{intent} the predictive filter "
             "collides more with constant velocity than with the known model", pred_cv, pred,
             "contacts", "greater"),
            ("predictive-vs-qp-constant-velocity", f"{intent}, both with constant velocity, "
             "the predictive filter collides more than the QP filter", pred_cv, qp_cv,
             "contacts", "greater"),
            ("qp-bounded-fewer-than-table-1", f"the bounded QP filter {intent} collides less "
             "than Table 1's AIRL+QP", bounded, table_1, "contacts", "less"),
            ("qp-bounded-costs-success", f"the bounded QP filter {intent} succeeds less than "
             "Table 1's AIRL+QP", bounded, table_1, "success", "less"),
            ("noise-raises-qp", "noise on the obstacles' inputs raises the QP filter's "
             "collisions", _cell_name("airl+qp", "known", noisy), table_1, "contacts",
             "greater"),
            ("cbfirl-fewer-than-airl", f"{intent} CBFIRL collides less than AIRL",
             _cell_name("cbfirl", ALONE, switching), _cell_name("airl", ALONE, switching),
             "contacts", "less"),
        )]  # fmt: skip
    return out


def computed_claims(table: pd.DataFrame) -> pd.DataFrame:
    """:func:`claims` whose cells the table has on 2 seeds or more, Holm over all of them."""
    named = table.assign(cell=[_cell_name(*k) for k in zip(table.method, table.model, table.scene,
                                                            strict=True)])  # fmt: skip
    return evaluate_available(claims(list(dict.fromkeys(table.env))), named, column="cell")


def _at_training(c: pd.DataFrame) -> pd.Series:
    """Which cells are of their env's own map: its number of obstacles, its density."""
    trained = c.env.map(lambda env: get_setting(env).num_obstacles)
    return (c.obstacles == trained) & (c.density == 1)


def _cell(r) -> str:
    return (f"{r.collisions_per_episode:.2f} [{r.collisions_lo:.2f}, {r.collisions_hi:.2f}]"
            f" / {r.success_rate:.2f}")  # fmt: skip


def _name(method: str, model: str) -> str:
    return labels()[method] + (f" ({_model_label(model)})" if model != ALONE else "")


def _lines(c: pd.DataFrame) -> list[tuple[str, str]]:
    """The (method, model) pairs of the cells, in the order of the tables."""
    order = {m: i for i, m in enumerate(labels())}
    models = {m: i for i, m in enumerate([ALONE, *OBSTACLE_MODELS])}

    def rank(model: str) -> tuple:  # the other bounds after the default, largest first
        if model.startswith(BOUNDED):
            return (len(models), -float(model.removeprefix(BOUNDED)))
        return (models[model], 0.0)

    pairs = dict.fromkeys(zip(c.method, c.model, strict=True))
    return sorted(pairs, key=lambda p: (order[p[0]], *rank(p[1])))


def answers(c: pd.DataFrame) -> pd.DataFrame:
    """The headline per env and mechanism, under goal-switching obstacles.

    The collisions per episode of each model and their ratio to the known model's; the
    bounded QP filter's against Table 1's AIRL+QP (the known model, training behaviour).
    """
    out = []
    base = c[c.behaviour.isin([INTENT, TRAINING]) & _at_training(c)]
    for env in dict.fromkeys(c.env):
        e = base[base.env == env]
        switching = e[e.behaviour == INTENT].set_index(["method", "model"])
        trained = e[e.behaviour == TRAINING].set_index(["method", "model"])
        table_1 = (
            trained.loc[("airl+qp", "known")] if ("airl+qp", "known") in trained.index else None
        )
        for method, model in _lines(e):
            if model == ALONE or (method, model) not in switching.index:
                continue
            r = switching.loc[(method, model)]
            known = (
                switching.loc[(method, "known")] if (method, "known") in switching.index else None
            )
            row = {"env": env, "method": method, "model": model,
                   "collisions_per_episode": r.collisions_per_episode,
                   "collisions_lo": r.collisions_lo, "collisions_hi": r.collisions_hi,
                   "success_rate": r.success_rate,
                   "known_collisions": math.nan if known is None else known.collisions_per_episode,
                   "table_1_collisions": math.nan, "table_1_success": math.nan}  # fmt: skip
            row["ratio_to_known"] = (
                row["collisions_per_episode"] / row["known_collisions"]
                if row["known_collisions"] > 0 else math.nan
            )  # fmt: skip
            if table_1 is not None:
                row["table_1_collisions"] = table_1.collisions_per_episode
                row["table_1_success"] = table_1.success_rate
            out.append(row)
    return pd.DataFrame(out)


def markdown(c: pd.DataFrame, ans: pd.DataFrame, episodes: int, seeds: int,
             claimed: pd.DataFrame | None = None) -> str:  # fmt: skip
    """The headline answers, the claims, the behaviours table and the denser scenes' table."""
    lines = ["# Safety without the oracle", ""]
    lines += [
        "Collisions per episode [95% interval of a new run on new scenarios] / success, "
        f"over {episodes} episodes of evaluation seed 0 per training seed ({seeds} seeds; "
        "the expert has none). Models: what a mechanism assumes of the obstacles (known: "
        "their drift to their goals, the oracle; const. velocity; bounded: any acceleration "
        "up to a_max).",
        "",
        f"## With the obstacles' intent unknown ({INTENT} obstacles)",
        "",
        "| env | mechanism | model | collisions / episode | success | x the known model's |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in ans.itertuples():
        ratio = "" if math.isnan(r.ratio_to_known) else f"{r.ratio_to_known:.2f}"
        lines.append(
            f"| {r.env} | {labels()[r.method]} | {_model_label(r.model)} | "
            f"{r.collisions_per_episode:.2f} [{r.collisions_lo:.2f}, {r.collisions_hi:.2f}] | "
            f"{r.success_rate:.2f} | {ratio} |"
        )
    lines.append("")
    for env, r in ans.groupby("env", sort=False):
        first = r.iloc[0]
        if not math.isnan(first.table_1_collisions):
            lines.append(
                f"{env}, Table 1's AIRL+QP (known model, {TRAINING} obstacles): "
                f"{first.table_1_collisions:.2f} collisions per episode at "
                f"{first.table_1_success:.2f} success."
            )
    lines.append("")
    if claimed is not None and len(claimed):
        lines += ["## The claims (paired on seeds and scenarios, Holm over the study)", ""]
        lines += [claims_markdown(claimed)]
    at_n = c[_at_training(c)]
    behaviours = list(dict.fromkeys(at_n.behaviour))
    for env in dict.fromkeys(c.env):
        e = at_n[at_n.env == env]
        lines += [f"## {env}: the obstacles' behaviours", ""]
        lines += ["| method | " + " | ".join(behaviours) + " |"]
        lines += ["| --- |" + " --- |" * len(behaviours)]
        for method, model in _lines(e):
            row = e[(e.method == method) & (e.model == model)].set_index("behaviour")
            cells_ = [_cell(row.loc[b]) if b in row.index else "" for b in behaviours]
            lines.append(f"| {_name(method, model)} | " + " | ".join(cells_) + " |")
        lines.append("")
        lines += _denser(c, env)
    return "\n".join(lines)


def _denser(c: pd.DataFrame, env: str) -> list[str]:
    """The denser scenes' table of ``env`` in Markdown lines (none with one map)."""
    dense = c[(c.env == env) & (c.behaviour == TRAINING) & ~c.model.str.startswith(BOUNDED)]
    if dense.obstacles.nunique() < 2:
        return []
    order = sorted(dict.fromkeys(zip(dense.density, dense.obstacles, strict=True)))
    lines = [f"## {env}: denser scenes ({TRAINING} obstacles)", ""]
    lines += ["| method | " + " | ".join(f"N = {n}, density x{d:g}" for d, n in order) + " |"]
    lines += ["| --- |" + " --- |" * len(order)]
    for method, model in _lines(dense):
        row = dense[(dense.method == method) & (dense.model == model)]
        row = row.set_index(["density", "obstacles"])
        cells_ = [_cell(row.loc[k]) if k in row.index else "" for k in order]
        lines.append(f"| {_name(method, model)} | " + " | ".join(cells_) + " |")
    return [*lines, ""]


def latex(c: pd.DataFrame, episodes: int, seeds: int) -> str:
    """A booktabs table: collisions per episode (success) per method and model, by behaviour."""
    at_n = c[_at_training(c)]
    behaviours = list(dict.fromkeys(at_n.behaviour))
    sections = []
    for env in dict.fromkeys(at_n.env):
        e = at_n[at_n.env == env]
        rows = []
        for method, model in _lines(e):
            row = e[(e.method == method) & (e.model == model)].set_index("behaviour")
            values = [
                f"{row.loc[b].collisions_per_episode:.2f} ({row.loc[b].success_rate:.2f})"
                if b in row.index else "" for b in behaviours
            ]  # fmt: skip
            rows.append([_name(method, model).replace("a_max", "$a_{\\max}$"), *values])
        sections.append(Section(rows, ENV_LABELS.get(env, env)))
    head = [["method (obstacle model)", *(b.replace("-", "\\mbox{-}") for b in behaviours)]]
    caption = (
        "Collisions per episode (success rate) with the obstacles' behaviour changed from "
        "training's (lqr-to-goal) and each safety mechanism's obstacle model: the known drift "
        "to their goals (the oracle), constant velocity, or bounded acceleration (robust). "
        f"{episodes} episodes per seed, {seeds} seeds; intervals in results/robustness.md."
    )
    return latex_table("l" + "c" * len(behaviours), head, sections, caption=caption,
                       label="tab:robustness")  # fmt: skip


STYLES = {"known": "-", "constant-velocity": "--", "bounded": ":", ALONE: "-"}
"""Each model's line style in the figure (a method has one colour)."""


def figure(c: pd.DataFrame, folder: Path) -> None:
    """Collisions per episode against obstacle count, a panel per env and density.

    One line per method and model, training's behaviour; the training scene is each
    line's first point. No figure where no env has a denser scene.
    """
    trained = c[(c.behaviour == TRAINING) & ~c.model.str.startswith(BOUNDED)]
    panels = []  # (env, density, its cells): the training scene opens every panel of its env
    for env in dict.fromkeys(trained.env):
        e = trained[trained.env == env]
        start = e[_at_training(e)]
        for d in sorted(set(e.density)):
            cells_ = pd.concat([start, e[(e.density == d) & ~_at_training(e)]])
            if cells_.obstacles.nunique() > 1:  # an env with no denser scene has no line
                panels.append((env, d, cells_))
    if not panels:
        return
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8), squeeze=False)
    colours = dict(zip(labels(), plt.get_cmap("tab10").colors, strict=False))
    for ax, (env, d, p) in zip(axes[0], panels, strict=True):
        for method, model in _lines(p):
            line = p[(p.method == method) & (p.model == model)].sort_values("obstacles")
            ax.errorbar(
                line.obstacles, line.collisions_per_episode,
                yerr=[line.collisions_per_episode - line.collisions_lo,
                      line.collisions_hi - line.collisions_per_episode],
                color=colours[method], ls=STYLES[model], marker="o", ms=3, lw=1.1,
                elinewidth=0.6, capsize=1.5, label=_name(method, model),
            )  # fmt: skip
        ax.set_xscale("log", base=2)
        ticks = sorted(set(p.obstacles))
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.set_xlabel("obstacles")
        ax.set_title(f"{env}'s runs, maps of {d:g}x its density", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("collisions per episode")
    handles, names = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=7, loc="lower center", ncol=5, frameon=False)
    fig.tight_layout(rect=(0, 0.16, 1, 1))
    save_figure(fig, folder, "robustness")


def reachable(profile: str, envs: Sequence[str] | None = None) -> list:
    """Every node of the study on profile ``profile`` (:mod:`studies.cache` keeps them)."""
    return every_node(PROFILES, build_nodes, profile, envs)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    return own_study_main(
        argv,
        prog="python -m studies.robustness",
        description="Evaluate the ablation's runs (AIRL, CBFIRL, AIRL+QP, AIRL+predictive) "
        "and the expert on scenes of their env they were not trained on (the obstacles "
        "switching goals, noisy, pursuing the agent; more obstacles, at the training "
        "density and at twice it) with each safety mechanism's obstacle model (known, "
        "constant-velocity, bounded), and write results/robustness.*, "
        "paper/tables/robustness.tex and paper/figures/robustness.*. Runs are the "
        "ablation's, cached and reused.",
        profiles=PROFILES,
        envs=ENVS,
        run=_run,
    )


def _run(args) -> int:
    study = run_own_study(args, PROFILES, ENVS, build_nodes, "robustness")
    profile, rows, results, out, seeds = (
        study.profile, study.rows, study.results, study.out, study.seeds
    )  # fmt: skip
    df = frame(rows, results)
    table = episodes(rows, results, profile.eval_seed)
    c = cells(table)
    claimed = computed_claims(table)
    ans = answers(c)
    meta = provenance(profile, args.profile, study.nodes, results, study.seconds, len(study.ran))
    meta["envs"], meta["seeds"] = study.envs, seeds
    meta["scenes"] = asdict(profile.scenes)
    meta["answers"] = json.loads(ans.to_json(orient="records"))
    meta["cells"] = json.loads(c.to_json(orient="records"))
    md = markdown(c, ans, profile.episodes, len(seeds), claimed)
    write_text_atomic(out / "results/robustness.csv", df.to_csv(index=False, float_format="%.6g"))
    write_episodes(out / "results/robustness.episodes.csv.gz", table)
    write_claims(out / "results/robustness.claims.csv", claimed)
    write_text_atomic(out / "results/robustness.json", json.dumps(meta, indent=1) + "\n")
    write_text_atomic(out / "results/robustness.md", md + "\n")
    write_text_atomic(out / "paper/tables/robustness.tex", latex(c, profile.episodes, len(seeds)))
    figure(c, out / "paper" / "figures")
    print(md)
    print(study.summary())
    return 0


register_study("robustness", PROFILES, reachable)

if __name__ == "__main__":
    sys.exit(main())
