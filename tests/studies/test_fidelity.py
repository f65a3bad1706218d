import itertools

import numpy as np
import pandas as pd
import pytest

from cbfirl.train import PROFILES as TRAIN_PROFILES
from studies import claims, fidelity, fidelity_design, fidelity_report
from studies.episodes import episode_frame
from studies.fidelity_design import CELLS
from studies.grid import build_grid
from studies.methods import METHODS
from studies.profiles import PROFILES


def test_the_cells_are_a_resolution_iv_half_fraction():
    assert len(set(CELLS)) == 8 and all(c[3] == c[0] ^ c[1] ^ c[2] for c in CELLS)
    for i, j in itertools.combinations(range(4), 2):  # every pair of factors orthogonal
        pairs = [(c[i], c[j]) for c in CELLS]
        assert all(pairs.count(p) == 2 for p in itertools.product((0, 1), repeat=2))


def test_the_default_cell_and_airl_are_the_ablations_own_runs():
    profile = fidelity.PROFILES["paper"]
    nodes, rows = fidelity.build_nodes(profile, ["racecar-8"], [1])
    ablation = {
        (n.kind, n.seed): n.key
        for n in build_grid(PROFILES["paper"], ["racecar-8"], list(METHODS), [1])
    }
    ours = {(cell, role): ev.deps[0] for _, cell, role, *_, ev in rows}
    assert ours[((0, 0, 0, 0), "cbfirl")].key == ablation[("cbfirl", 1)]
    assert ours[((0, 0, 0, 0), "control")].key == ablation[("cbfirl-w0", 1)]
    assert ours[((), "airl")].key == ablation[("airl", 1)]
    cells = [n for n in nodes if n.kind == "cbfirl"]
    controls = [n for n in nodes if n.kind == "cbfirl-w0"]
    assert len({n.key for n in cells}) == 8 + 2  # one run per cell, and the pooled two
    # one control per generator and cloning, and one for each pooled cell
    assert len({n.key for n in controls}) == 4 + 2


