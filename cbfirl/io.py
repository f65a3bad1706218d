"""Files of the toolkit: atomic writes, the cache folder, content keys, checkpoints, versions.

Every file a run or a study leaves behind is written atomically (a temporary file beside
it, renamed into place), so an interrupted write never leaves a file that looks complete.
Cached artefacts are named by :func:`digest` of the config they were made from. A
checkpoint is a dict saved with ``torch.save`` whose ``kind`` says what it holds
(``"policy"`` for a training run, ``"barrier"``) and whose ``versions`` say what made it;
:func:`load_checkpoint` checks the kind, so every loader reports a wrong file the same way.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import torch

PACKAGES = ("torch", "numpy", "casadi")
"""The packages every result records the version of (others are added where they matter)."""


class CheckpointError(ValueError):
    """A file that is missing, unreadable or not the checkpoint asked for."""


def default_cache_dir() -> Path:
    """``$CBFIRL_CACHE`` or ``.cache/cbfirl`` under the working directory."""
    return Path(os.environ.get("CBFIRL_CACHE", ".cache/cbfirl"))


def digest(content: bytes | object, length: int = 16) -> str:
    """Hex SHA-256 prefix of bytes, or of a JSON-able object written with sorted keys."""
    if not isinstance(content, bytes):
        content = json.dumps(content, sort_keys=True).encode()
    return hashlib.sha256(content).hexdigest()[:length]


def write_atomic(path: Path, write: Callable[[BinaryIO], object]) -> None:
    """Call ``write`` on a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_atomic(obj: object, path: Path) -> None:
    """``torch.save`` ``obj`` to ``path`` atomically."""
    write_atomic(path, lambda f: torch.save(obj, f))


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see the old file or the whole new one."""
    write_atomic(path, lambda f: f.write(text.encode()))


def versions(*extra: str) -> dict[str, str]:
    """Versions of :data:`PACKAGES`, of the ``extra`` packages, and of Python."""
    found = {}
    for name in (*PACKAGES, *extra):
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = "not installed"
    return {**found, "python": sys.version.split()[0]}


def save_checkpoint(path: Path, kind: str, payload: dict) -> None:
    """Write a checkpoint of ``kind`` holding ``payload`` (and the versions) atomically."""
    save_atomic({"kind": kind, "versions": versions(), **payload}, path)


def load_checkpoint(path: Path, kind: str) -> dict:
    """The checkpoint of ``kind`` at ``path``; :class:`CheckpointError` for any other file."""
    path = Path(path)
    cannot = f"cannot load {kind} checkpoint {path}"
    if not path.is_file():
        raise CheckpointError(f"{cannot}: no such file")
    try:
        ckpt = torch.load(path, weights_only=True)
    except Exception as e:  # truncated or foreign files: torch raises many kinds
        raise CheckpointError(f"{cannot}: unreadable ({type(e).__name__})") from e
    if not isinstance(ckpt, dict) or ckpt.get("kind") != kind:
        found = ckpt.get("kind") if isinstance(ckpt, dict) else None
        held = f" but a {found} one" if found else ""
        raise CheckpointError(f"{cannot}: not a {kind} checkpoint{held}")
    return ckpt
