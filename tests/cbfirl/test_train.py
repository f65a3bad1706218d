import json
from dataclasses import replace

import pytest
import torch

from cbfirl import airl, cli, train
from cbfirl.checkpoints import load_policy, load_run
from cbfirl.envs import make_env
from solvers.config import ConfigError
from solvers.qp_filter import SafetyFilter


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))


def _rows(run):
    """The metrics rows of a run, without the timings (which no two runs share)."""
    rows = [json.loads(r) for r in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in rows]


TIMINGS = ("wall_seconds", "cpu_seconds")


def smoke(method, seed, out, **kw):
    return train.Run(
        method=method, env="racecar-8", seed=seed, out=out, profile="smoke",
        config=train.PROFILES["smoke"], **kw,
    )  # fmt: skip


def test_airl_then_cbfirl_smoke(tmp_path):
    r = train.train(smoke("cbfirl", 1, tmp_path / "cbfirl"))
    assert (tmp_path / "cbfirl" / "airl" / "checkpoint.pt").exists()
    assert len(_rows(tmp_path / "cbfirl")) == train.PROFILES["smoke"].cbfirl.iterations
    assert {"success_rate", "collisions_per_episode", "barrier_heldout"} <= set(r)
    ckpt = load_run(tmp_path / "cbfirl")
    assert ckpt["complete"] and ckpt["method"] == "cbfirl" and "barrier" in ckpt
    assert ckpt["versions"]["torch"] == str(torch.__version__)
    policy, env = load_policy(tmp_path / "cbfirl")
    assert env == "racecar-8"


def test_a_qp_loop_run_trains_behind_the_filter(tmp_path, monkeypatch):
    airl_run = tmp_path / "airl"
    train.train(smoke("airl", 1, airl_run))
    calls = []
    original = SafetyFilter.__call__

    def spy(self, x, u_ref):
        u, info = original(self, x, u_ref)
        calls.append(float(info["intervention"].mean()))
        return u, info

    monkeypatch.setattr(SafetyFilter, "__call__", spy)  # the registry builds the QP filter
    config = replace(train.PROFILES["smoke"], filter=replace(train.FilterConfig(), alpha=2.0))
    run = replace(smoke("qp-loop", 1, tmp_path / "loop", airl_run=airl_run), config=config)
    train.train(run)
    rows, profile = _rows(tmp_path / "loop"), train.PROFILES["smoke"]
    env = make_env("racecar-8")
    assert len(rows) == profile.cbfirl.iterations
    assert len(calls) == profile.cbfirl.iterations * env.horizon  # every step of every rollout
    steps = env.horizon
    for i, row in enumerate(rows):  # each row's intervention is its iteration's mean
        assert row["loop_intervention"] == pytest.approx(
            sum(calls[i * steps : (i + 1) * steps]) / steps
        )
    assert any(c > 0 for c in calls)  # the filter changed some inputs
    ckpt = load_run(tmp_path / "loop")
    assert ckpt["method"] == "qp-loop" and ckpt["config"]["filter"]["alpha"] == 2.0
    assert "barrier" in ckpt and "filter" not in load_run(airl_run)["config"]


def test_same_seed_same_run(tmp_path):
    a = train.train(smoke("airl", 3, tmp_path / "a"))
    b = train.train(smoke("airl", 3, tmp_path / "b"))
    assert _rows(tmp_path / "a") == _rows(tmp_path / "b")
    assert a["collisions_per_episode"] == b["collisions_per_episode"]
    pa, pb = load_run(tmp_path / "a"), load_run(tmp_path / "b")
    for k, v in pa["policy"].items():
        torch.testing.assert_close(v, pb["policy"][k], rtol=0, atol=0)


