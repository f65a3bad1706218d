"""Files of the toolkit: atomic writes, the cache folder, content keys, checkpoints, versions.

Every file a run or a study leaves behind is written atomically (a temporary file beside
it, renamed into place), so an interrupted write never leaves a file that looks complete.
Cached artefacts are named by :func:`digest` of the config they were made from, and
*sealed*: a ``NAME.sha256`` file beside each holds the digest of its content, which
:func:`check_seal` verifies on load, so a flipped byte or a truncation is found instead of
loaded. A checkpoint is a dict saved with ``torch.save`` whose ``kind`` says what it holds
(``"policy"`` for a training run, ``"barrier"``) and whose ``versions`` say what made it;
:func:`load_checkpoint` checks the kind and the seal, so every loader reports a wrong file
the same way. :func:`locked` serialises the processes that build one cached artefact.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import glob
import hashlib
import importlib.metadata
import io
import json
import os
import platform
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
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


CACHE_TAG = "CACHEDIR.TAG"
"""The file at the root of every cache the toolkit writes (the Cache Directory Tagging
convention, which backup tools skip): ``studies.cache prune`` removes nothing elsewhere."""
CACHE_TAG_TEXT = (
    "Signature: 8a477f597d28d172789f06886806bc55\n"
    "# This file is a cache directory tag created by the cbfirl toolkit.\n"
    "# For information about cache directory tags, see https://bford.info/cachedir/\n"
)


def mark_cache(root: Path) -> None:
    """Write :data:`CACHE_TAG` at ``root`` (created if missing) unless it is there."""
    tag = Path(root) / CACHE_TAG
    if not tag.exists():
        write_text_atomic(tag, CACHE_TAG_TEXT)


def is_toolkit_cache(root: Path) -> bool:
    """Whether ``root`` holds the :data:`CACHE_TAG` the toolkit writes there."""
    try:
        return (Path(root) / CACHE_TAG).read_text().startswith(CACHE_TAG_TEXT.splitlines()[0])
    except (OSError, UnicodeDecodeError):
        return False


def digest(content: bytes | object, length: int = 16) -> str:
    """Hex SHA-256 prefix of bytes, or of a JSON-able object written with sorted keys."""
    if not isinstance(content, bytes):
        content = json.dumps(content, sort_keys=True).encode()
    return hashlib.sha256(content).hexdigest()[:length]


def notice(message: str) -> None:
    """One line to stderr about something the toolkit mended on its own (a stale cache)."""
    print(message, file=sys.stderr)


def _umask() -> int:
    """The process's umask (reading it means setting it: set straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: Path, write: Callable[[BinaryIO], object], *, seal: bool = False) -> None:
    """Call ``write`` on a temporary file beside ``path``, then rename it into place.

    With ``seal``, the content's digest is written beside it (:func:`check_seal`).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_dead_temporaries(path)
    prefix = f".{path.name}~{os.getpid()}@{socket.gethostname()}~"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=".tmp")
    try:
        # mkstemp makes the file 0600 whatever the umask: give it the mode open() would
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    if seal:
        # written after the file: a kill in between leaves it unsealed, which reads as corrupt
        write_text_atomic(seal_path(path), file_digest(path) + "\n")


def _remove_dead_temporaries(path: Path) -> None:
    """Remove the temporary files of ``path`` that killed processes of this host left.

    Each is named ``.NAME~PID@HOST~*.tmp``: one of a process still running (another
    writer of the same file) is left alone.
    """
    host = socket.gethostname()
    for tmp in path.parent.glob(f".{glob.escape(path.name)}~*.tmp"):
        pid, _, rest = tmp.name[len(path.name) + 2 :].partition("@")
        if not pid.isdigit() or not rest.startswith(f"{host}~"):
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass


def file_digest(path: Path) -> str:
    """Hex SHA-256 of a file's content."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()


def seal_path(path: Path) -> Path:
    """Where the digest of a sealed file lives: ``NAME.sha256`` beside it."""
    path = Path(path)
    return path.with_name(path.name + ".sha256")


def seal_problem(path: Path) -> str | None:
    """What is wrong with a sealed file (missing, unsealed, content changed), or None."""
    path, seal = Path(path), seal_path(path)
    if not path.is_file():
        return "no such file"
    if not seal.is_file():
        return f"no digest beside it ({seal.name}), so unverifiable"
    if seal.read_text().strip() != file_digest(path):
        return "content does not match its digest (corrupted or truncated)"
    return None


def check_seal(path: Path) -> str:
    """The digest of a sealed file, after checking its content against it.

    Raises :class:`CheckpointError` naming the :func:`seal_problem`.
    """
    if (problem := seal_problem(path)) is not None:
        raise CheckpointError(f"{path}: {problem}")
    return seal_path(path).read_text().strip()


