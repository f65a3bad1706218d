import csv

from studies import certify_benchmark


def test_small_run_verifies_each_condition_and_writes_its_rows(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "r.csv"
    args = ["--profile", "smoke", "--envs", "racecar-8,unicycle-8", "--boxes", "2000",
            "--runs", "2", "--out", str(out), "--quiet"]  # fmt: skip
    assert certify_benchmark.main(args) == 0
    rows = list(csv.DictReader(out.open()))
    assert [(r["env"], r["condition"], r["dims"]) for r in rows] == [
        ("racecar-8", "R1", "4"), ("racecar-8", "R3", "4"),
        ("unicycle-8", "R1", "6"), ("unicycle-8", "R3", "6"),
    ]  # fmt: skip
    for r in rows:
        runs = [float(x) for x in r["boxes_per_s_runs"].split()]
        assert len(runs) == 2 and min(runs) <= float(r["boxes_per_s_median"]) <= max(runs)
        assert 2000 <= int(r["boxes"]) and 0 <= float(r["certified_share"]) <= 1
    text = capsys.readouterr().out
    assert "| racecar-8 | 4 | R1 |" in text
    assert "| braking (valid) | R3 |" in text and "| network fitted to it | R3 |" in text


def test_an_unknown_env_is_one_line(capsys, exit_code):
    assert exit_code(certify_benchmark.main, ["--envs", "nope"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
