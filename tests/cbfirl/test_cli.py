import os
from dataclasses import dataclass, field
from typing import Literal

import pytest

from cbfirl import cli
from solvers import config


@dataclass(frozen=True)
class Inner:
    """An inner config."""

    rate: float = 0.5
    """A rate in [0, 1]."""

    def __post_init__(self):
        config.require(self, fraction=("rate",))


@dataclass(frozen=True)
class Outer:
    """A config with every kind of field."""

    steps: int = 3
    """Gradient steps."""
    widths: tuple[int, ...] = (4, 4)
    """Hidden widths
    over two lines."""
    limit: int | None = None
    """A bound, or none."""
    fast: bool = False
    """Go fast."""
    name: str = "x"
    """A name."""
    mode: Literal["fast", "exact"] | None = None
    """A mode, or none."""
    inner: Inner = field(default_factory=Inner)
    """The inner one."""

    def __post_init__(self):
        config.require(self, positive=("steps", "widths"))


def parser():
    p = cli.Parser(prog="tool")
    cli.add_config_arguments(p, Outer, aliases={"steps": ["--iterations"]})
    return p


def test_field_docs_are_the_help():
    assert cli.field_docs(Outer)["widths"] == "Hidden widths over two lines."
    text = parser().format_help()
    for flag in ("--steps", "--iterations", "--widths", "--limit", "--fast", "--no-fast"):
        assert flag in text
    assert "--inner.rate" in text and "A rate in [0, 1]. (default: 0.5)" in " ".join(text.split())


def test_a_literal_field_takes_its_values_alone(capsys):
    args = parser().parse_args(["--mode", "exact"])
    assert cli.config_from_args(args, Outer, Outer()).mode == "exact"
    args = parser().parse_args(["--mode", "none"])
    assert cli.config_from_args(args, Outer, Outer()).mode is None
    with pytest.raises(SystemExit):
        parser().parse_args(["--mode", "slow"])
    assert "--mode: must be one of fast, exact, none, got 'slow'" in capsys.readouterr().err
    assert "--mode {fast,exact,none}" in parser().format_help()
    with pytest.raises(config.ConfigError, match="mode must be one of fast, exact, got 'slow'"):
        Outer(mode="slow")


def test_only_given_flags_change_the_config():
    base = Outer(steps=7)
    args = parser().parse_args(["--widths", "8", "2", "--fast", "--limit", "none"])
    config = cli.config_from_args(args, Outer, base)
    assert config == Outer(steps=7, widths=(8, 2), fast=True, limit=None)
    args = parser().parse_args(["--iterations", "9", "--limit", "5", "--inner.rate", "1"])
    assert cli.config_from_args(args, Outer, base) == Outer(steps=9, limit=5, inner=Inner(1.0))


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--steps", "0"], "--steps must be positive, got 0"),
        (["--widths", "4", "-1"], "--widths must be positive"),
        (["--inner.rate", "2"], "--inner.rate must be in [0, 1]"),
    ],
)
def test_a_bad_value_names_its_flag(argv, message):
    args = parser().parse_args(argv)
    with pytest.raises(config.UsageError, match=message.replace("[", r"\[").replace("]", r"\]")):
        cli.config_from_args(args, Outer, Outer())


@pytest.mark.parametrize("argv", [["--steps", "two"], ["--inner.rate", "nan"], ["--bogus"]])
def test_a_bad_command_line_is_one_line_and_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as e:
        parser().parse_args(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.splitlines()) == 1


def test_guarded_turns_usage_errors_into_exit_2(capsys):
    def body():
        raise config.UsageError("no good")

    assert cli.guarded(body) == 2
    assert capsys.readouterr().err == "error: no good\n"


def test_a_config_error_raised_in_a_command_body_names_its_flag(capsys):
    def body():
        Inner(rate=2.0)

    assert cli.guarded(body) == 2
    assert capsys.readouterr().err == "error: --rate must be in [0, 1], got 2.0\n"


def test_seed_arguments_take_32_bit_seeds():
    assert cli.seed_arg("0") == 0 and cli.seed_arg(str(2**32 - 1)) == 2**32 - 1
    for bad in ("-1", str(2**32), str(2**70)):
        with pytest.raises(ValueError):
            cli.seed_arg(bad)


def test_writable_folder_is_probed_before_work(tmp_path):
    assert cli.writable_folder(tmp_path / "a" / "b", "--out").is_dir()
    (tmp_path / "f").write_text("")
    with pytest.raises(config.UsageError, match="--out .* is a file, or inside one"):
        cli.writable_folder(tmp_path / "f", "--out")
    with pytest.raises(config.UsageError, match="is a file, or inside one"):
        cli.writable_folder(tmp_path / "f" / "sub", "--out")
    if os.geteuid() != 0:  # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        with pytest.raises(config.UsageError, match="is not writable"):
            cli.writable_folder(ro / "x", "--out")


def test_progress_is_whole_lines_in_a_log_and_silent_when_quiet(monkeypatch, capsys):
    monkeypatch.setattr(cli, "LINE_INTERVAL", 0.0)
    bar = cli.progress_bar(total=3, desc="airl racecar-8 s1", leave=False)
    for _ in range(3):
        bar.set_postfix(reward="0.5", refresh=False)
        bar.update()
    bar.close()
    lines = capsys.readouterr().err.split("\n")
    assert lines[-1] == "" and "\r" not in "".join(lines)  # whole lines, each ended
    assert lines[0].startswith("airl racecar-8 s1:   0% 0/3")
    assert lines[-2].startswith("airl racecar-8 s1: 100% 3/3") and "reward=0.5" in lines[-2]
    assert len(lines) - 1 == len(set(lines[:-1]))  # no line twice (close repeats none)
    for _ in cli.progress_bar(range(3), desc="barrier", enabled=False):
        pass
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("part", ["data", "ablation", "casadi"])
def test_a_cache_folder_that_is_a_file_is_refused_before_work_and_the_root_tagged(
    part, tmp_path, monkeypatch
):
    from cbfirl.io import is_toolkit_cache

    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    (tmp_path / part).write_text("a file where the cache keeps a folder")
    with pytest.raises(config.UsageError, match=f"the cache's {tmp_path / part} is a file"):
        cli.writable_cache()
    (tmp_path / part).unlink()
    assert cli.writable_cache() == tmp_path and is_toolkit_cache(tmp_path)
