"""A dask cluster's failure modes, each one line before any node is sent or lost.

The fast tests need no cluster (a port that is not a scheduler's, the flags); the slow
ones start real ones, of worker processes (``LocalCluster(processes=True)``).
"""

import http.server
import json
import os
import signal
import threading
import time

import pytest

from cbfirl import io
from solvers.config import UsageError
from studies import ablation, cluster

ARGS = ["--profile", "smoke", "--envs", "racecar-8", "--no-figures", "--quiet"]
OUTPUTS = ("results/ablation.csv", "paper/tables/ablation.tex", "paper/tables/ablation_ci.tex")


def test_a_port_that_is_no_schedulers_fails_in_seconds():
    # the dashboard's port, say: it answers, in HTTP; dask's own Client hung there > 300 s
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    start = time.monotonic()
    try:
        with pytest.raises(UsageError, match="cannot reach dask scheduler .* 8787 is its"):
            cluster.connect(f"tcp://127.0.0.1:{server.server_address[1]}")
    finally:
        server.shutdown()
    assert time.monotonic() - start < 3 * cluster.CONNECT_SECONDS


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scheduler", ""], "--scheduler is empty (an unset shell variable?)"),
        (["--scheduler", "  "], "--scheduler is empty"),
        (["--workers-wait", "5"], "--workers-wait is read only with --scheduler"),
        (["--scheduler", "tcp://127.0.0.1:9", "--workers-wait", "0"], "must be a positive"),
    ],
)
def test_dask_flags_that_would_run_locally_or_wait_forever(
    args, message, tmp_path, monkeypatch, capsys, exit_code
):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "out"
    assert exit_code(ablation.main, [*ARGS, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists() and not (tmp_path / "cache").exists()


def test_a_node_folder_is_owned_across_machines(tmp_path, monkeypatch):
    path = tmp_path / "owner.json"
    with io.owned(path):  # held: the file names this host and process
        assert json.loads(path.read_text()) == {"host": io.socket.gethostname(), "pid": os.getpid()}
    assert not path.exists()
    # a killed process's file on this host is taken over at once (its local lock is free)
    path.write_text(json.dumps({"host": io.socket.gethostname(), "pid": 1}))
    with io.owned(path):
        assert json.loads(path.read_text())["pid"] == os.getpid()
    # another host's is waited for while its heartbeat is fresh, taken over once stale
    monkeypatch.setattr(io, "OWNER_STALE", 2.0)
    path.write_text(json.dumps({"host": "elsewhere", "pid": 1}))
    start = time.monotonic()
    with io.owned(path):
        assert time.monotonic() - start >= 1.5
        assert json.loads(path.read_text())["host"] != "elsewhere"


def _local_cluster(**kwargs):
    from distributed import LocalCluster

    options = {"threads_per_worker": 1, "processes": True, "dashboard_address": None}
    return LocalCluster(**{**options, **kwargs})


@pytest.mark.slow
def test_a_cluster_without_workers_is_an_error_after_the_wait():
    with _local_cluster(n_workers=0) as empty:
        start = time.monotonic()
        with pytest.raises(UsageError, match="no dask worker joined .* within 2 s"):
            cluster.connect(empty.scheduler_address, wait=2, progress=False)
        assert time.monotonic() - start < 10


@pytest.mark.slow
def test_a_worker_that_cannot_import_the_toolkit_or_see_the_cache_is_named(
    tmp_path, monkeypatch, capsys, exit_code
):
    blocker = tmp_path / "block.py"
    blocker.write_text(
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('studies', 'cbfirl', 'solvers'):\n"
        "            raise ImportError(f'No module named {name!r}')\n"
        "sys.meta_path.insert(0, Block())\n"
    )
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    out = ["--out", str(tmp_path / "out"), "--methods", "airl"]
    with _local_cluster(n_workers=1, preload=[str(blocker)]) as broken:
        args = [*ARGS, *out, "--scheduler", broken.scheduler_address]
        assert exit_code(ablation.main, args) == 2
        err = capsys.readouterr().err.strip()
        assert "cannot import the toolkit (ImportError: No module named 'studies')" in err
        assert len(err.splitlines()) == 1
    with _local_cluster(n_workers=1) as sound:
        # a worker on a machine of its own: the token the client writes is not where it looks
        monkeypatch.setattr(cluster, "write_text_atomic", lambda path, text: None)
        args = [*ARGS, *out, "--scheduler", sound.scheduler_address]
        assert exit_code(ablation.main, args) == 2
        err = capsys.readouterr().err.strip()
        assert "does not see the client's cache folder" in err and len(err.splitlines()) == 1
    assert not list((tmp_path / "cache").glob("ablation/*/*/result.json"))  # no node ran


@pytest.mark.slow
def test_a_worker_killed_mid_run_loses_nothing_and_the_outputs_are_byte_identical(
    tmp_path, monkeypatch
):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache-local"))
    local = tmp_path / "local"
    seeds = ["--methods", "airl,airl+qp", "--seeds", "4"]
    assert ablation.main([*ARGS, *seeds, "--jobs", "2", "--out", str(local)]) == 0
    cache = tmp_path / "cache-dask"
    monkeypatch.setenv("CBFIRL_CACHE", os.path.relpath(cache))  # relative: made absolute
    with _local_cluster(n_workers=2) as two, two.get_client() as client:
        victim = sorted(client.scheduler_info()["workers"])[0]
        worker_pid = client.run(os.getpid, workers=[victim])[victim]

        def owns_a_node() -> bool:
            for owner in cache.glob("ablation/*/*/owner.json"):
                try:
                    if json.loads(owner.read_text())["pid"] == worker_pid:
                        return True
                except (OSError, ValueError):
                    pass
            return False

        def kill_in_the_middle_of_a_node() -> None:
            while not owns_a_node():
                time.sleep(0.05)
            os.kill(worker_pid, signal.SIGKILL)  # its nanny, in this process, starts another

        killer = threading.Thread(target=kill_in_the_middle_of_a_node, daemon=True)
        killer.start()
        args = [*ARGS, *seeds, "--scheduler", two.scheduler_address, "--out", str(tmp_path / "d")]
        assert ablation.main(args) == 0
        killer.join(timeout=60)
        assert not killer.is_alive()
        assert worker_pid not in client.run(os.getpid).values()
    for name in OUTPUTS:
        assert (tmp_path / "d" / name).read_bytes() == (local / name).read_bytes(), name
    meta = json.loads((tmp_path / "d" / "results" / "ablation.json").read_text())
    assert meta["workers"] and {"host", "git_commit", "versions"} <= set(meta["workers"][0])
    assert not list(cache.glob("ablation/*/*/owner.json"))  # every node released its folder


@pytest.mark.slow
def test_a_stopped_study_cancels_its_futures_on_the_cluster():
    from studies.runner import stop

    with _local_cluster(n_workers=1) as one, one.get_client() as client:
        executor = client.get_executor(pure=False)
        futures = [executor.submit(time.sleep, 60 + i) for i in range(3)]  # one runs, 2 wait
        while not client.processing()[next(iter(client.scheduler_info()["workers"]))]:
            time.sleep(0.1)
        stop(executor, now=True)
        deadline = time.monotonic() + 10
        while client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)):
            assert time.monotonic() < deadline, "the cluster still holds the study's tasks"
            time.sleep(0.2)
        assert all(f.cancelled() for f in futures)
