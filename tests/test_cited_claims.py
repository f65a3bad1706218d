"""Every claim our docs cite is computed by a study and established on the committed data."""

import re
from pathlib import Path

import pandas as pd
import pytest

from studies import certified, claims, frontier, robustness
from studies.ablation import CLAIMS
from studies.episodes import read_episodes

ROOT = Path(__file__).resolve().parents[1]
CITED = re.compile(r"\[claim:\s+([a-z0-9.+_-]+)\]|\\claim\{([a-z0-9.+_-]+)\}")
"""A citation: ``[claim: ID]`` in Markdown (across a line break too), ``\\claim{ID}`` in LaTeX."""
DOCS = ["README.md", *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")),
        *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "paper").rglob("*.tex"))]  # fmt: skip


def _committed() -> pd.DataFrame:
    files = sorted((ROOT / "results").rglob("*.claims.csv"))
    return pd.concat([pd.read_csv(f).assign(file=str(f.relative_to(ROOT))) for f in files])


def _cited() -> list[tuple[str, str]]:
    return [(doc, md or tex) for doc in DOCS for md, tex in CITED.findall((ROOT / doc).read_text())]


@pytest.mark.parametrize("doc, claim", _cited())
def test_a_cited_claim_is_computed_and_established(doc, claim):
    committed = _committed().set_index("id")
    assert claim in committed.index, f"{doc} cites {claim}, which no study computes"
    row = committed.loc[claim]
    assert row.verdict == claims.ESTABLISHED, (
        f"{doc} cites {claim}, not established in {row.file}: {row.statement}, "
        f"difference {row.difference:.3g} [{row.difference_low:.3g}, {row.difference_high:.3g}], "
        f"Holm p {row.p_holm:.3g}"
    )


def test_the_committed_claims_are_each_once_with_their_columns():
    committed = _committed()
    assert list(committed.columns[:-1]) == list(claims.COLUMNS)
    assert committed.id.is_unique
    assert set(committed.verdict) <= {claims.ESTABLISHED, claims.NOT_ESTABLISHED}


@pytest.mark.parametrize("folder", ["results", "results/robots"])
def test_the_committed_claims_are_the_codes_evaluation_of_the_committed_episodes(folder):
    table = read_episodes(ROOT / folder / "ablation.episodes.csv.gz")
    expected = claims.evaluate_available(CLAIMS, table).to_csv(index=False, float_format="%.6g")
    assert (ROOT / folder / "ablation.claims.csv").read_text() == expected


def test_the_certified_studys_claims_are_the_codes_evaluation_of_its_committed_episodes():
    table = read_episodes(ROOT / "results/certified.episodes.csv.gz")
    expected = certified.computed_claims(table).to_csv(index=False, float_format="%.6g")
    assert (ROOT / "results/certified.claims.csv").read_text() == expected


def test_the_frontiers_claims_are_the_codes_evaluation_of_its_committed_episodes():
    table = read_episodes(ROOT / "results/frontier.episodes.csv.gz")
    _, found = frontier.against_table_1(frontier.operating_points(frontier.points(table)), table)
    expected = found.to_csv(index=False, float_format="%.6g")
    assert (ROOT / "results/frontier.claims.csv").read_text() == expected


def test_robustness_claims_are_the_codes_evaluation_of_its_committed_episodes():
    table = read_episodes(ROOT / "results/robustness.episodes.csv.gz")
    expected = robustness.computed_claims(table).to_csv(index=False, float_format="%.6g")
    assert (ROOT / "results/robustness.claims.csv").read_text() == expected
