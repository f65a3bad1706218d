"""A dask.distributed cluster as a study's workers, checked before any node is sent to it.

:func:`connect` asks the address for its identity before it builds a client (a port that
is not a scheduler's, such as the dashboard's 8787 that dask prints, fails in seconds
instead of hanging), then waits a bounded time for a first worker. :func:`check_workers`
runs a probe on every worker: it imports the toolkit there, reads a token the client
wrote into the cache (a worker that does not share the client's cache folder cannot) and
writes beside it, and returns the worker's host, commit and package versions, each
failure one line naming the worker. :class:`ClusterWatch` ends a study whose cluster has
had no worker for that bounded time.

Start a cluster from the repository root (or with the package installed) with the same
absolute ``CBFIRL_CACHE`` on every machine::

    dask scheduler                                   # tcp://HOST:8786
    CBFIRL_CACHE=/shared/cache dask worker tcp://HOST:8786 --nthreads 1 --nworkers 4
    CBFIRL_CACHE=/shared/cache python -m studies.ablation --scheduler tcp://HOST:8786
"""

from __future__ import annotations

import asyncio
import functools
import secrets
import socket
import subprocess
import time
from pathlib import Path

from cbfirl.cli import progress_bar
from cbfirl.io import versions, write_text_atomic
from solvers.config import UsageError
from studies.profiles import ROOT

CONNECT_SECONDS = 5.0
"""How long the scheduler's address has to answer its identity."""
WORKERS_WAIT = 60.0
"""How long a study waits for a first worker, and for one to come back when all are lost:
a worker started by hand or by a batch system joins within it."""

_PROBE = '''
def probe(token, text):
    """Run on a worker: import the toolkit, read the client's token, write beside it."""
    import os
    import socket

    where = {"host": socket.gethostname(), "pid": os.getpid(), "cwd": os.getcwd()}
    try:
        from studies.cluster import worker_record
    except BaseException as e:  # noqa: BLE001 - what the worker says is the message
        return {**where, "error": f"cannot import the toolkit ({type(e).__name__}: {e})"}
    try:
        with open(token) as f:
            seen = f.read()
    except OSError:
        seen = None
    folder = os.path.dirname(token)
    if seen != text:
        return {**where, "error": f"does not see the client's cache folder {folder}"}
    mine = f"{token}.{where['host']}.{where['pid']}"
    try:
        with open(mine, "w") as f:
            f.write(text)
        os.remove(mine)
    except OSError as e:
        return {**where, "error": f"cannot write the cache folder {folder} ({e.strerror})"}
    return {**where, **worker_record(), "error": None}
'''


