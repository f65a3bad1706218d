import math

import numpy as np
import pandas as pd
import pytest

from studies import frontier
from studies.episodes import crossed, read_episodes
from studies.frontier import AIRL, REPORTED, VALIDATION
from studies.grid import build_grid
from studies.methods import METHODS
from studies.nodes import report_node
from studies.profiles import PROFILES
from studies.stats import interval


def test_the_ablations_points_are_its_own_runs():
    nodes, rows = frontier.build_nodes(frontier.PROFILES["paper"], ["racecar-8"], [1])
    ablation = {  # each method's reported numbers' node, on the same 500 scenarios
        n.kind: report_node(n, PROFILES["paper"]).key
        for n in build_grid(PROFILES["paper"], ["racecar-8"], list(METHODS), [1])
    }
    reported = {(curve, value): node for _, curve, value, _, s, node in rows if s == REPORTED}
    assert reported[(AIRL, next(v for c, v in reported if c == AIRL))].key == ablation["airl"]
    assert reported[("cbfirl", 0.0)].key == ablation["cbfirl-w0"]
    assert reported[("cbfirl", 1.0)].key == ablation["cbfirl"]
    assert reported[frontier.TABLE_1].key == ablation["airl+qp"]
    assert reported[("airl+qp-slack", 1e3)].key == ablation["airl+qp"]
    assert reported[("cbfirl+qp", 5.0)].key == ablation["cbfirl+qp"]
    assert reported[("airl+qp-loop", 5.0)].key == ablation["airl+qp-loop"]
    # the loop's policy is trained with the filter it is evaluated behind
    loops = {v: n.deps[0] for (c, v), n in reported.items() if c == "airl+qp-loop"}
    assert all(run.config["filter"]["alpha"] == v for v, run in loops.items() if v != 5.0)
    assert len({run.key for run in loops.values()}) == 5
    # every point has a validation evaluation of its own, on other episodes
    validation = [node for *_, s, node in rows if s == VALIDATION]
    assert len(validation) == len(reported)
    assert all(n.config["eval_seed"] == VALIDATION for n in validation)


def test_the_authors_curve_runs_their_loss_at_each_weight():
    nodes, rows = frontier.build_nodes(frontier.PROFILES["paper"], ["racecar-8"], [1])
    reported = [n for _, curve, _, _, s, n in rows if curve == "cbfirl-authors" and s == REPORTED]
    assert all(n.kind == "evaluation" for n in reported)  # each run on the reported scenarios
    stages = [n.deps[0].config["cbfirl"] for n in reported]
    assert [s["weight"] for s in stages] == [10.0, 100.0, 1000.0]
    assert all(s["loss"] == "authors" and s["states"] == 32 for s in stages)
    assert all("generator" not in s and "bc_coef" not in s for s in stages)  # our stage


def _points(curve_points, airl=(0.90, 1.0)):
    """A points frame: (curve, value) -> (validation success, collisions, reported ...)."""
    rows = []
    for (curve, value), (vs, vc, rs, rc) in {
        (AIRL, math.nan): (*airl, *airl),
        **curve_points,
    }.items():
        for seed, (s, c) in ((VALIDATION, (vs, vc)), (REPORTED, (rs, rc))):
            rows.append({"env": "e", "curve": curve, "value": value, "eval_seed": seed,
                         "seeds": 2, "success_rate": s, "success_lo": s - 0.01,
                         "success_hi": s + 0.01, "collisions_per_episode": c,
                         "collisions_lo": c - 0.1, "collisions_hi": c + 0.1})  # fmt: skip
    return pd.DataFrame(rows)


def test_the_operating_point_is_the_safest_that_keeps_airls_success_on_validation():
    pts = _points({
        # validation success, collisions; reported success, collisions
        ("airl+qp", 1.0): (0.70, 0.1, 0.72, 0.1),   # too much success lost
        ("airl+qp", 5.0): (0.80, 0.3, 0.80, 0.3),   # Table 1's point
        ("airl+qp", 20.0): (0.89, 0.6, 0.85, 0.6),  # kept on validation, reported lower
        ("cbfirl", 0.0): (0.90, 1.0, 0.90, 1.0),
        ("cbfirl", 3.0): (0.88, 0.3, 0.89, 0.25),   # as safe as Table 1's, at AIRL's success
        ("cbfirl", 10.0): (0.87, 0.2, 0.87, 0.2),   # safer, but 0.03 of success lost
        ("cbfirl+qp", 5.0): (0.50, 0.1, 0.50, 0.1),
    })  # fmt: skip
    ops = frontier.operating_points(pts).set_index("curve")
    assert ops.loc["cbfirl", "value"] == 3.0
    assert ops.loc["cbfirl", "collisions_per_episode"] == pytest.approx(0.25)  # reported
    # chosen on validation: the reported success below AIRL's - 0.02 does not unchoose it
    assert ops.loc["airl+qp", "value"] == 20.0
    assert math.isnan(ops.loc["cbfirl+qp", "value"])  # no value keeps AIRL's success
    assert ops.loc["cbfirl", "table_1_collisions"] == pytest.approx(0.3)


