import numpy as np
import pandas as pd

from studies import report, stats
from studies.episodes import crossed, episode_frame
from studies.stats import interval


def frame():
    rows = []
    for seed, (s_a, c_a, s_c, c_c, s_q, c_q) in enumerate(
        [(0.9, 0.5, 0.9, 0.4, 0.8, 0.1), (0.8, 0.7, 0.9, 0.6, 0.7, 0.3)], start=1
    ):
        for method, s, c in (("airl", s_a, c_a), ("cbfirl", s_c, c_c), ("airl+qp", s_q, c_q)):
            rows.append(
                {
                    "env": "racecar-8",
                    "method": method,
                    "seed": seed,
                    "success_rate": s,
                    "collision_rate": c / 2,
                    "collisions_per_episode": c,
                }
            )
    return pd.DataFrame(rows)


def _episodes():
    """Two seeds x 4 scenarios of AIRL, CBFIRL and AIRL+QP on racecar-8."""
    outcomes = {  # method: (success, contacts) per seed, per scenario
        "airl": ([[1, 1, 0, 1], [1, 0, 1, 1]], [[1, 0, 2, 1], [0, 1, 1, 2]]),
        "cbfirl": ([[1, 1, 1, 1], [1, 1, 0, 1]], [[1, 0, 1, 1], [0, 1, 1, 1]]),
        "airl+qp": ([[1, 0, 0, 1], [1, 0, 1, 0]], [[0, 0, 1, 0], [0, 0, 0, 0]]),
    }
    cells = [({"env": "racecar-8", "method": m, "seed": s + 1, "eval_seed": 0},
              {"success": succ[s], "collided": [min(c, 1) for c in cont[s]], "contacts": cont[s]})
             for m, (succ, cont) in outcomes.items() for s in range(2)]  # fmt: skip
    return episode_frame(cells)


def test_table1_shows_means_with_intervals_the_best_bold_and_the_paired_reduction():
    table = _episodes()
    tex = report.table1(table, ["racecar-8"], list(report.TABLE_1), "cap")
    row = next(line for line in tex.splitlines() if line.startswith("2D racecar"))
    cells = [c.strip() for c in row.removesuffix(r"\\").split("&")]
    airl = interval(crossed(table[table.method == "airl"], "success"))
    assert cells[1] == f"0.75 [{airl.low:.2f}, {airl.high:.2f}]"  # AIRL success, its interval
    assert cells[2].startswith(r"\textbf{0.88 [")  # the best success is bold
    assert cells[7].startswith(r"\textbf{0.12 [")  # the fewest collisions per episode is bold
    qp = stats.compare(crossed(table[table.method == "airl+qp"], "contacts"),
                       crossed(table[table.method == "airl"], "contacts"))  # fmt: skip
    assert cells[10] == (rf"\textbf{{{-100 * qp.ratio:.1f}\% [{-100 * qp.ratio_high:.1f}, "
                         rf"{-100 * qp.ratio_low:.1f}]}}").replace("-", "$-$")  # (1 - 1/8) -> 87.5%
    assert cells[9].startswith(r"25.0\%")  # CBFIRL: 6 contacts against AIRL's 8
    assert r"\toprule" in tex and r"\bottomrule" in tex


def test_bootstrap_interval_is_deterministic_and_brackets_the_mean():
    rng = np.random.default_rng(1)
    values = rng.integers(0, 2, size=(5, 100)).astype(float)
    lo, hi = report.bootstrap_interval(values, 500)
    assert lo < values.mean() < hi
    assert report.bootstrap_interval(values, 500) == (lo, hi)
    assert report.bootstrap_interval(np.ones((3, 10)), 100) == (1.0, 1.0)


def test_generated_tables_compile_with_pdflatex(pdflatex):
    t1 = report.table1(_episodes(), ["racecar-8"], list(report.TABLE_1), "c")
    outcomes = {k: [1, 0, 1] for k in ("success", "collided", "contacts")}
    cells = [({"env": "racecar-8", "method": m, "seed": s, "eval_seed": 0}, outcomes)
             for m in report.METHODS for s in (1, 2)]  # fmt: skip
    t2 = report.ci_table(episode_frame(cells), ["racecar-8"], list(report.METHODS), "c")
    assert "Overfull" not in pdflatex(t1=t1, t2=t2)


def test_environment_figure_shows_an_episode_where_the_filter_made_the_difference():
    from studies.figures import pick_episode

    contacts = {"airl": [0, 2, 1, 1], "cbfirl": [0, 0, 0, 0], "airl+qp": [0, 1, 0, 0]}
    assert pick_episode(contacts) == 2
    assert pick_episode({"airl": [1, 1], "airl+qp": [1, 1]}) == 0
