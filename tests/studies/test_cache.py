import json
import re

import pytest

from cbfirl.io import CACHE_TAG, mark_cache
from studies import cache as cache_cli
from studies.command import register_study
from studies.grid import build_grid
from studies.profiles import PROFILES, StudyProfile
from studies.runner import run_grid, study_cache

TINY = StudyProfile(train_profile="smoke", seeds=1, episodes=10, bootstrap=200)


@pytest.fixture
def study(tmp_path, monkeypatch):
    """A finished tiny study (the smoke profile's nodes) in an empty cache."""
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    monkeypatch.setitem(PROFILES, "smoke", TINY)
    nodes = build_grid(TINY, ["racecar-8"], ["airl", "airl+qp"], [1])
    run_grid(nodes, study_cache(), None, progress=False)
    return tmp_path, nodes


@pytest.mark.slow
def test_prune_removes_only_what_no_current_config_reaches(study, capsys, monkeypatch):
    root, nodes = study
    # a run of another config (an older filter setting, say), and a dataset nobody reads
    stale = root / "ablation" / "racecar-8" / "airl-qp-s1-0123456789"
    stale.mkdir()
    (stale / "result.json").write_text("{}")
    (stale / "node.json").write_text(json.dumps({"kind": "airl", "env": "racecar-8", "seed": 1}))
    orphan = root / "data" / "racecar-8-00000000deadbeef.pt"
    orphan.write_bytes(b"x" * 1000)
    (root / "data" / "racecar-8-00000000deadbeef.pt.sha256").write_text("0" * 64 + "\n")
    listed = {e.paths[0]: e for e in cache_cli.entries()}
    assert not listed[stale].reached and not listed[orphan].reached
    for n in nodes:
        path = n.folder(study_cache())
        assert listed[path].reached, n.name
        assert f"{n.kind} racecar-8" in listed[path].description  # from its node.json
    assert cache_cli.main(["prune", "--dry-run"]) == 0
    assert stale.exists() and orphan.exists()
    assert "would remove" in capsys.readouterr().out
    assert cache_cli.main(["prune"]) == 0  # a dry run unless told --delete
    assert stale.exists() and orphan.exists()
    assert "nothing removed: prune --delete removes them" in capsys.readouterr().out
    assert cache_cli.main(["prune", "--delete"]) == 0
    assert not stale.exists() and not orphan.exists()
    for n in nodes:  # nothing a current config reaches is touched: the study only re-renders
        assert (n.folder(study_cache()) / "result.json").exists()
    results, ran = run_grid(nodes, study_cache(), None, progress=False)
    assert ran == [] and set(results) == set(nodes)
    assert cache_cli.main(["list"]) == 0
    assert "0 unreached" in capsys.readouterr().out.splitlines()[-1]
    assert json.loads((nodes[-1].folder(study_cache()) / "node.json").read_text())["seed"] == 1


def _fake_node(folder, kind="airl", env="racecar-8", seed=1):
    """A node folder with its node.json, in a cache tagged as the toolkit's (no work done)."""
    folder.mkdir(parents=True, exist_ok=True)
    mark_cache(folder.parent.parent.parent)
    (folder / "node.json").write_text(json.dumps({"kind": kind, "env": env, "seed": seed}))
    return folder


def _fake_nodes(nodes, cache):
    """Each node's folder with a node.json, as a finished study leaves it (no work done)."""
    for n in nodes:
        _fake_node(n.folder(cache), n.kind, n.env, n.seed)