def _interrupt_at(monkeypatch, call):
    real, calls = airl.iterate, {"n": 0}

    def interrupted(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == call:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(airl, "iterate", interrupted)
    return real


@pytest.mark.parametrize("method", ["airl", "cbfirl", "cbfirl-w0"])
def test_interrupted_run_resumes_exactly(tmp_path, monkeypatch, method, same_checkpoint):
    stage = replace(train.PROFILES["smoke"].cbfirl, iterations=4)
    if method == "cbfirl-w0":
        stage = replace(stage, weight=0.0)
    longer = replace(train.PROFILES["smoke"], cbfirl=stage)
    kind = "airl" if method == "airl" else "cbfirl"
    airl_run = None
    if kind == "cbfirl":
        airl_run = tmp_path / "airl"
        train.train(smoke("airl", 2, airl_run))
    full = tmp_path / "full"
    train.train(replace(smoke(kind, 2, full, airl_run=airl_run), config=longer), every=1)
    run = replace(smoke(kind, 2, tmp_path / "run", airl_run=airl_run), config=longer)
    real = _interrupt_at(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        train.train(run, every=1)
    assert len(_rows(run.out)) == 2
    monkeypatch.setattr(airl, "iterate", real)
    train.train(run, resume=True, every=1)
    assert _rows(run.out) == _rows(full)
    same_checkpoint(load_run(run.out), load_run(full))
    raw = [json.loads(r) for r in (run.out / "metrics.jsonl").read_text().splitlines()]
    walls = [r["wall_seconds"] for r in raw]
    assert walls == sorted(walls)  # the resumed session counts on from the first one


def test_configs_are_the_command_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "LINE_INTERVAL", 0.0)
    out = tmp_path / "o"
    args = ["--method", "airl", "--env", "racecar-8", "--out", str(out), "--profile", "smoke"]
    assert train.main([*args, "--airl.iterations", "2", "--airl.policy-hidden", "16", "8"]) == 0
    # its progress on stderr, a line per iteration in a log: agent-steps, reward, ETA
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("airl racecar-8 s1")]
    assert len(lines) == 3 and "2/2" in lines[-1] and "<00:00" in lines[-1]
    assert "steps=" in lines[-1] and "reward=" in lines[-1] and "disc_acc=" in lines[-1]
    quiet = [*args, "--airl.iterations", "1", "--out", str(tmp_path / "q"), "--quiet"]
    assert train.main(quiet) == 0
    assert capsys.readouterr().err == ""
    ckpt = load_run(out)
    assert ckpt["config"]["airl"]["iterations"] == 2
    assert ckpt["config"]["airl"]["policy_hidden"] == (16, 8)
    # the rest stays the profile's
    assert ckpt["config"]["airl"]["bc_steps"] == train.PROFILES["smoke"].airl.bc_steps
    assert len(_rows(out)) == 2


def test_help_lists_every_config_field(capsys):
    with pytest.raises(SystemExit):
        train.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for prefix, config in (
        ("airl.", train.PROFILES["paper"].airl),
        ("cbfirl.", train.PROFILES["paper"].cbfirl),
        ("barrier.", train.PROFILES["paper"].barrier),
    ):
        for name in type(config).__dataclass_fields__:
            assert f"--{prefix}{name.replace('_', '-')}" in text
    assert "--data-episodes" in text
    # the docstring is the help: the first words of one
    assert "Weight of a behaviour-cloning term" in text


ARGS = ["--env", "racecar-8"]


@pytest.mark.parametrize(
    "args,message",
    [
        (["--method", "gail", *ARGS], "valid: airl, cbfirl"),
        (["--method", "airl", "--env", "boat"], "valid: racecar-8"),
        (["--method", "airl", *ARGS, "--seed", "-1"], "invalid seed (an integer in [0, 2^32 - 1])"),
        (["--method", "airl", *ARGS, "--seed", str(2**70)], "invalid seed"),
        (["--method", "airl", *ARGS, "--threads", "0"], "--threads must be positive"),
        (["--method", "airl", *ARGS, "--profile", "huge"], "valid: paper, smoke"),
        (["--method", "airl", *ARGS, "--airl", "x"], "--airl is for a stage: --method"),
        (["--method", "cbfirl", *ARGS, "--airl", "/nonexistent"], "no such file"),
        (["--method", "airl", *ARGS, "--airl.iterations", "0"], "--airl.iterations must be"),
        (["--method", "airl", *ARGS, "--airl.gamma", "1.5"], "--airl.gamma must be in [0, 1]"),
        (["--method", "airl", *ARGS, "--airl.bc-coef", "inf"], "invalid finite float"),
        (["--method", "cbfirl", *ARGS, "--weight", "-1"], "--cbfirl.weight must be"),
        (["--method", "cbfirl", *ARGS, "--weight", "nan"], "invalid finite float value: 'nan'"),
        (["--method", "cbfirl", *ARGS, "--barrier.hidden", "0"], "--barrier.hidden must be"),
        (["--method", "airl", *ARGS, "--data-episodes", "0"], "--data-episodes must be"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, message, tmp_path, capsys, exit_code):
    argv = [*args, "--out", str(tmp_path / "o")]
    if "--profile" not in args:
        argv += ["--profile", "smoke"]
    assert exit_code(train.main, argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()  # nothing written before the check


def test_a_cache_folder_that_cannot_be_written_is_refused_before_work(
    tmp_path, monkeypatch, capsys
):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "file" / "cache"))
    args = ["--method", "airl", *ARGS, "--out", str(tmp_path / "o"), "--profile", "smoke"]
    assert train.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "the cache folder ($CBFIRL_CACHE)" in err and len(err.splitlines()) == 1


def test_out_that_is_a_file(tmp_path, capsys):
    (tmp_path / "o").write_text("")
    args = ["--method", "airl", *ARGS, "--out", str(tmp_path / "o"), "--profile", "smoke"]
    assert train.main(args) == 2
    assert "is a file" in capsys.readouterr().err


def test_corrupt_checkpoint(tmp_path, capsys):
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"\x80\x02garbage")
    args = ["--method", "cbfirl", *ARGS, "--airl", str(bad), "--out", str(tmp_path / "o")]
    assert train.main(args) == 2
    assert "unreadable" in capsys.readouterr().err


