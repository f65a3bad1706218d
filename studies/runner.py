"""How a study's nodes run: cached, resumable, on local processes or a dask cluster.

A node is done when its ``result.json`` exists and still holds: its artefact (dataset,
barrier, checkpoint) passes its seal (:func:`cbfirl.io.check_seal`) and the content
digests of its inputs are the ones it was built on, so a regenerated dataset or barrier
invalidates every run built on it, while an interrupted study resumes where it stopped
and a finished one only re-renders. :func:`run_grid` runs what is missing, on local
processes (one torch thread each) or a dask.distributed cluster; a lock per node folder
makes two studies on one cache build each node once.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import multiprocessing
import os
import shutil
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

from cbfirl.cli import guarded, load_plugins, progress_bar
from cbfirl.io import (
    CheckpointError,
    check_seal,
    default_cache_dir,
    locked,
    mark_cache,
    notice,
    owned,
    seal_problem,
    write_text_atomic,
)
from solvers.config import UsageError
from studies.cluster import WORKERS_WAIT, ClusterWatch, check_workers, worker_record
from studies.nodes import Node

WATCH_SECONDS = 5.0
"""How often a study waiting on its workers checks they are still there."""
OWNER = "owner.json"
"""The file of a node folder naming the host and process writing it (:func:`owned`)."""
REUSED = "_reused"
"""Marks a result :func:`execute` found finished by another process (never written)."""


def study_cache() -> Path:
    """Where the nodes of every study are cached: ``$CBFIRL_CACHE/ablation``."""
    return default_cache_dir() / "ablation"


def inputs_of(node: Node, results: dict[Node, dict]) -> dict[str, str]:
    """The content digests of the node's inputs, by kind, from its deps' results."""
    return {d.kind: results[d]["digest"] for d in node.deps}


def execute_shared(node: Node, cache: Path, inputs: dict[str, str]) -> dict:
    """:func:`execute` on a dask worker, in the client's cache (``cache`` is absolute).

    The worker's own ``CBFIRL_CACHE`` may name another folder, or a relative one that its
    working directory resolves elsewhere: the nodes' datasets go beside ``cache``, as on
    the client.
    """
    os.environ["CBFIRL_CACHE"] = str(cache.parent)
    return execute(node, cache, inputs)


def execute(node: Node, cache: Path, inputs: dict[str, str]) -> dict:
    """Run one node in this process (one torch thread) and write its ``result.json``.

    ``inputs`` are the digests of its deps' artefacts (:func:`inputs_of`). Under the
    node's lock: a result another process finished meanwhile is returned as it is; a
    folder left by other inputs, or holding a stale result or a corrupted file, is
    emptied first, so only a clean interrupted run is resumed. The plugins are imported
    first (a dask worker has no other occasion to).
    """
    load_plugins()
    folder = node.folder(cache)
    folder.mkdir(parents=True, exist_ok=True)
    mark_cache(cache.parent)  # a worker's cache may be one no command of ours has tagged
    with locked(folder / ".lock"), owned(folder / OWNER):
        if (result := load_result(node, cache, inputs, quiet=True)) is not None:
            return {**result, REUSED: True}  # another study finished it while we waited
        _clear_unless_resumable(folder, inputs)
        write_text_atomic(folder / "inputs.json", json.dumps(inputs, indent=1) + "\n")
        record = {"kind": node.kind, "env": node.env, "seed": node.seed, "config": node.config}
        write_text_atomic(folder / "node.json", json.dumps(record, indent=1) + "\n")
        result = node.compute(cache)
        result["inputs"] = inputs
        result["worker"] = dict(worker_record())
        artefact = node.artefact(cache)
        result["digest"] = check_seal(artefact) if artefact is not None else None
        write_text_atomic(folder / "result.json", json.dumps(result, indent=1) + "\n")
    return result


def _clear_unless_resumable(folder: Path, inputs: dict[str, str]) -> None:
    """Empty ``folder`` unless it is an interrupted run on these inputs with sound files."""
    files = [p for p in folder.iterdir() if p.name not in (".lock", OWNER)]
    try:
        same_inputs = json.loads((folder / "inputs.json").read_text()) == inputs
    except (OSError, ValueError):
        same_inputs = False
    sound = all(seal_problem(p) is None for p in files if p.suffix == ".pt")
    finished = (folder / "result.json").exists()
    if files and not (same_inputs and sound and not finished):
        if not (finished and same_inputs):  # its damaged artefact: load_result said so
            notice(f"cache: {folder} was left by other inputs or holds a damaged file; redoing it")
        for p in files:
            shutil.rmtree(p) if p.is_dir() else p.unlink()


def load_result(
    node: Node, cache: Path, inputs: dict[str, str] | None = None, *, quiet: bool = False
) -> dict | None:
    """The node's cached result, or None when it has not finished or no longer holds.

    It holds while its artefact passes its seal with the digest the result recorded and,
    with ``inputs`` given, while it was built on those inputs. A damaged artefact is a
    one-line notice unless ``quiet`` (the study has said it once already).
    """
    try:
        result = json.loads((node.folder(cache) / "result.json").read_text())
    except (OSError, ValueError):
        return None
    if inputs is not None and result.get("inputs") != inputs:
        return None
    artefact = node.artefact(cache)
    if artefact is not None:
        try:
            sealed = check_seal(artefact)  # hashes the file once
        except CheckpointError as e:
            if artefact.exists() and not quiet:
                notice(f"cache: {e}; {node.name} will be redone")
            return None
        if sealed != result.get("digest"):
            return None
    return result


def _cached_results(nodes: list[Node], cache: Path) -> dict[Node, dict]:
    """The results of the nodes found done in ``cache``, each against its inputs as they are."""
    results: dict[Node, dict] = {}
    for n in nodes:  # deps come first, so each is checked against its inputs as they are
        if all(d in results for d in n.deps):
            if (r := load_result(n, cache, inputs_of(n, results))) is not None:
                results[n] = r
    return results


def with_deps(nodes: list[Node]) -> list[Node]:
    """``nodes`` with every node they depend on, each once, each after its deps.

    A node whose dep is not in the list would otherwise wait for it forever.
    """
    out: dict[Node, None] = {}

    def visit(node: Node) -> None:
        if node not in out:
            for dep in node.deps:
                visit(dep)
            out[node] = None

    for node in nodes:
        visit(node)
    return list(out)


def run_grid(
    nodes: list[Node],
    cache: Path,
    executor: cf.Executor | None,
    *,
    progress: bool = True,
    desc: str = "ablation",
    run=None,
    watch=None,
) -> tuple[dict[Node, dict], list[Node]]:
    """Every node's result: cached ones read, the rest run as their deps finish.

    Returns the results and the nodes that ran now. With ``executor`` None the nodes
    run one after the other in this process. ``run`` is what the executor calls on a
    node (default :func:`execute`); ``watch(unfinished)``, called every few seconds
    while the nodes run, may end the study (:class:`studies.cluster.ClusterWatch`).
    """
    run, nodes = run or execute, with_deps(nodes)
    results = _cached_results(nodes, cache)
    todo = [n for n in nodes if n not in results]
    ran: list[Node] = []
    bar = progress_bar(
        total=sum(n.cost for n in nodes),
        initial=sum(n.cost for n in results),
        smoothing=0,  # the mean rate of the work done so far: one slow node moves it little
        enabled=progress,
        desc=desc,
        bar_format="{l_bar}{bar}| {postfix} [{elapsed}<{remaining}]",
        postfix=f"{len(results)}/{len(nodes)} runs",
    )

    def finished(node: Node, result: dict) -> None:
        if not result.pop(REUSED, False):
            ran.append(node)
        results[node] = result
        bar.set_postfix_str(f"{len(results)}/{len(nodes)} runs, last: {node.name}", refresh=False)
        bar.update(node.cost)

    running: dict[cf.Future, Node] = {}
    try:
        while todo or running:
            for n in [n for n in todo if all(d in results for d in n.deps)]:
                todo.remove(n)
                inputs = inputs_of(n, results)
                if executor is None:
                    finished(n, execute(n, cache, inputs))
                else:
                    running[executor.submit(run, n, cache, inputs)] = n
            if running:
                done, _ = cf.wait(running, timeout=WATCH_SECONDS, return_when=cf.FIRST_COMPLETED)
                if not done and watch is not None:
                    watch(len(todo) + len(running))
                for f in done:
                    node = running.pop(f)
                    finished(node, _result(f, node))
    finally:
        for f in running:
            f.cancel()
        bar.close()
    return results, ran


def _result(future: cf.Future, node: Node) -> dict:
    """A node's result from its future; a node that killed its dask workers is one line."""
    try:
        return future.result()
    except Exception as e:
        if type(e).__name__ == "KilledWorker":  # distributed's, raised after its retries
            raise UsageError(
                f"the dask workers that ran {node.name} died each time ({e}); their own logs "
                "say why"
            ) from None
        raise


