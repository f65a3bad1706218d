import json

import pandas as pd
import pytest

from solvers.config import UsageError
from studies import certified
from studies.episodes import read_episodes
from studies.grid import build_grid
from studies.methods import METHODS
from studies.nodes import reported_evaluation
from studies.profiles import PROFILES

PAPER = certified.PROFILES["paper"]


def test_every_cell_filters_the_ablations_runs_on_its_barrier_under_the_certificates_model():
    nodes, rows = certified.build_nodes(PAPER, ["racecar-8"], [1, 2])
    ablation = build_grid(PROFILES["paper"], ["racecar-8"], list(METHODS), [1, 2])
    cells = {(kind, method, seed): node for _, kind, method, seed, node in rows}
    learned = next(n for n in ablation if n.kind == "barrier")
    for seed in (1, 2):
        airl = next(n for n in ablation if n.kind == "airl" and n.seed == seed)
        for method in certified.FILTERED:
            for kind in certified.BARRIERS:
                cell = cells[(kind, method, seed)]
                assert cell.deps[0] == airl  # the ablation's AIRL run
                assert cell.spec.config.obstacle_model == "constant-velocity"  # the certificate's
                assert cell.spec.evaluation == reported_evaluation(PAPER)  # its reported ones
                assert (cell.deps[1] == learned) == (kind == "learned")
    retrained = cells[("certified", "airl+qp", 1)].deps[1]
    assert isinstance(retrained.spec, certified.CertifiedBarrierSpec)
    assert retrained.deps[1] == learned  # retrained from it
    assert retrained.config["certify"]["rounds"] == 10
    fitted = cells[("braking", "airl+qp", 1)].deps[1]
    assert isinstance(fitted.spec, certified.ReferenceBarrierSpec) and fitted.deps[1] == learned
    assert fitted.kind == "barrier" and fitted.key != retrained.key
    assert len(nodes) == len(set(nodes))


def test_an_env_whose_pair_the_verifier_does_not_take_is_refused(fast_readout_env):
    certified.check_envs(["racecar-8", "racecar-16", "unicycle-8", "drone-32"])
    with pytest.raises(UsageError, match="fast-8 has no certified barrier: robot fast's readout"):
        certified.check_envs(["racecar-8", fast_readout_env])
    assert certified.main(["--envs", fast_readout_env, "--profile", "smoke"]) == 2


@pytest.mark.slow
def test_smoke_study_writes_its_outputs_and_reruns_from_cache(tmp_path, monkeypatch, nothing_runs):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    args = ["--profile", "smoke", "--quiet", "--jobs", "2"]
    assert certified.main([*args, "--out", str(tmp_path / "a")]) == 0
    outputs = ("results/certified.csv", "results/certified.md", "results/certified.json",
               "results/certified.episodes.csv.gz", "results/certified.claims.csv")  # fmt: skip
    first = {f: (tmp_path / "a" / f).read_bytes() for f in outputs}
    runs = pd.read_csv(tmp_path / "a/results/certified.csv")
    assert set(zip(runs.barrier, runs.method, strict=True)) == {
        (b, m) for b in certified.BARRIERS for m in certified.FILTERED
    }
    table = read_episodes(tmp_path / "a/results/certified.episodes.csv.gz")
    assert len(table) == len(runs) * certified.PROFILES["smoke"].episodes
    md = first["results/certified.md"].decode()
    assert "| racecar-8 | certified | 0 |" in md and "| racecar-8 | certified | 1 |" in md
    assert "| racecar-8 | braking | 0 |" in md  # the fitted barrier's one certificate
    meta = json.loads(first["results/certified.json"])
    why = pd.DataFrame(meta["causes"]).set_index(["barrier", "method"])
    counted = table.groupby(["barrier", "method"]).contacts.sum()
    assert (why.contacts == counted.reindex(why.index)).all()  # the replay is the evaluation
    assert (why[list(certified.CAUSES)].sum(axis=1) == why.contacts).all()
    assert (why[list(certified.LEFT)].sum(axis=1) == why.outside).all()  # each outside one
    assert "## What precedes each contact" in md
    claims = pd.read_csv(tmp_path / "a/results/certified.claims.csv")
    assert set(claims.id) == {c.id for c in certified.claims(["racecar-8"])}

    nothing_runs()
    assert certified.main([*args, "--out", str(tmp_path / "b")]) == 0
    assert all((tmp_path / "b" / f).read_bytes() == first[f] for f in outputs
               if not f.endswith(".json"))  # fmt: skip
