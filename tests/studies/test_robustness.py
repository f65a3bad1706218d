from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from cbfirl.envs import get_setting
from studies import robustness
from studies.episodes import crossed, read_episodes
from studies.grid import build_grid
from studies.methods import METHODS
from studies.profiles import PROFILES
from studies.robustness import ALONE, INTENT, TRAINING
from studies.stats import interval

PAPER = robustness.PROFILES["paper"]


def test_the_known_models_cells_on_the_training_scene_are_the_ablations_nodes():
    _, rows = robustness.build_nodes(PAPER, ["racecar-8"], [1])
    # on the ablation's runs' own scenarios, which the robustness study reports on
    on_100 = replace(PROFILES["paper"], report_episodes=PAPER.report_episodes)
    ablation = {n.kind: n for n in build_grid(on_100, ["racecar-8"], list(METHODS), [1])}
    on_training = {(m, model): node for _, scene, m, model, _, node in rows if scene == "racecar-8"}
    assert on_training[("airl", ALONE)] == ablation["airl"]
    assert on_training[("cbfirl", ALONE)] == ablation["cbfirl"]
    assert on_training[("airl+qp", "known")] == ablation["airl+qp"]
    assert on_training[("airl+predictive", "known")] == ablation["airl+predictive"]
    # the oracle-free models there are evaluations of their own, of the same run
    cv = on_training[("airl+qp", "constant-velocity")]
    assert cv.kind == "scene" and cv.deps == (ablation["airl"], ablation["airl+qp"].deps[1])
    assert cv.config["config"]["obstacle_model"] == "constant-velocity"


def test_every_env_has_its_behaviours_and_the_denser_scenes_the_issue_names():
    assert robustness.scenes_of(PAPER, "racecar-16") == [
        "racecar-16",
        *(f"racecar-16:behaviour={b}" for b in ("goal-switching", "noisy", "pursuit")),
    ]
    dense = robustness.scenes_of(PAPER, "racecar-8")[4:]
    assert [(get_setting(s).num_obstacles, s.rsplit("=", 1)[1]) for s in dense] == [
        (16, "1"),
        (32, "1"),
        (64, "1"),
        (16, "2"),
        (32, "2"),
        (64, "2"),
    ]
    assert robustness.scenes_of(PAPER, "drone-32")[4:] == ["drone-32:num_obstacles=64:density=1"]
    nodes, rows = robustness.build_nodes(PAPER, ["drone-32"], [1, 2])
    experts = [node for _, _, m, _, _, node in rows if m == "expert"]
    assert len(experts) == 5 * 3 and all(n.seed == 0 and n.deps == () for n in experts)
    # a cell per scene, method and model, per seed; every node once
    learned = [r for r in rows if r[2] != "expert"]
    # and the bounded QP filter at three other a_max, on the training and intent scenes
    assert len(learned) == 2 * (5 * (2 + 3 + 2) + 2 * 3)
    bounds = {(r[1], r[3]): r[5].config["config"] for r in learned if r[3].startswith("bounded-")}
    assert (
        bounds[("drone-32:behaviour=goal-switching", "bounded-0.5")]["obstacle_acceleration"] == 0.5
    )
    assert {scene for scene, _ in bounds} == {"drone-32", "drone-32:behaviour=goal-switching"}
    assert len(nodes) == len(set(nodes))
    scene_nodes = [n for n in nodes if n.kind == "scene"]
    assert {n.config["scene"] for n in scene_nodes} == set(robustness.scenes_of(PAPER, "drone-32"))


def _cells(values):
    """Cells frame: (method, model, behaviour) -> (collisions, success) on one env."""
    rows = []
    for (method, model, behaviour), (c, s) in values.items():
        rows.append({"env": "racecar-8", "scene": f"racecar-8:behaviour={behaviour}",
                     "behaviour": behaviour, "obstacles": 8, "density": 1.0, "method": method,
                     "model": model, "seeds": 5, "success_rate": s, "success_lo": s - 0.05,
                     "success_hi": s + 0.05, "collisions_per_episode": c,
                     "collisions_lo": max(0, c - 0.1), "collisions_hi": c + 0.1})  # fmt: skip
    return pd.DataFrame(rows)


CELLS = _cells({
    ("airl", ALONE, TRAINING): (0.5, 0.95), ("airl", ALONE, INTENT): (0.8, 0.9),
    ("airl+qp", "known", TRAINING): (0.04, 0.95), ("airl+qp", "known", INTENT): (0.2, 0.9),
    ("airl+qp", "constant-velocity", INTENT): (0.3, 0.9),
    ("airl+qp", "bounded", INTENT): (0.05, 0.6), ("airl+qp", "bounded-0.5", INTENT): (0.1, 0.8),
    ("expert", "known", INTENT): (0.0, 1.0), ("expert", "constant-velocity", INTENT): (0.1, 1.0),
})  # fmt: skip


def test_the_answers_compare_each_model_with_the_known_one_and_table_1():
    ans = robustness.answers(CELLS).set_index(["method", "model"])
    assert ans.loc[("airl+qp", "constant-velocity")].ratio_to_known == pytest.approx(1.5)
    assert ans.loc[("airl+qp", "bounded")].ratio_to_known == pytest.approx(0.25)
    assert ans.loc[("airl+qp", "bounded")].table_1_collisions == 0.04
    assert pd.isna(ans.loc[("expert", "constant-velocity")].ratio_to_known)  # known's is 0
    assert ("airl", ALONE) not in ans.index  # no mechanism, no model
    assert list(ans.loc["airl+qp"].index) == [
        "known",
        "constant-velocity",
        "bounded",
        "bounded-0.5",
    ]
    md = robustness.markdown(CELLS, robustness.answers(CELLS), episodes=100, seeds=5)
    assert "| racecar-8 | AIRL+QP | const. velocity | 0.30 [0.20, 0.40] | 0.90 | 1.50 |" in md
    assert "Table 1's AIRL+QP (known model, lqr-to-goal obstacles): 0.04" in md
    assert "| racecar-8 | AIRL+QP | bounded, a_max = 0.5 | 0.10 [0.00, 0.20] | 0.80 | 0.50 |" in md


