import json

import pytest
import torch

from cbfirl import airl, train


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))


def _rows(run):
    return [json.loads(r) for r in (run / "metrics.jsonl").read_text().splitlines()]


def test_airl_then_cbfirl_smoke(tmp_path):
    r = train.train("cbfirl", "racecar-8", 1, tmp_path / "cbfirl", profile="smoke")
    assert (tmp_path / "cbfirl" / "airl" / "checkpoint.pt").exists()
    assert len(_rows(tmp_path / "cbfirl")) == train.PROFILES["smoke"].cbfirl.iterations
    assert {"success_rate", "collisions_per_episode", "barrier_heldout"} <= set(r)
    ckpt = train.load_checkpoint(tmp_path / "cbfirl")
    assert ckpt["complete"] and ckpt["method"] == "cbfirl" and "barrier" in ckpt
    assert ckpt["versions"]["torch"] == str(torch.__version__)
    policy, env = train.load_policy(tmp_path / "cbfirl")
    assert env == "racecar-8"


def test_same_seed_same_run(tmp_path):
    a = train.train("airl", "racecar-8", 3, tmp_path / "a", profile="smoke")
    b = train.train("airl", "racecar-8", 3, tmp_path / "b", profile="smoke")
    assert _rows(tmp_path / "a") == _rows(tmp_path / "b")
    assert a["collisions_per_episode"] == b["collisions_per_episode"]
    pa, pb = train.load_checkpoint(tmp_path / "a"), train.load_checkpoint(tmp_path / "b")
    for k, v in pa["policy"].items():
        torch.testing.assert_close(v, pb["policy"][k], rtol=0, atol=0)


def test_interrupted_run_resumes_without_repeating(tmp_path, monkeypatch):
    full = tmp_path / "full"
    train.train("airl", "racecar-8", 2, full, profile="smoke", checkpoint_every=1)
    real, calls = airl.iterate, {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    run = tmp_path / "run"
    monkeypatch.setattr(airl, "iterate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train.train("airl", "racecar-8", 2, run, profile="smoke", checkpoint_every=1)
    assert len(_rows(run)) == 2
    monkeypatch.setattr(airl, "iterate", real)
    train.train("airl", "racecar-8", 2, run, profile="smoke", resume=True, checkpoint_every=1)
    assert _rows(run) == _rows(full)


@pytest.mark.parametrize(
    "args,message",
    [
        (["--method", "gail", "--env", "racecar-8"], "valid: airl, cbfirl"),
        (["--method", "airl", "--env", "boat"], "valid: racecar-8"),
        (["--method", "airl", "--env", "racecar-8", "--seed", "-1"], "non-negative"),
        (["--method", "cbfirl", "--env", "racecar-8", "--airl", "/nonexistent"], "not found"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, message, tmp_path, capsys):
    assert train.main([*args, "--out", str(tmp_path / "o"), "--profile", "smoke"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_corrupt_checkpoint(tmp_path, capsys):
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"\x80\x02garbage")
    args = [
        "--method",
        "cbfirl",
        "--env",
        "racecar-8",
        "--airl",
        str(bad),
        "--out",
        str(tmp_path / "o"),
    ]
    assert train.main(args) == 2
    assert "corrupt checkpoint" in capsys.readouterr().err


def test_metrics_also_go_to_tensorboard_when_installed(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train.train("airl", "racecar-8", 1, tmp_path, profile="smoke")
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    steps = [e.step for e in events.Scalars("airl/success_rate")]
    assert steps == list(range(1, train.PROFILES["smoke"].airl.iterations + 1))
