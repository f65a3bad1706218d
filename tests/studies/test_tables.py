"""The shared table writer, and the committed tables as its renderings of the committed results."""

import csv
import doctest
import json
from pathlib import Path

import pandas as pd
import pytest

from studies import frontier, qp_benchmark, report, robustness, tables
from studies.episodes import read_episodes
from studies.tables import Section, latex_table, tabular

ROOT = Path(__file__).resolve().parents[2]


def test_the_module_example_is_what_the_writer_writes():
    assert doctest.testmod(tables).failed == 0


def test_sections_are_ruled_and_titled_across_every_column():
    text = tabular("lp{3cm}c", [["a", "b", "c"], r"\cmidrule(lr){2-3}"],
                   [Section([["1", "2", "3"]], "first"), Section([["4", "5", "6"]])])  # fmt: skip
    lines = text.splitlines()
    assert lines[:3] == [r"\begin{tabular}{lp{3cm}c}", r"\toprule", r"a & b & c \\"]
    assert lines[3] == r"\cmidrule(lr){2-3}"  # a line of LaTeX passes as it is
    assert lines[4:7] == [r"\midrule", r"\multicolumn{3}{l}{first} \\", r"1 & 2 & 3 \\"]
    assert lines[7:] == [r"\midrule", r"4 & 5 & 6 \\", r"\bottomrule", r"\end{tabular}"]


def test_the_float_carries_size_separation_caption_and_label(pdflatex):
    text = latex_table("lc", [["method", "value"]], [Section([["A", "1"]], "env")],
                       caption="C.", label="tab:x", size="scriptsize", column_separation="3pt")
    assert text.splitlines()[:4] == [r"\begin{table}[t]", r"\centering", r"\scriptsize",
                                     r"\setlength{\tabcolsep}{3pt}"]  # fmt: skip
    assert text.endswith("\\end{tabular}}\n\\caption{C.}\n\\label{tab:x}\n\\end{table}\n")
    wide = latex_table("l" * 12, [[f"a long column head {i}" for i in range(12)]], [],
                       caption="Wide.", label="tab:wide")  # fmt: skip
    assert "Overfull" not in pdflatex(narrow=text, wide=wide)  # the wide one shrunk to fit


def _reported(meta: dict) -> int:
    """The episodes a study reported on, from the profile its results record."""
    config = meta["config"].get("study", meta["config"])  # the earliest runs': flat
    return config.get("report_episodes") or config["episodes"]


def _frontier_table(results: Path, _tmp: Path) -> str:
    meta = json.loads(results.read_text())
    ops = pd.DataFrame(meta["operating_points"])
    return frontier.latex(ops, _reported(meta), len(meta["seeds"]))


def _robustness_table(results: Path, _tmp: Path) -> str:
    meta = json.loads(results.read_text())
    episodes = robustness.PROFILES[meta["profile"]].episodes
    return robustness.latex(pd.DataFrame(meta["cells"]), episodes, len(meta["seeds"]))


def _qp_benchmark_table(results: Path, tmp: Path) -> str:
    rows = [{k: v if k == "backend" else float(v) for k, v in r.items()}
            for r in csv.DictReader(results.open())]  # fmt: skip
    head = (ROOT / "paper/tables/qp_benchmark.tex").read_text().splitlines()[0]
    env, states = head.split(" on ")[1].split(":")[0], int(head.split(" over ")[1].split()[0])
    out = tmp / "qp_benchmark.tex"
    qp_benchmark.write_table(rows, out, env, states)
    return out.read_text()


def _ablation_tables(results: Path, _tmp: Path) -> dict[str, str]:
    frame = pd.read_csv(results)
    table = read_episodes(results.with_name("ablation.episodes.csv.gz"))
    meta = json.loads(results.with_suffix(".json").read_text())
    episodes = _reported(meta)  # on the profile it ran on, as it was then
    return report.latex_tables(frame, table, profile=meta["profile"], episodes=episodes,
                               methods=list(dict.fromkeys(frame.method)))  # fmt: skip


def _ablation_table(path: str):
    return lambda results, tmp: _ablation_tables(results, tmp)[path]


# results/robots/frontier.* and results/fidelity.* predate the per-episode tables and the
# paired claims: their tables are re-rendered with their studies' next runs (the robots'
# frontier: ``--envs unicycle-8,quadrotor-16``; the fidelity study's with the authors'
# whole generator)
COMMITTED = {
    "paper/tables/ablation.tex": (_ablation_table("paper/tables/ablation.tex"),
                                  "results/ablation.csv"),
    "paper/tables/ablation_ci.tex": (_ablation_table("paper/tables/ablation_ci.tex"),
                                     "results/ablation.csv"),
    "paper/tables/robots/ablation.tex": (_ablation_table("paper/tables/ablation.tex"),
                                         "results/robots/ablation.csv"),
    "paper/tables/robots/ablation_ci.tex": (_ablation_table("paper/tables/ablation_ci.tex"),
                                            "results/robots/ablation.csv"),
    "paper/tables/frontier.tex": (_frontier_table, "results/frontier.json"),
    "paper/tables/robustness.tex": (_robustness_table, "results/robustness.json"),
    "paper/tables/qp_benchmark.tex": (_qp_benchmark_table, "results/qp_benchmark.csv"),
}


@pytest.mark.parametrize("table", sorted(COMMITTED))
def test_each_committed_table_is_the_rendering_of_its_committed_results(table, tmp_path):
    render, results = COMMITTED[table]
    assert render(ROOT / results, tmp_path) == (ROOT / table).read_text(), (
        f"{table} is not what the code writes from {results}: rerun its study"
    )