def test_metrics_also_go_to_tensorboard_when_installed(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    train.train(smoke("airl", 1, tmp_path))
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    steps = [e.step for e in events.Scalars("airl/success_rate")]
    assert steps == list(range(1, train.PROFILES["smoke"].airl.iterations + 1))


def test_a_run_that_trains_its_barrier_is_the_run_that_loads_it(tmp_path, same_checkpoint):
    airl_run = tmp_path / "airl"
    train.train(smoke("airl", 1, airl_run))
    own = tmp_path / "own"
    train.train(smoke("cbfirl", 1, own, airl_run=airl_run))
    given = tmp_path / "given"
    train.train(smoke("cbfirl", 1, given, airl_run=airl_run, barrier_path=own / "barrier.pt"))
    same_checkpoint(load_run(own), load_run(given))
    assert _rows(own) == _rows(given)


def test_runs_count_their_agent_steps_and_whole_time(tmp_path):
    out = tmp_path / "a"
    r = train.train(smoke("airl", 2, out))
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    env = train.make_env("racecar-8")
    per = max(1, train.PROFILES["smoke"].airl.steps_per_iteration // env.horizon) * env.horizon
    assert [row["agent_steps"] for row in rows] == [per * (i + 1) for i in range(len(rows))]
    assert r["agent_steps"] == rows[-1]["agent_steps"]
    walls = [row["wall_seconds"] for row in rows]
    assert walls == sorted(walls) and r["wall_seconds"] > walls[-1] > 0  # evaluation after
    assert r["cpu_seconds"] > 0 and r["train_seconds"] < r["wall_seconds"]


def test_steps_sets_the_stage_length(tmp_path, capsys):
    out = tmp_path / "o"
    args = ["--method", "airl", "--env", "racecar-8", "--profile", "smoke", "--out", str(out)]
    env = train.make_env("racecar-8")
    per = max(1, train.PROFILES["smoke"].airl.steps_per_iteration // env.horizon) * env.horizon
    assert train.main([*args, "--steps", str(2 * per + 1)]) == 0  # rounded up: 3 iterations
    assert load_run(out)["config"]["airl"]["iterations"] == 3 and len(_rows(out)) == 3
    assert train.main([*args, "--steps", "100", "--airl.iterations", "2"]) == 2
    assert "give one" in capsys.readouterr().err


AUTHORS = [
    "--cbfirl.loss", "authors", "--cbfirl.states", "32", "--cbfirl.generator", "trpo",
    "--cbfirl.trpo-steps", "2", "--cbfirl.bc-coef", "0", "--cbfirl.weight", "1000",
]  # fmt: skip


def test_the_stage_as_its_authors_ran_it(tmp_path):
    airl_run = tmp_path / "airl"
    train.train(smoke("airl", 1, airl_run))
    out = tmp_path / "c"
    args = ["--method", "cbfirl", *ARGS, "--profile", "smoke", "--airl", str(airl_run)]
    assert train.main([*args, "--out", str(out), *AUTHORS]) == 0
    config = load_run(out)["config"]["cbfirl"]
    assert (config["loss"], config["generator"], config["bc_coef"]) == ("authors", "trpo", 0.0)
    rows = _rows(out)
    assert all(r["kl"] <= 0.01 for r in rows) and "trpo_step_fraction" in rows[0]
    assert all(0 <= r["derivative_penalised_fraction"] <= 1 for r in rows)


def test_the_authors_stage_runs_on_their_generator_and_look_ahead(tmp_path):
    """Every authors' level of the stage at once: TRPO's, the look-ahead's, the batch's."""
    airl_run = tmp_path / "airl"
    train.train(smoke("airl", 1, airl_run))
    out = tmp_path / "c"
    args = ["--method", "cbfirl", *ARGS, "--profile", "smoke", "--airl", str(airl_run)]
    authors = ["--cbfirl.trpo-ratio", "previous-step", "--cbfirl.line-search", "states",
               "--cbfirl.gae-lambda", "0.98", "--cbfirl.generator-reward", "g",
               "--cbfirl.baseline", "linear", "--cbfirl.steps-per-iteration", "400",
               "--cbfirl.train-horizon", "50", "--cbfirl.lookahead-obstacles", "recorded",
               "--cbfirl.pad-last"]  # fmt: skip
    assert train.main([*args, "--out", str(out), *AUTHORS, *authors]) == 0
    config = load_run(out)["config"]["cbfirl"]
    assert (config["baseline"], config["pad_last"], config["train_horizon"]) == ("linear", True, 50)
    rows = _rows(out)
    assert [r["agent_steps"] for r in rows] == [400 * (i + 1) for i in range(len(rows))]
    assert all(0 <= r["derivative_penalised_fraction"] <= 1 for r in rows)


def test_the_authors_stage_resumes_exactly(tmp_path, monkeypatch, same_checkpoint):
    stage = replace(
        train.PROFILES["smoke"].cbfirl, iterations=4, loss="authors", states=32,
        generator="trpo", trpo_steps=2, bc_coef=0.0, weight=1000.0,
    )  # fmt: skip
    config = replace(train.PROFILES["smoke"], cbfirl=stage)
    airl_run = tmp_path / "airl"
    train.train(smoke("airl", 2, airl_run))
    full = tmp_path / "full"
    train.train(replace(smoke("cbfirl", 2, full, airl_run=airl_run), config=config), every=1)
    run = replace(smoke("cbfirl", 2, tmp_path / "run", airl_run=airl_run), config=config)
    real = _interrupt_at(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        train.train(run, every=1)
    monkeypatch.setattr(airl, "iterate", real)
    train.train(run, resume=True, every=1)
    assert _rows(run.out) == _rows(full)
    same_checkpoint(load_run(run.out), load_run(full))


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--airl.generator", "sgd", "--airl.generator: must be one of ppo, trpo, got 'sgd'"),
        ("--cbfirl.loss", "l2", "--cbfirl.loss: must be one of eq4, authors, got 'l2'"),
        ("--cbfirl.generator", "sgd", "--cbfirl.generator: must be one of ppo, trpo, none"),
        ("--airl.trpo.max-kl", "0", "--airl.trpo.max-kl must be positive"),
        ("--cbfirl.bc-coef", "-1", "--cbfirl.bc-coef must be non-negative"),
    ],
)
def test_bad_choices_of_the_authors_options(flag, value, message, tmp_path, capsys, exit_code):
    args = ["--method", "cbfirl", *ARGS, "--profile", "smoke", "--out", str(tmp_path / "o")]
    assert exit_code(train.main, [*args, flag, value]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


SMOKE_AIRL = ["--method", "airl", *ARGS, "--profile", "smoke", "--airl.iterations", "1"]


def test_a_finished_run_is_not_replaced_without_resume_or_overwrite(tmp_path, capsys):
    out = tmp_path / "o"
    assert train.main([*SMOKE_AIRL, "--out", str(out), "--quiet", "--seed", "1"]) == 0
    before = (out / "checkpoint.pt").read_bytes()
    capsys.readouterr()
    assert train.main([*SMOKE_AIRL, "--out", str(out), "--quiet", "--seed", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "holds a run (checkpoint.pt)" in err and len(err.splitlines()) == 1
    assert (out / "checkpoint.pt").read_bytes() == before and load_run(out)["seed"] == 1
    overwrite = [*SMOKE_AIRL, "--out", str(out), "--quiet", "--seed", "2", "--overwrite"]
    assert train.main(overwrite) == 0
    assert load_run(out)["seed"] == 2
    assert train.main([*overwrite, "--resume"]) == 2
    assert "contradict" in capsys.readouterr().err


def test_a_stage_cannot_write_over_the_airl_run_it_starts_from(tmp_path, capsys):
    airl_run = tmp_path / "airl"
    assert train.main([*SMOKE_AIRL, "--out", str(airl_run), "--quiet"]) == 0
    before = (airl_run / "checkpoint.pt").read_bytes()
    capsys.readouterr()
    for start in (airl_run, airl_run / "checkpoint.pt"):
        args = ["--method", "cbfirl", *ARGS, "--profile", "smoke", "--airl", str(start)]
        assert train.main([*args, "--out", str(airl_run), "--overwrite", "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert "is the AIRL run it starts from" in err and len(err.splitlines()) == 1
    assert (airl_run / "checkpoint.pt").read_bytes() == before


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (["--profile", "paper", "--airl.iterations", "1", "--airl.steps-per-iteration", "800"],
         "profile"),
        (["--profile", "smoke", "--airl.iterations", "1", "--airl.steps-per-iteration", "1600"],
         "airl.steps_per_iteration"),
    ],
)  # fmt: skip
def test_resume_refuses_a_run_of_other_settings(tmp_path, capsys, change, named):
    out = tmp_path / "o"
    assert train.main([*SMOKE_AIRL, "--out", str(out), "--quiet"]) == 0
    before = (out / "checkpoint.pt").read_bytes(), (out / "metrics.jsonl").read_text()
    capsys.readouterr()
    args = ["--method", "airl", *ARGS, *change, "--out", str(out), "--quiet", "--resume"]
    assert train.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert f"holds another run ({named} is" in err and len(err.splitlines()) == 1
    assert ((out / "checkpoint.pt").read_bytes(), (out / "metrics.jsonl").read_text()) == before


def test_resume_with_the_same_settings_goes_on(tmp_path):
    out = tmp_path / "o"
    assert train.main([*SMOKE_AIRL, "--out", str(out), "--quiet"]) == 0
    assert train.main([*SMOKE_AIRL, "--out", str(out), "--quiet", "--resume"]) == 0
    assert len(_rows(out)) == 1


@pytest.mark.parametrize(
    ("method", "flag", "value", "message"),
    [
        ("airl", "--filter.alpha", "2", "--filter.alpha is not read by --method airl"),
        ("airl", "--cbfirl.weight", "3", "--cbfirl.weight is not read by --method airl"),
        ("airl", "--barrier.steps", "3", "--barrier.steps is not read by --method airl"),
        ("cbfirl", "--filter.alpha", "2", "--filter.alpha is not read by --method cbfirl"),
        ("qp-loop", "--cbfirl.weight", "3", "--cbfirl.weight sets the derivative loss"),
        ("cbfirl", "--airl.iterations", "3", "--airl.iterations is the AIRL run's own"),
    ],
)
def test_flags_of_another_method_are_refused(tmp_path, capsys, method, flag, value, message):
    airl_run = tmp_path / "airl"
    if method != "airl":
        assert train.main([*SMOKE_AIRL, "--out", str(airl_run), "--quiet"]) == 0
        capsys.readouterr()
    args = ["--method", method, *ARGS, "--profile", "smoke", "--out", str(tmp_path / "o")]
    if method != "airl":
        args += ["--airl", str(airl_run)]
    assert train.main([*args, flag, value]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_the_flags_qp_loop_refuses_are_fields_of_the_stages_config():
    import dataclasses

    names = {f.name for f in dataclasses.fields(train.TrainProfile().cbfirl)}
    assert set(train.DERIVATIVE_LOSS_FIELDS) <= names  # a misspelt one would refuse nothing
    assert set(train.AIRL_RUN_FIELDS) <= {f.name for f in dataclasses.fields(train.AIRLConfig)}


def test_the_stages_own_batch_steps_episodes_of_its_length(tmp_path):
    """The authors' batch: steps_per_iteration in whole episodes of train_horizon steps."""
    env = train.training_env("racecar-8", airl.AIRLConfig(steps_per_iteration=200,
                                                          train_horizon=50))  # fmt: skip
    assert (env.num_envs, env.horizon) == (4, 50)
    airl_run = tmp_path / "airl"
    train.train(smoke("airl", 1, airl_run))
    stage = replace(train.PROFILES["smoke"].cbfirl, iterations=2, steps_per_iteration=300,
                    train_horizon=30)  # fmt: skip
    out = tmp_path / "c"
    config = replace(train.PROFILES["smoke"], cbfirl=stage)
    r = train.train(replace(smoke("cbfirl", 1, out, airl_run=airl_run), config=config))
    assert [row["agent_steps"] for row in _rows(out)] == [300, 600] and r["agent_steps"] == 600
    assert train.with_steps(config, "cbfirl", "racecar-8", 900).cbfirl.iterations == 3
    with pytest.raises(ConfigError, match="train_horizon"):
        airl.AIRLConfig(train_horizon=0)
