import dataclasses
import os
import shutil
import subprocess
import time
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from cbfirl import envs, systems


@pytest.fixture(autouse=True)
def _one_thread():
    # results must not depend on the machine's core count
    torch.set_num_threads(1)


@pytest.fixture
def exit_code():
    """Run a command's ``main``: its exit status, whether it returns it or exits."""

    def run(main, args) -> int:
        try:
            return main(args)
        except SystemExit as e:  # argparse exits on a bad command line
            return e.code

    return run


@pytest.fixture
def same_checkpoint():
    """Assert that two checkpoints hold the same values, tensors bit for bit."""
    return _assert_same_checkpoint


def _assert_same_checkpoint(a, b, path="checkpoint"):
    """Two checkpoints hold the same values, tensors bit for bit (versions aside)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), path
    elif isinstance(a, dict):
        skip = {"versions"}  # what made it
        keys = set(a) - skip
        assert keys == set(b) - skip, path
        for k in keys:
            _assert_same_checkpoint(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_checkpoint(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


@pytest.fixture
def pdflatex(tmp_path):
    """Compile LaTeX tables in a bare article; returns the log (skips where none is installed)."""
    if shutil.which("pdflatex") is None:
        if os.environ.get("CI"):
            pytest.fail("pdflatex missing in CI (.ci/run installs texlive-latex-recommended)")
        pytest.skip("pdflatex not installed")

    def compile_tables(**tables: str) -> str:
        for name, tex in tables.items():
            (tmp_path / f"{name}.tex").write_text(tex)
        inputs = "".join(f"\\input{{{name}}}" for name in tables)
        doc = (
            "\\documentclass{article}\\usepackage{booktabs,graphicx}\\begin{document}"
            f"{inputs}\\end{{document}}\n"
        )
        (tmp_path / "doc.tex").write_text(doc)
        r = subprocess.run(
            ["pdflatex", "-interaction=nonstopmode", "-halt-on-error", "doc.tex"],
            cwd=tmp_path, capture_output=True, text=True,
        )  # fmt: skip
        assert r.returncode == 0, r.stdout[-2000:]
        return (tmp_path / "doc.log").read_text()

    return compile_tables


@dataclass(frozen=True)
class SlowConfig:
    """Slower near obstacles: the input scaled down where the barrier is near its edge."""

    margin: float = 0.5
    """Where h(x) is below this, the input is scaled."""
    scale: float = 0.25
    """What the input is scaled by there."""


class SlowFilter:
    """The input times ``scale`` where min h(x) < ``margin``: a toy that is not a CBF."""

    def __init__(self, barrier, config: SlowConfig) -> None:
        self.barrier, self.config = barrier, config

    @classmethod
    def from_config(cls, system, barrier, config: SlowConfig, *, cache_dir=None):
        return cls(barrier, config)  # it compiles nothing, so keeps nothing in cache_dir

    def __call__(self, x, u_ref):
        t0 = time.perf_counter()
        with torch.no_grad():
            h = self.barrier(x).min(dim=1).values
        near = h < self.config.margin
        u = torch.where(near[:, None], self.config.scale * u_ref, u_ref)
        n = len(x)
        info = {
            "feasible": np.ones(n, bool), "solved": np.ones(n, bool), "slack": np.zeros(n),
            "intervention": (u - u_ref).norm(dim=1).numpy(), "lie_s": 0.0, "solve_s": 0.0,
            "build_s": time.perf_counter() - t0, "near": near.numpy(),
        }  # fmt: skip
        return u, info


@pytest.fixture
def slow_filter():
    """A researcher's own filter, registered as ``slow`` for the test (its spec)."""
    from solvers import filters

    spec = filters.register_filter("slow", SlowConfig, SlowFilter)
    yield spec
    del filters.FILTERS["slow"]


@dataclass(frozen=True, kw_only=True)
class FastReadout(systems.ControlAffineRobot):
    """A double integrator whose readout says twice its velocity: no relative pair form."""

    def dynamics(self, s, ops):
        """The racecar's: p' = v, v' = u."""
        return [s[2], s[3], 0.0, 0.0], [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]

    def readout(self, s, ops):
        """(p, 2 v): the readout velocity is not the position's rate."""
        return [s[0], s[1], 2 * s[2], 2 * s[3]]


@pytest.fixture
def fast_readout_env(monkeypatch):
    """An env ``fast-8`` of :class:`FastReadout` in racecar-8's scene, for the test only."""
    robot = FastReadout(name="fast", state_names=("px", "py", "vx", "vy"), dt=0.1,
                        u_max=np.array([2.0, 2.0]), dim=2)  # fmt: skip
    monkeypatch.setitem(systems.ROBOTS, "fast", robot)
    setting = dataclasses.replace(envs.get_setting("racecar-8"), name="fast-8", robot="fast")
    monkeypatch.setitem(envs.SETTINGS, "fast-8", setting)
    return "fast-8"