@contextlib.contextmanager
def locked(path: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (created if missing) for the ``with`` block.

    Processes building the same artefact wait here instead of building it twice; the
    operating system drops the lock of a killed process, so none is ever left stale.
    (``flock`` locks are local to a machine: dask workers on several machines sharing
    one cache over NFS are not serialised by it.)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


OWNER_BEAT = 30.0
"""Seconds between an owner file's heartbeats (:func:`owned`)."""
OWNER_STALE = 300.0
"""An owner file of another host untouched this long is its dead process's, and taken over."""


@contextlib.contextmanager
def owned(path: Path) -> Iterator[None]:
    """Own ``path`` across machines for the ``with`` block: a file naming host and process.

    :func:`locked` serialises the processes of one machine; on a cache shared by several
    (dask workers over NFS) a process creates ``path`` exclusively, holding its host and
    pid, and touches it every :data:`OWNER_BEAT` seconds while it works. Another waits
    while the file is there, and takes it over only when its owner is surely gone: a dead
    process on this host (it is taken inside :func:`locked` of the same folder, which a
    live one of this host would hold), or, from another host, no heartbeat for
    :data:`OWNER_STALE` seconds.
    """
    path = Path(path)
    me = {"host": socket.gethostname(), "pid": os.getpid()}
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if _owner_gone(path, me["host"]):
                path.unlink(missing_ok=True)
            else:
                time.sleep(1.0)
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    done = threading.Event()

    def beat() -> None:
        while not done.wait(OWNER_BEAT):
            with contextlib.suppress(OSError):
                os.utime(path)

    heart = threading.Thread(target=beat, daemon=True)
    heart.start()
    try:
        yield
    finally:
        done.set()
        heart.join()
        path.unlink(missing_ok=True)


def _owner_gone(path: Path, host: str) -> bool:
    try:
        owner, age = json.loads(path.read_text()), time.time() - path.stat().st_mtime
    except FileNotFoundError:
        return False  # released meanwhile: the next try creates it
    except (OSError, ValueError):  # being written, or left half-written by a killed process
        with contextlib.suppress(OSError):
            return time.time() - path.stat().st_mtime > OWNER_STALE
        return False
    # this host's owner would hold the local lock we hold: it is a killed process's file
    return owner.get("host") == host or age > OWNER_STALE


def save_atomic(obj: object, path: Path, *, seal: bool = False) -> None:
    """``torch.save`` ``obj`` to ``path`` atomically (``seal``: with its digest beside it)."""
    write_atomic(path, lambda f: torch.save(obj, f), seal=seal)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see the old file or the whole new one."""
    write_atomic(path, lambda f: f.write(text.encode()))


def write_csv_atomic(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` (dicts with the same keys, in order) as a CSV file, atomically."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(path, text.getvalue())


def versions(*extra: str) -> dict[str, str]:
    """Versions of :data:`PACKAGES`, of the ``extra`` packages, and of Python."""
    found = {}
    for name in (*PACKAGES, *extra):
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = "not installed"
    return {**found, "python": sys.version.split()[0]}


def machine() -> dict:
    """The machine a result was computed on: platform, CPU model, torch's kernels, cores.

    Training amplifies the last bits of floating-point kernels, and torch picks its kernels
    (and MKL its code path) by CPU, so a run is bit-identical on the same CPU model and
    package versions, not across CPUs; the CPU model says which machines can reproduce it.
    """
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {
        "platform": platform.platform(),
        "processor": model,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "cpus": os.cpu_count(),
    }


def save_checkpoint(path: Path, kind: str, payload: dict) -> None:
    """Write a sealed checkpoint of ``kind`` holding ``payload`` (and the versions) atomically."""
    save_atomic({"kind": kind, "versions": versions(), **payload}, path, seal=True)


def load_checkpoint(path: Path, kind: str) -> dict:
    """The checkpoint of ``kind`` at ``path``; :class:`CheckpointError` for any other file.

    A sealed checkpoint is checked against its digest; one without (copied from elsewhere,
    or written before seals existed) is loaded as it is.
    """
    path = Path(path)
    cannot = f"cannot load {kind} checkpoint {path}"
    if not path.is_file():
        raise CheckpointError(f"{cannot}: no such file")
    if seal_path(path).is_file() and (problem := seal_problem(path)) is not None:
        raise CheckpointError(f"{cannot}: {problem}")
    try:
        ckpt = torch.load(path, weights_only=True)
    except Exception as e:  # truncated or foreign files: torch raises many kinds
        raise CheckpointError(f"{cannot}: unreadable ({type(e).__name__})") from e
    if not isinstance(ckpt, dict) or ckpt.get("kind") != kind:
        found = ckpt.get("kind") if isinstance(ckpt, dict) else None
        held = f" but a {found} one" if found else ""
        raise CheckpointError(f"{cannot}: not a {kind} checkpoint{held}")
    return ckpt