def test_prune_keeps_every_studys_nodes_on_every_profile(tmp_path, monkeypatch, capsys):
    from studies import ablation, fidelity, frontier

    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    cache = study_cache()
    smoke = [*ablation.reachable("smoke"), *fidelity.reachable("smoke")]
    smoke += frontier.reachable("smoke")
    paper = fidelity.reachable("paper")
    _fake_nodes([*smoke, *paper], cache)
    stale = _fake_node(cache / "racecar-8" / "stage-s1-0123456789")
    assert cache_cli.main(["prune", "--delete"]) == 0
    assert "1 entries, freed" in capsys.readouterr().out
    assert not stale.exists()
    assert all(n.folder(cache).exists() for n in [*smoke, *paper])
    # reached at the given profiles only: the paper fidelity nodes are no smoke study's
    paper_only = {n.folder(cache) for n in paper} - {n.folder(cache) for n in smoke}
    assert cache_cli.main(["prune", "--profiles", "smoke"]) == 0
    assert paper_only and f"{len(paper_only)} entries, would free" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["prune", "--delete", "--dry-run"], "--delete and --dry-run contradict each other"),
        (["list", "--delete"], "--delete goes with prune"),
        (["prune", "--profiles", "huge"], "unknown profile 'huge'"),
        (["sweep"], "invalid choice"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, message, tmp_path, monkeypatch, capsys, exit_code):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    assert exit_code(cache_cli.main, args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_prune_on_a_cache_it_cannot_write_is_one_line(tmp_path, monkeypatch, capsys):
    # root writes into read-only folders, so the refusal of a read-only filesystem is mocked
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    stale = _fake_node(study_cache() / "racecar-8" / "airl-s1-0123456789")

    def refuse(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(cache_cli.shutil, "rmtree", refuse)
    assert cache_cli.main(["prune", "--delete"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        f"error: cannot remove {stale} (Permission denied); 0 of 1 unreached entries "
        "removed before it"
    )
    assert stale.exists()


def test_prune_removes_nothing_from_a_folder_the_toolkit_did_not_write(
    tmp_path, monkeypatch, capsys, exit_code
):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    mine = tmp_path / "data" / "my_dataset.pt"
    mine.parent.mkdir()
    mine.write_bytes(b"my own data")
    theirs = tmp_path / "ablation" / "results" / "run1"
    theirs.mkdir(parents=True)
    (theirs / "result.json").write_text("{}")
    assert exit_code(cache_cli.main, ["prune", "--delete"]) == 2
    err = capsys.readouterr().err.strip()
    assert f"has no {CACHE_TAG}" in err and len(err.splitlines()) == 1
    assert mine.exists() and theirs.exists()
    # tagged, it still keeps what it cannot read as its own: an unsealed file, a folder
    # without a node.json, or one whose node.json lacks the fields a study writes
    mark_cache(tmp_path)
    odd = theirs.parent / "run2"
    odd.mkdir()
    (odd / "node.json").write_text(json.dumps({"kind": "airl"}))
    assert cache_cli.main(["prune", "--delete"]) == 0
    assert "0 entries, freed 0.0 MB" in capsys.readouterr().out
    assert mine.exists() and theirs.exists() and odd.exists()
    assert cache_cli.main(["list"]) == 0
    listed = capsys.readouterr().out
    assert "kept" in listed and "not surely the toolkit's" in listed


@pytest.mark.parametrize("part", ["", "data", "ablation"])
@pytest.mark.parametrize("action", ["list", "prune"])
def test_a_cache_that_is_a_file_is_one_line(part, action, tmp_path, monkeypatch, capsys, exit_code):
    root = tmp_path / "cache"
    if part:
        root.mkdir()
    (root / part if part else root).write_text("not a folder")
    monkeypatch.setenv("CBFIRL_CACHE", str(root))
    assert exit_code(cache_cli.main, [action]) == 2
    err = capsys.readouterr().err.strip()
    assert "is a file, not a folder" in err and len(err.splitlines()) == 1


@pytest.mark.slow
def test_every_smoke_study_then_prune_then_again_runs_nothing(tmp_path, monkeypatch, capsys):
    from studies import ablation, fidelity, frontier

    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    studies = {
        ablation: ["--envs", "racecar-8", "--no-figures"],  # the smoke profile on one env
        fidelity: [],
        frontier: [],
    }

    def run_all(tag: str) -> list[str]:
        lines = []
        for study, extra in studies.items():
            out = tmp_path / f"{tag}-{study.__name__}"
            args = ["--profile", "smoke", "--jobs", "1", "--quiet", "--out", str(out), *extra]
            assert study.main(args) == 0
            last = capsys.readouterr().out.strip().splitlines()[-1]
            lines.append(int(re.search(r"\((\d+) run now", last).group(1)))
        return lines

    assert all(ran > 0 for ran in run_all("first"))
    assert cache_cli.main(["prune", "--delete"]) == 0
    assert capsys.readouterr().out.strip().endswith("0 entries, freed 0.0 MB")
    assert run_all("again") == [0, 0, 0]  # the prune took nothing any of them uses


def test_a_study_registered_in_one_call_has_its_nodes_kept(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    grid = build_grid(TINY, ["racecar-16"], ["airl"], [7])
    nodes = [n for n in grid if n.spec.kind == "airl"]  # of no registered study
    assert len(nodes) == 1
    assert not {n.folder(study_cache()).resolve() for n in nodes} & cache_cli.reached_paths()
    register_study("toy", {"toy": TINY}, lambda profile: nodes)
    try:
        assert "toy" in cache_cli.STUDIES
        reached = cache_cli.reached_paths(("toy",))
        assert {n.folder(study_cache()).resolve() for n in nodes} <= reached
    finally:
        del cache_cli.STUDIES["toy"]
