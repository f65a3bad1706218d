import os
import stat
from pathlib import Path

import pytest
import torch

from cbfirl import io


def test_write_atomic_keeps_the_old_file_when_the_write_fails(tmp_path):
    path = tmp_path / "a" / "out.txt"
    io.write_text_atomic(path, "old")

    def fail(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        io.write_atomic(path, fail)
    assert path.read_text() == "old"
    assert [p.name for p in path.parent.iterdir()] == ["out.txt"]  # no temporary left


def test_digest_is_stable_and_ignores_key_order():
    assert io.digest({"a": 1, "b": [2, 3]}) == io.digest({"b": [2, 3], "a": 1})
    assert io.digest({"a": 1}) != io.digest({"a": 2})
    assert len(io.digest(b"bytes", length=10)) == 10


def test_checkpoint_round_trip_and_errors(tmp_path):
    path = tmp_path / "c.pt"
    io.save_checkpoint(path, "barrier", {"x": torch.arange(3)})
    ckpt = io.load_checkpoint(path, "barrier")
    assert torch.equal(ckpt["x"], torch.arange(3)) and "torch" in ckpt["versions"]
    with pytest.raises(io.CheckpointError, match="not a policy checkpoint but a barrier one"):
        io.load_checkpoint(path, "policy")
    with pytest.raises(io.CheckpointError, match="no such file"):
        io.load_checkpoint(tmp_path / "missing.pt", "policy")
    (tmp_path / "bad.pt").write_bytes(b"\x80\x02garbage")
    with pytest.raises(io.CheckpointError, match="unreadable"):
        io.load_checkpoint(tmp_path / "bad.pt", "policy")


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    assert io.default_cache_dir() == tmp_path


def test_interrupted_write_leaves_no_complete_looking_file(tmp_path, monkeypatch):
    def interrupted(obj, f):
        f.write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", interrupted)
    target = tmp_path / "data" / "x.pt"
    with pytest.raises(KeyboardInterrupt):
        io.save_atomic({"a": 1}, target)
    assert not target.exists()
    assert os.listdir(target.parent) == []


def test_a_seal_finds_a_flipped_byte_and_a_truncation(tmp_path):
    path = tmp_path / "c.pt"
    io.save_checkpoint(path, "barrier", {"x": torch.arange(100)})
    digest = io.check_seal(path)
    assert io.seal_problem(path) is None and len(digest) == 64
    content = bytearray(path.read_bytes())
    content[len(content) // 2] ^= 0xFF
    path.write_bytes(bytes(content))
    assert "corrupted or truncated" in io.seal_problem(path)
    with pytest.raises(io.CheckpointError, match="does not match its digest"):
        io.load_checkpoint(path, "barrier")
    path.write_bytes(bytes(content[:-100]))
    with pytest.raises(io.CheckpointError, match="corrupted or truncated"):
        io.check_seal(path)
    io.seal_path(path).unlink()  # a checkpoint from elsewhere, unsealed: loaded as it is...
    assert "unverifiable" in io.seal_problem(path)  # ...but never trusted as a cache entry


def test_locked_serialises_processes(tmp_path):
    import multiprocessing

    log = tmp_path / "log"
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_append_twice, args=(tmp_path / ".lock", log, i)) for i in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    lines = log.read_text().split()
    assert len(lines) == 6
    assert all(lines[i] == lines[i + 1] for i in range(0, 6, 2))  # never interleaved


def _append_twice(lock, log, i):
    import time

    with io.locked(lock):
        for _ in range(2):
            with open(log, "a") as f:
                f.write(f"{i}\n")
            time.sleep(0.05)


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_written_files_take_the_umask_as_open_does(tmp_path, umask, mode):
    previous = os.umask(umask)
    try:
        io.write_text_atomic(tmp_path / "a.txt", "x")
        io.write_atomic(tmp_path / "b.bin", lambda f: f.write(b"x"), seal=True)
        with open(tmp_path / "c.txt", "w") as f:  # what open() gives, to compare
            f.write("x")
    finally:
        os.umask(previous)
    for name in ("a.txt", "b.bin", "b.bin.sha256", "c.txt"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name


def test_machine_names_the_cpu_and_torchs_kernels():
    # a run reproduces bit for bit only on the same CPU model: provenance must name it
    found = io.machine()
    assert set(found) == {"platform", "processor", "torch_cpu_capability", "cpus"}
    cpuinfo = Path("/proc/cpuinfo")  # Linux only; elsewhere the platform's processor name
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []
    models = [line for line in lines if line.startswith("model name")]
    if models:
        assert found["processor"] == models[0].split(":", 1)[1].strip()
    assert found["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()


def test_a_killed_writers_temporary_file_is_removed_by_the_next_write(tmp_path):
    import socket
    import subprocess
    import sys

    target = tmp_path / "table.csv"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    host = socket.gethostname()
    left = tmp_path / f".table.csv~{dead.stdout.strip()}@{host}~abc.tmp"  # as a kill -9 leaves
    live = tmp_path / f".table.csv~{os.getpid()}@{host}~def.tmp"  # a writer still at work
    other = tmp_path / ".table.csv~1@another-host~ghi.tmp"  # whose liveness we cannot see
    for f in (left, live, other):
        f.write_bytes(b"")
    io.write_text_atomic(target, "a,b\n")
    assert target.read_text() == "a,b\n"
    assert not left.exists() and live.exists() and other.exists()
