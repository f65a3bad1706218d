"""Every command of the README's and docs' code blocks is one its module accepts as written."""

import dataclasses
import importlib
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cbfirl.envs import EnvSetting

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
"""What a user reads: every command in them must run as written."""


def _commands() -> list[str]:
    """The ``python -m`` lines of the documents' code blocks, continuation lines joined."""
    text = "\n".join(path.read_text() for path in DOCUMENTS)
    blocks = re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S)
    text = "\n".join(blocks).replace("\\\n", " ")
    lines = text.splitlines()
    return [line.split("#")[0].strip() for line in lines if line.startswith("python -m")]


PLACEHOLDER = re.compile(r"\b(ENV|HOST|PATH)\b|\{")
"""A word the reader replaces (an env name, a host): such a line is a pattern, not a command."""


def test_the_readme_has_commands():
    assert len(_commands()) >= 15


@pytest.mark.parametrize("command", [c for c in _commands() if not PLACEHOLDER.search(c)])
def test_readme_command_parses(command, monkeypatch):
    words = shlex.split(command)
    module = importlib.import_module(words[2])
    seen = []
    monkeypatch.setattr(module, "_run", lambda args: seen.append(args) or 0)
    assert module.main(words[3:]) == 0, command
    assert seen, command  # it reached the command's body: every flag was taken


def _guide() -> list[str]:
    """The lines of the README's first-five-minutes block, as a reader types them."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## The first five minutes", 1)[1].split("\n## ", 1)[0]
    (block,) = re.findall(r"```\n(.*?)```", section, flags=re.S)
    return [line for line in block.splitlines() if line.strip()]


def test_the_guide_activates_the_environment_and_runs_commands_of_the_toolkit():
    lines = _guide()
    assert lines[0] == "source .venv/bin/activate"
    assert [line.split()[2] for line in lines[1:]] == [
        "studies.ablation", "cbfirl.barrier", "cbfirl.evaluate", "cbfirl.inspect",
    ]  # fmt: skip


@pytest.mark.slow
def test_the_first_five_minutes_work_as_written(tmp_path):
    """The guide's block run line by line in bash, in a copy of this working tree.

    The copy holds what git tracks or would track (a fresh clone, with this tree's edits),
    its ``.venv`` the environment running the tests; the cache is the copy's own.
    """
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, text=True, check=True).stdout.split()  # fmt: skip
    clone = tmp_path / "clone"
    for name in files:
        if (ROOT / name).is_file():
            (clone / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, clone / name)
    (clone / ".venv").symlink_to(Path(sys.prefix))
    env = {k: v for k, v in os.environ.items() if k not in ("CBFIRL_CACHE", "VIRTUAL_ENV")}
    env["PATH"] = "/usr/bin:/bin"  # nothing but the activated environment provides python
    script = "set -e\n" + "\n".join(_guide()) + "\n"
    out = subprocess.run(["bash", "-c", script], cwd=clone, env=env, capture_output=True,
                         text=True, timeout=900)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert (clone / "runs" / "ablation-smoke" / "results" / "ablation.md").is_file()
    assert (clone / "runs" / "racecar-8-barrier.pt").is_file()
    assert "collisions per episode" in out.stdout and "filter: infeasible" in out.stdout
    assert "counterexample search" in out.stdout


def test_the_environments_page_lists_every_setting_field_with_its_default():
    text = (ROOT / "docs" / "environments.md").read_text()
    table = text.split("## Every field of a setting", 1)[1].split("\n## ", 1)[0]
    cells = [line.split("|")[1:3] for line in table.splitlines() if line.startswith("| `")]
    rows = [(name.strip().strip("`"), default) for name, default in cells]
    assert [name for name, _ in rows] == [f.name for f in dataclasses.fields(EnvSetting)]
    for f, (_, default) in zip(dataclasses.fields(EnvSetting), rows, strict=True):
        written = default.strip().strip("`")
        if f.default is dataclasses.MISSING:
            assert written == "", f.name
        elif isinstance(f.default, str):
            assert written == f.default, f.name
        else:
            assert float(written) == f.default, f.name