def git_state() -> dict:
    """The commit of the code this process runs, and whether its tracked files differ."""

    def git(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", *args], capture_output=True, text=True, check=True, cwd=ROOT
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return "unknown"

    return {
        "git_commit": git("rev-parse", "HEAD"),
        "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
    }


RECORDED_PACKAGES = ("pandas", "qpsolvers", "osqp", "cvxpy")
"""The packages a study records the versions of, beside :data:`cbfirl.io.PACKAGES`."""


@functools.cache  # once per process: its code and packages do not change under it
def worker_record() -> dict:
    """What computed a node: its host, the code's commit and the versions of its packages."""
    return {"host": socket.gethostname(), **git_state(), "versions": versions(*RECORDED_PACKAGES)}


def _probe_function():
    """The probe, defined outside any module, so that cloudpickle sends it by value.

    A worker that cannot import the toolkit still runs it, and says so.
    """
    namespace = {"__name__": "cbfirl_worker_probe"}
    exec(_PROBE, namespace)  # noqa: S102 - our own source, above
    return namespace["probe"]


async def _identity(address: str, seconds: float) -> dict:
    from distributed.comm import connect as dask_connect

    comm = await dask_connect(address, timeout=seconds)
    try:
        await comm.write({"op": "identity", "reply": True})
        return await comm.read()
    finally:
        comm.abort()


def connect(address: str, *, wait: float = WORKERS_WAIT, progress: bool = True):
    """A dask.distributed client on the scheduler at ``address``, with a worker or more.

    UsageError, in seconds, where nothing answers, where what answers is no scheduler,
    and where no worker joins within ``wait`` seconds.
    """
    if not address.strip():
        raise UsageError(
            "--scheduler is empty (an unset shell variable?): give the scheduler's address, "
            "or leave the flag out to run on local processes"
        )
    try:
        from distributed import Client
    except ImportError as e:  # pragma: no cover - distributed is a dependency
        raise UsageError("--scheduler needs dask.distributed (pip install distributed)") from e
    try:
        identity = asyncio.run(
            asyncio.wait_for(_identity(address, CONNECT_SECONDS), CONNECT_SECONDS + 1)
        )
    except (OSError, TimeoutError, ValueError, TypeError) as e:
        why = str(e) or f"no dask answer within {CONNECT_SECONDS + 1:g} s"
        raise UsageError(
            f"cannot reach dask scheduler {address!r}: {why} (the scheduler's port is 8786 "
            "unless it was given another; 8787 is its dashboard's)"
        ) from None
    if not isinstance(identity, dict) or identity.get("type") != "Scheduler":
        kind = identity.get("type") if isinstance(identity, dict) else type(identity).__name__
        raise UsageError(f"{address!r} answers as a dask {kind}, not a scheduler")
    client = Client(address, timeout=f"{CONNECT_SECONDS:g}s")
    try:
        _wait_for_workers(client, address, wait, progress)
    except BaseException:
        client.close()
        raise
    return client


def worker_count(client) -> int:
    """The workers the scheduler knows now."""
    return len(client.scheduler_info(n_workers=-1)["workers"])


def _wait_for_workers(client, address: str, wait: float, progress: bool) -> None:
    if worker_count(client) > 0:
        return
    bar = progress_bar(
        total=round(wait), enabled=progress, desc=f"waiting for a dask worker at {address}",
        bar_format="{desc}: {n}/{total} s",
    )  # fmt: skip
    start = time.monotonic()
    try:
        while worker_count(client) == 0:
            if (waited := time.monotonic() - start) >= wait:
                raise UsageError(
                    f"no dask worker joined {address} within {wait:g} s: start workers "
                    "(README, 'A dask cluster'), or give --workers-wait more seconds"
                )
            bar.update(min(round(waited), bar.total) - bar.n)
            time.sleep(0.5)
    finally:
        bar.close()


def check_workers(client, cache: Path) -> list[dict]:
    """Every worker's record (host, pid, commit, versions), probed before any node is sent.

    A UsageError naming the first worker that cannot import the toolkit or does not share
    the cache folder ``cache`` (absolute) with the client.
    """
    token = Path(cache) / f".probe-{secrets.token_hex(8)}"
    text = secrets.token_hex(16)
    write_text_atomic(token, text)
    try:
        replies = client.run(_probe_function(), str(token), text, on_error="return")
    finally:
        token.unlink(missing_ok=True)
    records = []
    for address, reply in sorted(replies.items()):
        if isinstance(reply, BaseException):
            raise UsageError(f"dask worker {address} failed the probe: {reply}")
        if reply["error"] is not None:
            raise UsageError(
                f"dask worker {address} (host {reply['host']}, in {reply['cwd']}) "
                f"{reply['error']}: start workers with the package installed and the same "
                "absolute CBFIRL_CACHE as this client's (README, 'A dask cluster')"
            )
        records.append({k: v for k, v in reply.items() if k not in ("error", "cwd")})
    return records


class ClusterWatch:
    """Called while a study waits on its cluster, to end it once it has no workers.

    A UsageError once the cluster has had no worker for ``wait`` seconds (every one
    killed, say), instead of waiting forever.
    """

    def __init__(self, client, address: str, wait: float = WORKERS_WAIT) -> None:
        self.client, self.address, self.wait = client, address, wait
        self.empty_since: float | None = None

    def __call__(self, unfinished: int) -> None:
        """Check the cluster; ``unfinished`` runs are named in the error."""
        if worker_count(self.client) > 0:
            self.empty_since = None
            return
        now = time.monotonic()
        self.empty_since = self.empty_since or now
        if now - self.empty_since >= self.wait:
            raise UsageError(
                f"the dask cluster at {self.address} has had no worker for {self.wait:g} s, "
                f"with {unfinished} runs unfinished: start workers, then rerun to resume"
            )
