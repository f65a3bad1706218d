import json

import pytest

from cbfirl.barrier import load_barrier
from studies import ablation, diagnose
from studies.grid import build_grid
from studies.nodes import report_node
from studies.profiles import PROFILES, StudyProfile

SMALL = StudyProfile(train_profile="smoke", seeds=1, episodes=40, report_episodes=30,
                     bootstrap=100)  # fmt: skip
"""Reports on other scenarios than its runs' own, as the paper profile does."""


def test_classify():
    assert diagnose.classify(0.5, 0.0) == "moving"
    assert diagnose.classify(0.0, 0.3) == "deadlock"
    assert diagnose.classify(0.01, 0.0) == "stopped short"


def test_needs_a_finished_study(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    assert diagnose.main(["--profile", "smoke", "--envs", "racecar-8"]) == 2
    err = capsys.readouterr().err.strip()
    assert "have not finished" in err and "\n" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--profile", "huge"], "unknown profile"),
        (["--envs", "mars"], "unknown env 'mars'"),
        (["--seeds", "0"], "--seeds"),
        (["--methods", "airl"], "unknown method 'airl'"),
        (["--filter.slack-weight", "-1"], "--filter.slack-weight must be positive"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, message, tmp_path, monkeypatch, capsys, exit_code):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    assert exit_code(diagnose.main, args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


@pytest.mark.slow
def test_every_missed_episode_is_classified(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setitem(PROFILES, "small", SMALL)
    args = ["--profile", "small", "--envs", "racecar-8", "--methods", "airl+qp,cbfirl+qp"]
    assert ablation.main([*args, "--out", str(tmp_path), "--quiet", "--no-figures"]) == 0
    nodes = {n.kind: n for n in build_grid(SMALL, ["racecar-8"], ["airl+qp"], [1])}
    cache = tmp_path / "cache" / "ablation"

    def per_episode(node):
        return json.loads((node.folder(cache) / "result.json").read_text())["per_episode"]

    reported = report_node(nodes["airl"], SMALL)  # AIRL on the scenarios the study reports
    pairs = zip(per_episode(reported)["success"], per_episode(nodes["airl+qp"])["success"],
                strict=True)  # fmt: skip
    expected = sum(a and not q for a, q in pairs)
    assert expected > 0  # the seeds give such episodes, so the replay is exercised
    barrier, _ = load_barrier(nodes["barrier"].folder(cache) / "barrier.pt")
    counts = diagnose.failures(nodes["airl+qp"], cache, SMALL, barrier)
    assert sum(counts.values()) == expected
    leads = diagnose.contact_leads(nodes["airl"], cache, SMALL, barrier)
    assert len(leads) == sum(per_episode(reported)["contacts"])  # the env's own count
    assert all(0 <= k <= 100 for k in leads)
    # a run whose backend failed on some states: diagnose reports and warns about it
    path = nodes["airl+qp"].folder(cache) / "result.json"
    result = json.loads(path.read_text())
    path.write_text(json.dumps({**result, "unsolved_fraction": 0.0125}))
    capsys.readouterr()
    args = ["--profile", "small", "--envs", "racecar-8", "--methods", "airl+qp,cbfirl+qp"]
    assert diagnose.main(args) == 0
    out, err = capsys.readouterr()
    row = next(line for line in out.splitlines() if "AIRL+QP" in line)
    assert row.split()[-1] == "1.25%"  # the unsolved column
    assert "the QP backend failed on 1.25% of the filtered states" in err
