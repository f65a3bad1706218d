"""Every command of the README's and docs' code blocks is one its module accepts as written."""

import importlib
import re
import shlex
from pathlib import Path

import pytest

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
