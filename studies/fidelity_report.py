"""The fidelity study's tables: its Markdown, its LaTeX, the estimates they quote."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pandas as pd

from cbfirl.cbf_loss import STAGE_AIRL_FIELDS
from studies.fidelity_design import (
    DRONE_CELLS,
    PAPER,
    PROTOCOLS,
    REPORTED,
    VALIDATION,
    authors_barrier,
    cell_name,
    cell_stage,
)
from studies.nodes import (
    BarrierSpec,
)
from studies.tables import Section, latex_table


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
    with the stage's overrides, a nested config by its fields), the stage's own fields
    not already there, and the barrier's; a setting of theirs that differs between envs
    (their scripts', R_obs) is given per env.
    """
    ours = _settings(train, OURS, envs[0])
    theirs = {env: _settings(train, THEIRS, env) for env in envs}
    rows = []
    for key, value in ours.items():
        values = {env: t[key] for env, t in theirs.items()}
        if all(v == value for v in values.values()):
            continue
        text = _setting(values[envs[0]])
        if len(set(map(_setting, values.values()))) > 1:
            text = ", ".join(f"{_per_env(v)} ({env})" for env, v in values.items())
        rows.append((key, _setting(value), text))
    return rows


def _settings(train, cell: tuple[int, ...], env: str) -> dict:
    """A cell's settings on ``env`` by name: ``training.*``, ``stage.*``, ``barrier.*``."""
    stage = cell_stage(train, cell, env)
    generator = asdict(stage.stage_airl(train.airl))
    out = {}
    for k, v in generator.items():
        nested = v if isinstance(v, dict) else {"": v}
        out |= {f"training.{k}" + (f".{n}" if n else ""): x for n, x in nested.items()}
    moved = {*STAGE_AIRL_FIELDS, "max_kl"}  # the stage's fields that set AIRL's, above
    own = {k: v for k, v in asdict(stage).items() if k not in moved}
    out |= {f"stage.{k}": v for k, v in own.items()}
    barrier = authors_barrier(train.barrier, env, 0) if cell[3] else train.barrier
    return out | {f"barrier.{k}": v for k, v in asdict(barrier).items()}


def _per_env(value) -> str:
    """A setting in a per-env list: a float to 3 significant digits below 100."""
    return f"{value:.3g}" if isinstance(value, float) and abs(value) < 100 else _setting(value)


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
        "Collisions per episode of each cell against its w = 0 control and against AIRL,",
        "paired on the same seeds and scenarios (evaluation seed "
        f"{REPORTED}; settings are chosen on seed {VALIDATION}); a",
        "factor's main effect is how its authors' level changes its cells' ratios to their",
        "controls (the contrast of mean log ratios). 95% intervals of a new training run on",
        "new scenarios (seeds crossed with scenarios).",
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
            "``generator``: TRPO and its training settings, their script's per env; ``cloning``:",
            "bc_coef; ``barrier``: the barrier's). The drone has no script of theirs: it runs",
            "their cars' (racecar-8's). On the drone the authors' cell also runs at R_obs 1.0",
            "and with lookahead 3. Inputs outside the box: our env clips them (the squashed policy",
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
        f"A cell whose cut of collisions per episode by at least {chosen['reduction']:.0%} "
        f"against its w=0 control on {chosen['env']} is established (its interval's upper end "
        f"at most -{chosen['reduction']:.0%}) and whose loss of success of more than "
        f"{chosen['success']} against the control and against AIRL is excluded (the lower "
        "ends of the success differences) replaces our CBFIRL."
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
        rows = []
        for label, table, cell, what in ESTIMATES:
            texts = [estimate(tables[table], env, p, cell_name(cell), what)[0] for p in PROTOCOLS]
            if any(texts):
                rows.append(_escape([label, *texts]))
        reductions.append(Section(rows, f"{env}: the paper reports {PAPER.get(env, np.nan):+.1%}"
                                  .replace("%", "\\%")))  # fmt: skip
    cells = []
    ours, paper = (eff[(eff.eval_seed == REPORTED) & (eff.protocol == p)] for p in PROTOCOLS)
    for r in ours.itertuples():
        other = paper[(paper.env == r.env) & (paper.row == r.row)].iloc[0]
        success = "" if np.isnan(r.success_rate) else f"{r.success_rate:.2f}"
        cells.append(_escape([
            r.env, r.row, success, f"{r.vs_control:+.1%}{_ci(r.lo, r.hi)}", _pct(r.vs_airl),
            f"{other.vs_control:+.1%}{_ci(other.lo, other.hi)}",
        ]))  # fmt: skip
    first = latex_table(
        "lll", [["estimate of the reduction", "our protocol", "paper's protocol"]], reductions,
        caption="The paper's reductions of collisions per episode, CBFIRL against AIRL, "
        "estimated on our runs (reported episodes, 95\\% intervals of a new training run on new "
        "scenarios).",
        label="tab:fidelity-reductions",
    )  # fmt: skip
    head = ["env", "cell", "success", "vs control", "vs AIRL", "vs control, paper's protocol"]
    second = latex_table(
        "llllll", [head], [Section(cells)],
        caption="Relative change of collisions per episode of each CBFIRL cell against its "
        "$w=0$ control and against AIRL, and the main effects of the authors' choices "
        "(reported episodes, our protocol unless named; 95\\% intervals of a new training run on "
        "new scenarios).",
        label="tab:fidelity",
    )  # fmt: skip
    return first + "\n" + second


def _escape(cells: list[str]) -> list[str]:
    """Cells of names and percentages as LaTeX."""
    return [c.replace("%", "\\%").replace("_", "\\_").replace("=", "$=$") for c in cells]


def _num(x: float) -> str:
    return "" if np.isnan(x) else f"{x:.3f}"


def _pct(x: float) -> str:
    return "" if np.isnan(x) else f"{x:+.1%}"


