import itertools

import numpy as np
import pandas as pd
import pytest

from studies import fidelity, grid
from studies.fidelity import CELLS, FACTORS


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
        for n in grid.build_grid(grid.PROFILES["paper"], ["racecar-8"], list(grid.METHODS), [1])
    }
    ours = {(cell, role): ev.deps[0] for _, cell, role, *_, ev in rows}
    assert ours[((0, 0, 0, 0), "cbfirl")].key == ablation[("cbfirl", 1)]
    assert ours[((0, 0, 0, 0), "control")].key == ablation[("cbfirl-w0", 1)]
    assert ours[((), "airl")].key == ablation[("airl", 1)]
    cells = [n for n in nodes if n.kind == "cbfirl"]
    controls = [n for n in nodes if n.kind == "cbfirl-w0"]
    assert len({n.key for n in cells}) == 8  # one run per cell
    assert len({n.key for n in controls}) == 4  # one control per generator and cloning


def test_main_effects_are_the_difference_of_the_levels_means():
    rows = []
    for seed, cell in itertools.product((1, 2), CELLS):
        # the authors' loss halves collisions against the control; nothing else matters
        for role, collisions in (("cbfirl", 1.0 if not cell[0] else 0.5), ("control", 1.0)):
            rows.append(
                {"env": "e", "cell": fidelity.cell_name(cell), "role": role, "seed": seed,
                 "protocol": "ours", "eval_seed": 0, "success_rate": 1.0,
                 "collisions_per_episode": collisions, "paper_collisions_per_episode": 0.0,
                 **dict(zip(FACTORS, cell, strict=True))}
            )  # fmt: skip
        rows.append(
            {"env": "e", "cell": "airl", "role": "airl", "seed": seed, "protocol": "ours",
             "eval_seed": 0, "success_rate": 1.0, "collisions_per_episode": 2.0,
             "paper_collisions_per_episode": 0.0, **dict.fromkeys(FACTORS, -1)}
        )  # fmt: skip
    eff = fidelity.effects(pd.DataFrame(rows), resamples=100).set_index("row")
    assert eff.loc["main effect of loss", "vs_control"] == pytest.approx(-0.5)
    for f in ("generator", "cloning", "barrier"):
        assert eff.loc[f"main effect of {f}", "vs_control"] == pytest.approx(0.0)
    cell = fidelity.cell_name((1, 0, 0, 1))
    assert eff.loc[cell, "vs_airl"] == pytest.approx(-0.75)
    assert np.isfinite(eff.loc["main effect of loss", "lo"])


@pytest.mark.slow
def test_smoke_study_writes_its_outputs_and_reruns_from_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    args = ["--profile", "smoke", "--quiet", "--jobs", "1"]
    assert fidelity.main([*args, "--out", str(tmp_path / "a")]) == 0
    outputs = ("results/fidelity.csv", "results/fidelity.md", "paper/tables/fidelity.tex")
    first = {f: (tmp_path / "a" / f).read_bytes() for f in outputs}
    assert b"main effect of loss" in first["results/fidelity.md"]
    csv = pd.read_csv(tmp_path / "a/results/fidelity.csv")
    assert set(csv.role) == {"airl", "cbfirl", "control"} and set(csv.protocol) == {"ours", "paper"}

    def must_not_run(node, cache, inputs):
        raise AssertionError(f"{node.name} ran again")

    monkeypatch.setattr(grid, "execute", must_not_run)
    assert fidelity.main([*args, "--out", str(tmp_path / "b")]) == 0
    assert all((tmp_path / "b" / f).read_bytes() == first[f] for f in outputs)