def run_study(
    nodes: list[Node],
    cache: Path,
    *,
    jobs: int,
    client=None,
    progress: bool = True,
    desc: str = "ablation",
    workers_wait: float = WORKERS_WAIT,
) -> tuple[dict[Node, dict], list[Node]]:
    """:func:`run_grid` on ``jobs`` local processes or a dask ``client``'s workers.

    On a cluster the cache path is made absolute here and every worker is probed first
    (:func:`studies.cluster.check_workers`); a cluster without workers for
    ``workers_wait`` seconds ends the study. The workers are stopped however the study
    ends (on a cluster its futures are cancelled), and the client closed.
    """
    run, watch = execute, None
    try:
        if client is not None:
            cache = Path(cache).resolve()
            check_workers(client, cache)
            executor = client.get_executor(pure=False)
            run = execute_shared
            watch = ClusterWatch(client, client.scheduler.address, workers_wait)
        elif jobs > 1:
            context = multiprocessing.get_context("spawn")
            executor = cf.ProcessPoolExecutor(
                max_workers=jobs, mp_context=context, initializer=load_plugins
            )
        else:
            executor = None
        try:
            results, ran = run_grid(
                nodes, cache, executor, progress=progress, desc=desc, run=run, watch=watch
            )
        except BaseException:
            stop(executor, now=True)
            raise
        stop(executor)
    finally:
        if client is not None:
            client.close()
    return results, ran