def _episodes(cells, seeds=5, scenarios=40, seed=0):
    """An episodes table on racecar-8: (method, model, scene) -> mean contacts; the expert's
    one run is seed 0. Every cell shares the scenarios' difficulty."""
    rng = np.random.default_rng(seed)
    hard = rng.poisson(1.0, scenarios)
    rows = []
    for (method, model, scene), mean in cells.items():
        for s in [0] if method == "expert" else range(1, seeds + 1):
            contacts = rng.binomial(hard + 1, min(1.0, mean / 2))
            rows += [{"env": "racecar-8", "scene": scene, "method": method, "model": model,
                      "seed": s, "eval_seed": 0, "scenario": j, "success": int(rng.random() < .9),
                      "collided": int(c > 0), "contacts": int(c)}
                     for j, c in enumerate(contacts)]  # fmt: skip
    return pd.DataFrame(rows)


SWITCHING = f"racecar-8:behaviour={INTENT}"


def test_cells_have_the_crossed_intervals_and_the_expert_its_scenarios_alone():
    table = _episodes({("airl", ALONE, "racecar-8"): 1.0, ("expert", "known", SWITCHING): 0.3})
    c = robustness.cells(table).set_index("method")
    airl = interval(crossed(table[table.method == "airl"], "contacts"))
    assert (c.loc["airl", "collisions_lo"], c.loc["airl", "collisions_hi"]) == pytest.approx(
        (airl.low, airl.high))  # fmt: skip
    expert = table[table.method == "expert"].contacts.to_numpy(float)
    half = stats.t.ppf(0.975, len(expert) - 1) * expert.std(ddof=1) / np.sqrt(len(expert))
    assert c.loc["expert", "collisions_hi"] == pytest.approx(expert.mean() + half)
    assert c.loc["expert", "behaviour"] == INTENT and c.loc["airl", "seeds"] == 5
    one = robustness.cells(table[table.seed <= 1])
    assert one.set_index("method").loc["airl"][["success_lo", "collisions_hi"]].isna().all()


def test_the_claims_are_computed_where_both_cells_ran_on_two_seeds_or_more():
    table = _episodes({
        ("airl+qp", "known", SWITCHING): 0.2, ("airl+qp", "constant-velocity", SWITCHING): 0.25,
        ("airl+predictive", "known", SWITCHING): 0.1,
        ("airl+predictive", "constant-velocity", SWITCHING): 1.0,
        ("expert", "known", SWITCHING): 0.0,
    })  # fmt: skip
    claimed = robustness.computed_claims(table).set_index("id")
    assert set(claimed.index) == {
        "robustness.qp-constant-velocity-vs-known.racecar-8",
        "robustness.predictive-constant-velocity-vs-known.racecar-8",
        "robustness.predictive-vs-qp-constant-velocity.racecar-8",
    }  # those of the QP filter against Table 1 need the training scene's cell
    assert claimed.loc["robustness.predictive-constant-velocity-vs-known.racecar-8",
                       "verdict"] == "established"  # fmt: skip
    assert (claimed.p_holm >= claimed.p).all()
    md = robustness.markdown(CELLS, robustness.answers(CELLS), 100, 5, claimed.reset_index())
    assert "`robustness.predictive-constant-velocity-vs-known.racecar-8`" in md


def test_the_robustness_table_compiles_with_pdflatex(pdflatex):
    log = pdflatex(robustness=robustness.latex(CELLS, episodes=100, seeds=5))
    assert "Overfull" not in log


@pytest.mark.slow
def test_smoke_study_writes_its_outputs_and_reruns_from_cache(tmp_path, monkeypatch, nothing_runs):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    args = ["--profile", "smoke", "--quiet", "--jobs", "2"]
    assert robustness.main([*args, "--out", str(tmp_path / "a")]) == 0
    outputs = (
        "results/robustness.csv", "results/robustness.md", "results/robustness.episodes.csv.gz",
        "results/robustness.claims.csv", "paper/tables/robustness.tex",
        "paper/figures/robustness.pdf", "paper/figures/robustness.png",
    )  # fmt: skip
    first = {f: (tmp_path / "a" / f).read_bytes() for f in outputs}
    csv = pd.read_csv(tmp_path / "a/results/robustness.csv")
    assert set(csv.behaviour) == {"lqr-to-goal", "goal-switching", "noisy", "pursuit"}
    assert set(csv.obstacles) == {8, 16, 32}
    assert set(csv.method) == {"airl", "cbfirl", "airl+qp", "airl+predictive", "expert"}
    table = read_episodes(tmp_path / "a/results/robustness.episodes.csv.gz")
    assert len(table) == len(csv) * robustness.PROFILES["smoke"].episodes  # every episode

    nothing_runs()
    assert robustness.main([*args, "--out", str(tmp_path / "b")]) == 0
    assert all((tmp_path / "b" / f).read_bytes() == first[f] for f in outputs)


def test_a_variant_env_gets_the_scenes_of_its_own_variants():
    scenes = robustness.scenes_of(robustness.PROFILES["smoke"], "racecar-8:behaviour=pursuit")
    assert "racecar-8:behaviour=pursuit" in scenes  # its own scene, named once
    assert len(scenes) == len(set(scenes)) and all(get_setting(s) for s in scenes)