def _fraction_rows(scenarios=40):
    """Episodes of every cell of the fraction, its control and AIRL on 3 seeds: the authors'
    loss halves collisions against the control on every scenario; nothing else matters."""
    rng = np.random.default_rng(0)
    cells = []
    for seed in (1, 2, 3):
        base = 2 * rng.poisson(2.0, scenarios)  # even: halved exactly
        labels = {"env": "racecar-16", "seed": seed, "protocol": "ours", "eval_seed": 0}
        for cell in CELLS:
            name = fidelity_design.cell_name(cell)
            for role, contacts in (("cbfirl", base // 2 if cell[0] else base), ("control", base)):
                cells.append(({**labels, "cell": name, "role": role}, _episodes(contacts)))
        for airl in ("airl", "airl, the authors' policy"):  # ours, and the one theirs tunes
            cells.append(({**labels, "cell": airl, "role": "airl"}, _episodes(2 * base)))
    return episode_frame(cells)


def _episodes(contacts):
    n = len(contacts)
    return {"success": [1] * n, "collided": [int(c > 0) for c in contacts],
            "contacts": list(contacts)}  # fmt: skip


def test_main_effects_are_the_contrast_of_the_levels_ratios():
    eff = fidelity.effects(_fraction_rows()).set_index("row")
    assert eff.loc["main effect of loss", "vs_control"] == pytest.approx(-0.5)
    for f in ("generator", "cloning", "barrier"):
        assert eff.loc[f"main effect of {f}", "vs_control"] == pytest.approx(0.0)
    cell = fidelity_design.cell_name((1, 0, 0, 1))
    assert eff.loc[cell, "vs_airl"] == pytest.approx(-0.75)
    assert eff.loc[cell, "airl_lo"] <= -0.75 <= eff.loc[cell, "airl_hi"]
    assert np.isfinite(eff.loc["main effect of loss", "lo"])


def test_the_claims_are_each_cell_the_papers_reduction_and_the_main_effects():
    table = _fraction_rows()
    found = fidelity.computed_claims(table).set_index("id")
    halved = "fidelity.cell-1001-fewer-than-control.racecar-16.ours"
    assert found.loc[halved, "verdict"] == claims.ESTABLISHED
    assert found.loc["fidelity.loss-main-effect.racecar-16.ours", "verdict"] == claims.ESTABLISHED
    assert found.loc["fidelity.cell-0000-fewer-than-control.racecar-16.ours", "verdict"] == (
        claims.NOT_ESTABLISHED)  # fmt: skip
    assert found.loc["fidelity.generator-main-effect.racecar-16.ours", "verdict"] == (
        claims.NOT_ESTABLISHED)  # fmt: skip
    # the authors' cell: a quarter of AIRL's collisions, far from the paper's -20%
    theirs = found.loc["fidelity.authors-not-the-papers.racecar-16.ours"]
    assert theirs.change == pytest.approx(-0.75) and theirs.verdict == claims.ESTABLISHED
    assert not any(i.endswith(".paper") for i in found.index)  # no paper-protocol episodes


def test_smoke_study_writes_its_outputs_and_reruns_from_cache(tmp_path, monkeypatch, nothing_runs):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    args = ["--profile", "smoke", "--quiet", "--jobs", "1"]
    assert fidelity.main([*args, "--out", str(tmp_path / "a")]) == 0
    outputs = ("results/fidelity.csv", "results/fidelity.md", "paper/tables/fidelity.tex")
    first = {f: (tmp_path / "a" / f).read_bytes() for f in outputs}
    assert b"main effect of loss" in first["results/fidelity.md"]
    csv = pd.read_csv(tmp_path / "a/results/fidelity.csv")
    assert set(csv.role) == {"airl", "cbfirl", "control", "finetune"}
    assert set(csv.protocol) == {"ours", "paper"}

    nothing_runs()
    assert fidelity.main([*args, "--out", str(tmp_path / "b")]) == 0
    assert all((tmp_path / "b" / f).read_bytes() == first[f] for f in outputs)


def test_the_drone_runs_its_cells_and_the_paper_design_one_checkpoint():
    profile = fidelity.PROFILES["paper"]
    envs = ["drone-32", "racecar-8", "racecar-16"]
    nodes, rows = fidelity.build_nodes(profile, envs, [1, 2, 3])
    cells = {
        e: {cell for env, cell, role, *_ in rows if env == e and role == "cbfirl"} for e in envs
    }
    assert cells["drone-32"] == set(fidelity_design.DRONE_CELLS)
    assert cells["racecar-8"] == set(CELLS) | set(fidelity_design.POOLED)
    assert cells["racecar-16"] == set(CELLS)
    tuned = {env for env, _, role, *_ in rows if role == "finetune"}
    assert tuned == {"racecar-8"}
    tunes = [ev.deps[0] for env, _, role, *_, ev in rows if role == "finetune"]
    airl_1 = {n.env: n for n in nodes if n.kind == "airl" and n.seed == 1
              and n.env.startswith("racecar-8")}  # fmt: skip
    assert set(airl_1) == {"racecar-8", "racecar-8:observation=absolute"}  # ours, their policy
    assert {t.seed for t in tunes} == {1, 2, 3}
    assert all(t.deps[0] == airl_1[t.env] for t in tunes)  # each from seed 1's AIRL
    paired = {(cell, ev.deps[0].seed): ev.deps[0] for env, cell, role, *_, ev in rows
              if env == "racecar-8" and role == "cbfirl"}  # fmt: skip
    # seed 1's fine-tune is its paired run; the others are new runs of the same stage
    for t in tunes:
        cell = next(c for c in fidelity_design.FINE_TUNED if paired[(c, 1)].config == t.config)
        assert (t == paired[(cell, t.seed)]) == (t.seed == 1)


def _design_rows(airl, tunes, paired, scenarios=20):
    """Episodes of AIRL's runs, one checkpoint's fine-tunes and the paired runs: each run's
    contacts the same on every scenario."""
    name = fidelity_design.cell_name(fidelity_report.THEIRS_POOLED)
    cells = []
    for role, cell, values in (("airl", "airl, the authors' policy", airl),
                               ("finetune", name, tunes), ("cbfirl", name, paired)):  # fmt: skip
        for seed, c in enumerate(values, 1):
            labels = {"env": "e", "cell": cell, "role": role, "seed": seed, "protocol": "ours",
                      "eval_seed": 0}  # fmt: skip
            cells.append((labels, _episodes([c] * scenarios)))
    return episode_frame(cells)


def test_the_paper_design_splits_into_the_checkpoints_luck_and_the_fine_tuning():
    # the checkpoint (AIRL seed 1) collides half as often as the mean of the AIRL runs and
    # fine-tuning it changes nothing: the paper's arithmetic still shows -50%
    df = _design_rows(airl=[2, 6, 4], tunes=[2, 2, 2], paired=[2, 6, 1])
    (r,) = fidelity.paper_design(df).itertuples()
    assert r.design_vs_airl == pytest.approx(-0.5)
    assert r.checkpoint_luck == pytest.approx(-0.5)
    assert r.finetune_vs_checkpoint == pytest.approx(0.0)
    assert (r.one_per_checkpoint_lo, r.one_per_checkpoint_hi) == pytest.approx((-0.75, 0.5))
    assert r.lo <= -0.5 <= r.hi


def _cell_effect(row, vs_control, hi, loss_vs_control, loss_vs_airl):
    """A cell's effect: its change against its control with the interval's upper end, and
    the lower ends of its success differences from its control and from AIRL."""
    return {"env": "racecar-8", "protocol": "ours", "eval_seed": fidelity_design.VALIDATION,
            "row": row, "vs_control": vs_control, "hi": hi, "control_success": 0.9,
            "success_vs_control_lo": loss_vs_control,
            "success_vs_airl_lo": loss_vs_airl}  # fmt: skip


def test_the_decision_takes_the_best_cell_whose_bounds_pass():
    eff = pd.DataFrame([
        _cell_effect("a", -0.30, -0.20, -0.17, -0.15),  # safer but stops: success falls
        _cell_effect("b", -0.20, -0.16, -0.04, -0.04),
        _cell_effect("c", -0.25, -0.18, -0.03, -0.04),
        _cell_effect("d", -0.05, +0.05, -0.02, -0.02),
        _cell_effect("e", -0.40, -0.30, -0.01, -0.85),  # its control stops as well
        _cell_effect("f", -0.30, -0.10, -0.02, -0.02),  # -30%, but 15% not established
    ])  # fmt: skip
    chosen = fidelity.decision(eff)
    assert chosen["passing"] == ["b", "c"] and chosen["replaces_our_cbfirl"] == "c"
    none = fidelity.decision(eff[eff.row.isin(["a", "d", "e", "f"])])
    assert none["passing"] == [] and none["replaces_our_cbfirl"] is None


def test_a_pooled_cell_and_its_control_train_on_the_demonstrations_scenarios():
    train = fidelity.TRAIN_PROFILES["paper"]
    pooled = fidelity_design.cell_stage(train, (1, 1, 1, 1, 1), "racecar-8")
    assert pooled.scenarios == "demonstrations"
    assert fidelity_design.cell_stage(train, (1, 1, 1, 1), "racecar-8").scenarios is None
    assert fidelity_design.control_of((1, 1, 1, 1, 1)) == (0, 1, 1, 0, 1)
    assert fidelity_design.control_of((1, 0, 1, 0)) == (0, 0, 1, 0)
    assert fidelity_design.cell_name((0, 0, 0, 0, 1)).endswith("scenarios=demonstrations")
    assert fidelity_design.cell_name((0, 0, 0, 0)) == fidelity_design.cell_name((0, 0, 0, 0, 0))


@pytest.mark.parametrize("env, weight, entropy, epochs, kl", [
    ("racecar-8", 1000.0, 0.01, 65, 0.001), ("racecar-16", 7500.0, 0.001, 75, 0.01),
    ("drone-32", 1000.0, 0.01, 65, 0.001),  # no script of theirs: their cars' (racecar-8's)
])  # fmt: skip
def test_the_authors_cell_runs_their_script_on_each_env(env, weight, entropy, epochs, kl):
    train = fidelity.TRAIN_PROFILES["paper"]
    stage = fidelity_design.cell_stage(train, (1, 1, 1, 1), env)
    assert (stage.weight, stage.entropy_coef, stage.iterations, stage.max_kl) == (
        weight, entropy, epochs, kl)  # fmt: skip
    assert (stage.steps_per_iteration, stage.train_horizon) == (10_000, 50)
    assert (stage.trpo_ratio, stage.line_search, stage.baseline) == (
        "previous-step", "states", "linear")  # fmt: skip
    assert (stage.disc_lr, stage.disc_batch, stage.replay_paths) == (1e-2, 32, 2000)
    assert (stage.lookahead_obstacles, stage.pad_last) == ("recorded", True)
    ours_loss = fidelity_design.cell_stage(train, (0, 1, 0, 1), env)  # their generator, eq. 4
    assert ours_loss.weight == train.cbfirl.weight and ours_loss.states == train.airl.minibatch
    smoke = fidelity.TRAIN_PROFILES["smoke"]
    small = fidelity_design.cell_stage(smoke, (1, 1, 1, 1), env)  # their budget, scaled down
    assert small.iterations == max(1, round(epochs * smoke.cbfirl.iterations / 30))
    assert small.steps_per_iteration == 1250


def test_the_fidelity_tables_compile_with_pdflatex(pdflatex):
    df = _fraction_rows()
    df = pd.concat([df, df.assign(protocol="paper")], ignore_index=True)
    pdflatex(t=fidelity_report.latex(fidelity.effects(df), fidelity.paper_design(df)))


def test_the_authors_drone_cells_at_both_radii_and_look_aheads_share_one_control():
    nodes, rows = fidelity.build_nodes(fidelity.PROFILES["paper"], ["drone-32"], [1])
    runs = {(cell, role): ev.deps[0] for _, cell, role, *_, ev in rows if cell}
    theirs = [c for c in fidelity_design.DRONE_CELLS if c[3]]
    barriers = {c: runs[c, "cbfirl"].deps[1] for c in theirs}
    radius = {c: barriers[c].config["barrier"].get("observation_radius", 1.0) for c in theirs}
    assert radius[(1, 1, 1, 1)] == pytest.approx(0.6 / 0.07)  # scaled to the drone
    assert radius[fidelity_report.THEIRS_CARS_RADIUS] == radius[fidelity_report.THEIRS_BOTH] == 1.0
    assert barriers[(1, 1, 1, 1)] == barriers[fidelity_report.THEIRS_THREE_STEPS]
    for c in theirs:
        config = barriers[c].config["barrier"]
        assert config["loss"] == "authors" and config["top_k"] == 12
        assert config["epsilon"] == 2e-4 and config["draws"] == "cycled"
        lookahead = runs[c, "cbfirl"].config["cbfirl"].get("lookahead", 2)
        assert lookahead == (3 if c[6:] == (1,) else 2)
    assert len({runs[c, "control"].key for c in theirs}) == 1  # w = 0: neither acts
    for role in ("cbfirl", "control"):  # their generator in the cell and in its control
        stage = runs[(1, 1, 1, 1), role].config["cbfirl"]
        theirs = fidelity_design.AUTHORS_GENERATOR
        assert {k: stage[k] for k in theirs} == theirs
    assert runs[(1, 1, 1, 1), "cbfirl"].config["cbfirl"]["replacement"] is True
    assert "replacement" not in runs[(0, 0, 0, 0), "cbfirl"].config["cbfirl"]
    names = {fidelity_design.cell_name(c) for c in fidelity_design.DRONE_CELLS}
    assert fidelity_design.cell_name(fidelity_report.THEIRS_BOTH) == (
        "loss=authors generator=trpo cloning=none barrier=authors r_obs=1.0 lookahead=3"
    )
    assert len(names) == len(fidelity_design.DRONE_CELLS)


def test_the_report_lists_every_setting_the_authors_cell_changes():
    rows = fidelity_report.deviations(TRAIN_PROFILES["paper"], ["racecar-8", "drone-32"])
    table = {k: (a, b) for k, a, b in rows}
    for key, theirs in [
        ("training.entropy_coef", "0.01"), ("training.advantages", "per-step"),
        ("training.line_search", "states"), ("training.policy", "gaussian"),
        ("training.trpo_ratio", "previous-step"), ("training.gae_lambda", "0.98"),
        ("training.baseline", "linear"), ("training.disc_lr", "0.01"),
        ("training.steps_per_iteration", "10000"), ("training.train_horizon", "50"),
        ("stage.iterations", "65"), ("stage.pad_last", "True"),
        ("training.generator", "trpo"), ("training.bc_coef", "0.0"),
        ("stage.replacement", "True"), ("stage.states", "32"), ("barrier.loss", "authors"),
        ("barrier.top_k", "12"), ("barrier.epsilon", "0.0002"), ("barrier.draws", "cycled"),
    ]:  # fmt: skip
        assert table[key][1] == theirs, key
    assert table["barrier.observation_radius"] == ("1.0", "1 (racecar-8), 8.57 (drone-32)")
    assert all(a != b for a, b in table.values())


def test_the_authors_generator_fine_tunes_airl_runs_of_their_policy_on_their_observation():
    nodes, rows = fidelity.build_nodes(fidelity.PROFILES["smoke"], ["racecar-8"], [1])
    runs = {(cell, role): ev.deps[0] for _, cell, role, *_, ev in rows}
    theirs, ours = runs[(1, 1, 1, 1), "cbfirl"], runs[(0, 0, 0, 0), "cbfirl"]
    start = theirs.deps[0]
    assert start.env == "racecar-8:observation=absolute" and start.kind == "airl"
    airl = start.config["airl"]
    assert tuple(airl["policy_hidden"]) == (32, 32) and airl["normalise"] is False
    assert theirs.config["airl"] == airl  # the stage builds the networks it restores
    assert runs[(0, 1, 1, 0), "control"].deps[0] == start  # its control: the same start
    assert ours.deps[0].env == "racecar-8" and "airl" not in ours.config
    assert fidelity.label(fidelity.AIRL_CELLS[1], "airl") == "airl, the authors' policy"