def stop(executor: cf.Executor | None, *, now: bool = False) -> None:
    """Shut the executor down; ``now``: also stop the local workers' unfinished runs."""
    if isinstance(executor, cf.ProcessPoolExecutor):
        manager = getattr(executor, "_executor_manager_thread", None)
        executor.shutdown(wait=not now, cancel_futures=True)
        if now:  # a worker left running would write into a run a restarted study resumes
            for child in multiprocessing.active_children():
                child.terminate()
            if manager is not None:  # it fails the cancelled futures before we return
                manager.join(timeout=10)
    elif executor is not None:  # dask's executor: cancels what has not finished
        executor.shutdown(wait=False)


def interruptible(body) -> int:
    """Run a study's command body: ``kill`` stops it as Ctrl-C does, in one line, exit 130.

    The signal handler and the thread hook it needs are the caller's again afterwards (a
    test process runs many commands).
    """
    try:
        with _sigterm_as_interrupt(), _cancelled_futures_ignored():
            return guarded(body)
    except KeyboardInterrupt:
        print("interrupted: finished runs are cached; rerun to resume", file=sys.stderr)
        return 130


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """``kill`` exits as Ctrl-C stops, through ``finally`` blocks that stop the workers."""
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _cancelled_futures_ignored() -> Iterator[None]:
    """Silence the pool's manager thread when it fails futures we have just cancelled.

    CPython before 3.12 raises InvalidStateError there (gh-107219) and prints a
    traceback over the one-line message of a stopped study; nothing is lost by it.
    """
    previous = threading.excepthook

    def hook(args: threading.ExceptHookArgs) -> None:
        if not issubclass(args.exc_type, cf.InvalidStateError):
            previous(args)

    threading.excepthook = hook
    try:
        yield
    finally:
        threading.excepthook = previous
