import json

import pytest

from studies import cache as cache_cli
from studies import grid
from studies.grid import StudyProfile, build_grid, run_grid

TINY = StudyProfile(train_profile="smoke", seeds=1, episodes=10, bootstrap=200)


@pytest.fixture
def study(tmp_path, monkeypatch):
    """A finished tiny study (the smoke profile's nodes) in an empty cache."""
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    monkeypatch.setitem(grid.PROFILES, "smoke", TINY)
    nodes = build_grid(TINY, ["racecar-8"], ["airl", "airl+qp"], [1])
    run_grid(nodes, grid.study_cache(), None, progress=False)
    return tmp_path, nodes


@pytest.mark.slow
def test_prune_removes_only_what_no_current_config_reaches(study, capsys, monkeypatch):
    root, nodes = study
    # a run of another config (an older filter setting, say), and a dataset nobody reads
    stale = root / "ablation" / "racecar-8" / "airl-qp-s1-0123456789"
    stale.mkdir()
    (stale / "result.json").write_text("{}")
    orphan = root / "data" / "racecar-8-00000000deadbeef.pt"
    orphan.write_bytes(b"x" * 1000)
    listed = {e.paths[0]: e for e in cache_cli.entries()}
    assert not listed[stale].reached and not listed[orphan].reached
    for n in nodes:
        path = n.folder(grid.study_cache())
        assert listed[path].reached, n.name
        assert f"{n.kind} racecar-8" in listed[path].description  # from its node.json
    assert cache_cli.main(["prune", "--dry-run"]) == 0
    assert stale.exists() and orphan.exists()
    assert "would remove" in capsys.readouterr().out
    assert cache_cli.main(["prune"]) == 0
    assert not stale.exists() and not orphan.exists()
    for n in nodes:  # nothing a current config reaches is touched: the study only re-renders
        assert (n.folder(grid.study_cache()) / "result.json").exists()
    results, ran = run_grid(nodes, grid.study_cache(), None, progress=False)
    assert ran == [] and set(results) == set(nodes)
    assert cache_cli.main(["list"]) == 0
    assert "0 unreached" in capsys.readouterr().out.splitlines()[-1]
    assert json.loads((nodes[-1].folder(grid.study_cache()) / "node.json").read_text())["seed"] == 1