def _episodes(cells, seeds=5, scenarios=50, seed=0):
    """A reported episodes table: (curve, value) -> mean contacts, scenarios shared by all."""
    rng = np.random.default_rng(seed)
    hard = rng.poisson(1.0, scenarios)  # a scenario's difficulty, the same for every run
    rows = []
    for (curve, value), mean in cells.items():
        for s in range(1, seeds + 1):
            contacts = rng.binomial(hard + 1, min(1.0, mean / 2))
            rows += [{"env": "e", "curve": curve, "value": value, "seed": s,
                      "eval_seed": REPORTED, "scenario": j, "success": 1, "collided": int(c > 0),
                      "contacts": int(c)} for j, c in enumerate(contacts)]  # fmt: skip
    return pd.DataFrame(rows)


def test_points_have_the_crossed_designs_intervals_and_none_for_one_seed():
    table = _episodes({(AIRL, math.nan): 1.0, ("airl+qp", 5.0): 0.2})
    pts = frontier.points(table).set_index("curve")
    cell = table[table.curve == AIRL]
    expected = interval(crossed(cell, "contacts"))
    assert pts.loc[AIRL, "collisions_lo"] == pytest.approx(expected.low)
    assert pts.loc[AIRL, "collisions_hi"] == pytest.approx(expected.high)
    assert math.isnan(pts.loc[AIRL, "value"]) and pts.loc[AIRL, "seeds"] == 5
    one = frontier.points(table[table.seed == 1])
    assert one.collisions_lo.isna().all() and one.success_hi.isna().all()


def test_a_point_is_fewer_than_table_1_only_where_the_paired_interval_says_so():
    table = _episodes({(AIRL, math.nan): 1.0, ("airl+qp", 5.0): 0.5, ("cbfirl", 3.0): 0.1,
                       ("airl+predictive", 2.0): 1.6})  # fmt: skip
    pts = frontier.points(table)
    val = pts.assign(eval_seed=VALIDATION)  # chosen where reported: one point per curve
    ops = frontier.operating_points(pd.concat([val, pts]))
    ops, claims = frontier.against_table_1(ops, table)
    ops = ops.set_index("curve")
    assert ops.loc["cbfirl", "vs_table_1_verdict"] == "fewer"
    assert ops.loc["airl+qp", "value"] == 5.0  # Table 1's point itself: no claim
    assert not isinstance(ops.loc["airl+qp", "vs_table_1_verdict"], str)
    assert ops.loc["airl+predictive", "vs_table_1_verdict"] == "more"
    assert set(claims.id) == {"frontier.cbfirl-fewer-than-table-1.e",
                              "frontier.airl+predictive-fewer-than-table-1.e"}  # fmt: skip
    assert (claims.p_holm >= claims.p).all()
    d = claims.set_index("a").loc["cbfirl@3"]
    assert d.difference_high < 0 and d.verdict == "established"


def test_the_frontier_table_compiles_with_pdflatex(pdflatex):
    pts = _points({("airl+qp", 5.0): (0.8, 0.3, 0.8, 0.3), ("cbfirl", 1.0): (0.9, 0.9, 0.9, 0.9),
                   ("cbfirl-authors", 1000.0): (0.1, 0.1, 0.1, 0.1)})  # fmt: skip
    ops = frontier.operating_points(pts)
    log = pdflatex(frontier=frontier.latex(ops, episodes=100, seeds=2))
    assert "Overfull" not in log


@pytest.mark.slow
def test_smoke_study_writes_its_outputs_and_reruns_from_cache(tmp_path, monkeypatch, nothing_runs):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    args = ["--profile", "smoke", "--quiet", "--jobs", "1"]
    assert frontier.main([*args, "--out", str(tmp_path / "a")]) == 0
    outputs = (
        "results/frontier.csv", "results/frontier.md", "results/frontier.episodes.csv.gz",
        "results/frontier.claims.csv", "paper/tables/frontier.tex",
        "paper/figures/frontier.pdf", "paper/figures/frontier.png",
    )  # fmt: skip
    first = {f: (tmp_path / "a" / f).read_bytes() for f in outputs}
    csv = pd.read_csv(tmp_path / "a/results/frontier.csv")
    assert set(csv.curve) == {AIRL, *(c.name for c in frontier.curves())}
    assert set(csv.eval_seed) == {VALIDATION, REPORTED}
    table = read_episodes(tmp_path / "a/results/frontier.episodes.csv.gz")
    assert len(table) == len(csv) * frontier.PROFILES["smoke"].episodes  # every episode

    nothing_runs()
    assert frontier.main([*args, "--out", str(tmp_path / "b")]) == 0
    assert all((tmp_path / "b" / f).read_bytes() == first[f] for f in outputs)


def test_knob_labels_of_nearby_points_do_not_overlap():
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    fig.canvas.draw()
    # four curves whose points coincide, as the QP curves' do at alpha = 1
    labels = [(0.5, 0.5, "1"), (0.5, 0.5, "2"), (0.501, 0.5, "10000"), (0.5, 0.501, "0.3")]
    frontier._place_labels(ax, [(*label, "k") for label in labels])
    renderer = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(renderer) for t in ax.texts]
    assert len(boxes) == 4
    for i in range(4):
        for j in range(i):
            assert not boxes[i].overlaps(boxes[j]), (ax.texts[i].get_text(), ax.texts[j].get_text())
    plt.close(fig)
