import numpy as np
import pandas as pd

from studies import report
from studies.episodes import episode_frame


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


def test_table1_shows_mean_std_bold_best_and_improvement():
    stats = report.summary(frame())
    tex = report.table1(stats, ["racecar-8"], list(report.TABLE_1), "cap")
    row = next(line for line in tex.splitlines() if line.startswith("2D racecar"))
    cells = [c.strip() for c in row.removesuffix(r"\\").split("&")]
    assert cells[1] == "0.85 (0.07)"  # AIRL success mean (std over seeds)
    assert cells[2] == r"\textbf{0.90 (0.00)}"  # best success is bold
    assert cells[7] == r"\textbf{0.20 (0.14)}"  # fewest collisions per episode is bold
    assert (
        cells[9] == r"16.67\%" and cells[10] == r"\textbf{66.67\%}"
    )  # (0.6-0.5)/0.6, (0.6-0.2)/0.6
    assert r"\toprule" in tex and r"\bottomrule" in tex


def test_bootstrap_interval_is_deterministic_and_brackets_the_mean():
    rng = np.random.default_rng(1)
    values = rng.integers(0, 2, size=(5, 100)).astype(float)
    lo, hi = report.bootstrap_interval(values, 500)
    assert lo < values.mean() < hi
    assert report.bootstrap_interval(values, 500) == (lo, hi)
    assert report.bootstrap_interval(np.ones((3, 10)), 100) == (1.0, 1.0)


def test_generated_tables_compile_with_pdflatex(pdflatex):
    stats = report.summary(frame())
    t1 = report.table1(stats, ["racecar-8"], list(report.TABLE_1), "c")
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
