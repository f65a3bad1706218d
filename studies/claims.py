"""The claims our docs make, each a computed comparison with its interval and verdict.

A sentence in the README, ``docs/results.md`` or the paper that states a difference cites
a claim id, ``[claim: ID]``; the study that has the numbers computes every claim of its
own from its per-episode table (:mod:`studies.episodes`) as a paired comparison on the
same seeds and scenarios (:func:`studies.stats.compare`), adjusts the p-values of its
claims together (Holm), and writes ``results/<study>.claims.csv``: the id, the comparison,
the estimate with its interval, the relative change with its interval, the adjusted
p-value, the verdict, and, where it is not established, the seeds that would establish an
effect of the size seen at 80% power at the Bonferroni level of the study's claims.
``tests/test_cited_claims.py`` fails when a cited claim is missing or not established, so
that a rerun that overturns a finding breaks the build rather than the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from cbfirl.io import write_text_atomic
from studies import stats
from studies.episodes import crossed

ESTABLISHED, NOT_ESTABLISHED = "established", "not established"
KINDS = ("less", "greater", "excludes")


@dataclass(frozen=True)
class Claim:
    """One comparison a sentence of our docs rests on: A against B in one env."""

    id: str
    """How the docs cite it: ``[claim: ID]``."""
    statement: str
    """What it says, in a line."""
    env: str
    a: str
    """The method (or cell) claimed about."""
    b: str
    """The one it is compared with, on the same seeds and scenarios."""
    outcome: str
    """The per-episode outcome compared: ``contacts`` (collisions per episode) or
    ``success``."""
    kind: str
    """``less``: A's mean below B's; ``greater``: above; ``excludes``: the relative change
    A / B - 1 is not ``value`` (its interval excludes it)."""
    value: float = math.nan
    """For ``excludes``: the relative change the interval must exclude (e.g. the paper's)."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"claim {self.id}: kind must be one of {', '.join(KINDS)}")
        if self.kind == "excludes" and math.isnan(self.value):
            raise ValueError(f"claim {self.id}: an 'excludes' claim needs its value")


@dataclass(frozen=True)
class Contrast:
    """A factor's claim: how it changes its cells' ratios to their controls, in one env.

    Computed by :func:`studies.stats.ratio_contrast` (the relative change is the contrast
    of mean log ratios, mapped back); its kind is ``excludes``: the change's interval
    excludes ``value``.
    """

    id: str
    statement: str
    env: str
    plus: tuple[tuple[str, str], ...]
    """(cell, control) pairs at the factor's level claimed about."""
    minus: tuple[tuple[str, str], ...]
    """(cell, control) pairs at the other level."""
    outcome: str
    value: float = 0.0
    kind: str = "excludes"

    @property
    def a(self) -> str:
        """The cells at the level claimed about, as one label."""
        return " + ".join(c for c, _ in self.plus)

    @property
    def b(self) -> str:
        """The cells at the other level, as one label."""
        return " + ".join(c for c, _ in self.minus)


COLUMNS = (
    "id", "statement", "env", "a", "b", "outcome", "kind", "seeds", "scenarios", "mean_a",
    "mean_b", "difference", "difference_low", "difference_high", "change", "change_low",
    "change_high", "p", "p_holm", "verdict", "seeds_needed",
)  # fmt: skip


def evaluate(claims: list[Claim | Contrast], episodes: pd.DataFrame,
             column: str = "method") -> pd.DataFrame:  # fmt: skip
    """Every claim on ``episodes`` (its cells named in ``column``), Holm over all of them.

    A :class:`Contrast`'s means are those of its cells at each level, its difference the
    contrast of log ratios.
    """
    rows = []
    for claim in claims:
        cell = episodes[episodes.env == claim.env]

        def table(name, cell=cell, claim=claim):
            return crossed(cell[cell[column] == name], claim.outcome)

        if isinstance(claim, Contrast):
            plus = [(table(x), table(c)) for x, c in claim.plus]
            minus = [(table(x), table(c)) for x, c in claim.minus]
            cmp = stats.ratio_contrast(plus, minus)
            a = np.mean([x for x, _ in plus], axis=0)
            b = np.mean([x for x, _ in minus], axis=0)
        else:
            a, b = table(claim.a), table(claim.b)
            cmp = stats.compare(a, b)
        d = cmp.difference
        rows.append({
            "id": claim.id, "statement": claim.statement, "env": claim.env, "a": claim.a,
            "b": claim.b, "outcome": claim.outcome, "kind": claim.kind, "seeds": a.shape[0],
            "scenarios": a.shape[1], "mean_a": a.mean(), "mean_b": b.mean(),
            "difference": d.estimate, "difference_low": d.low, "difference_high": d.high,
            "change": cmp.ratio, "change_low": cmp.ratio_low, "change_high": cmp.ratio_high,
            "p": cmp.p, "components": d.components,
        })  # fmt: skip
    adjusted = stats.holm([r["p"] for r in rows])
    family_level = 1 - (1 - stats.LEVEL) / max(len(rows), 1)
    for claim, row, p in zip(claims, rows, adjusted, strict=True):
        row["p_holm"] = p
        row["verdict"] = _verdict(claim, row)
        comp = row.pop("components")
        needed = None
        if row["verdict"] != ESTABLISHED and _claimed_side(claim.kind, row["difference"]):
            # at Bonferroni's level over the family: Holm's strictest step, so the count holds
            needed = stats.seeds_needed(comp, row["difference"], level=family_level)
        row["seeds_needed"] = needed
    return pd.DataFrame(rows, columns=list(COLUMNS))


def evaluate_available(claims: list[Claim | Contrast], episodes: pd.DataFrame,
                       column: str = "method") -> pd.DataFrame:  # fmt: skip
    """:func:`evaluate` on the claims whose cells ``episodes`` has on 2 seeds or more.

    A study run on fewer envs, methods or seeds than its claims name computes the others'
    another time: they are left out, not failed.
    """
    seeds = episodes.groupby(["env", column]).seed.nunique() if len(episodes) else pd.Series()

    def cells(c):
        return [n for pair in (*c.plus, *c.minus) for n in pair] if isinstance(
            c, Contrast) else [c.a, c.b]  # fmt: skip

    shown = [c for c in claims if all(seeds.get((c.env, n), 0) > 1 for n in cells(c))]
    return evaluate(shown, episodes, column)


def _claimed_side(kind: str, difference: float) -> bool:
    """Whether a ``less`` or ``greater`` claim's difference lies on its claimed side.

    Only there can more seeds establish it; an ``excludes`` claim has no side.
    """
    return (kind == "less" and difference < 0) or (kind == "greater" and difference > 0)


def holds(kind: str, row, value: float = math.nan) -> bool:
    """Whether a claim of ``kind`` (``value`` for ``excludes``) holds on its computed ``row``.

    The interval on the claimed side and the adjusted p below 1 - level; ``row`` is one of
    :func:`evaluate`'s, as a mapping.
    """
    significant = row["p_holm"] < 1 - stats.LEVEL
    if kind == "less":
        return significant and row["difference_high"] < 0
    if kind == "greater":
        return significant and row["difference_low"] > 0
    # excludes: p tests no change, so Holm's where the excluded value is none, else the interval's
    low, high = row["change_low"], row["change_high"]
    return not math.isnan(low) and not low <= value <= high and (significant or value != 0)


def _verdict(claim: Claim | Contrast, row: dict) -> str:
    """:data:`ESTABLISHED` where the claim :func:`holds`."""
    return ESTABLISHED if holds(claim.kind, row, claim.value) else NOT_ESTABLISHED


def markdown(frame: pd.DataFrame) -> str:
    """The claims' table as Markdown: each claim, its difference with its interval, verdict."""
    lines = ["| claim | env | A - B [95% interval] | change | Holm p | verdict |",
             "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in frame.itertuples():
        change = "" if math.isnan(r.change) else f"{r.change:+.0%}"
        verdict = r.verdict
        if verdict != ESTABLISHED and r.kind != "excludes":
            needed = r.seeds_needed
            if r.difference == 0:
                verdict += " (no difference seen)"
            elif not _claimed_side(r.kind, r.difference):
                verdict += " (the difference seen is the other way)"
            elif pd.isna(needed):  # the scenarios' term alone is wider than the effect
                verdict += " (more scenarios, not seeds, would detect it)"
            else:
                verdict += f" ({int(needed)} seeds would detect it)"
        lines.append(
            f"| `{r.id}`: {r.statement} | {r.env} | {r.difference:+.3f} "
            f"[{r.difference_low:+.3f}, {r.difference_high:+.3f}] | {change} | {r.p_holm:.2g} "
            f"| {verdict} |"
        )
    return "\n".join(lines) + "\n"


def write_claims(path, frame: pd.DataFrame) -> None:
    """The claims' table as CSV (atomically)."""
    write_text_atomic(path, frame.to_csv(index=False, float_format="%.6g"))
