"""A researcher's own robot in one file (``drag_car.py``), as a new user would run it."""

import os
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd
import pytest
import torch

from cbfirl import envs, systems
from cbfirl.cli import load_plugins

ROOT = Path(__file__).resolve().parents[2]
PLUGIN = Path(__file__).with_name("drag_car.py")


@pytest.fixture
def plugin():
    """The plugin loaded, and its robot and setting unregistered again afterwards."""
    (name,) = load_plugins(str(PLUGIN))
    yield sys.modules[name]
    systems.ROBOTS.pop("dragcar")
    envs.SETTINGS.pop("dragcar-8")
    envs.GYM_ID.pop("dragcar-8")
    del sys.modules[name]


def _run(*args, plugins=str(PLUGIN), env=None):
    environ = {**os.environ, "CBFIRL_PLUGINS": plugins, **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, env=environ, capture_output=True, text=True
    )


def test_the_plugin_registers_a_robot_and_a_setting_whose_forms_agree(plugin):
    assert "dragcar-8" in envs.ENV_NAMES and "dragcar" in systems.ROBOTS
    env = envs.make_env("dragcar-8", num_envs=4)
    system = env.system
    x = torch.randn(6, system.nx, dtype=torch.float64)
    xs = ca.SX.sym("x", system.nx)
    fg = ca.Function("fg", [xs], [system.f_casadi(xs), system.g_casadi(xs)])
    f_t, g_t = system.f(x), system.g(x)
    for i in range(len(x)):
        f_c, g_c = (np.asarray(v) for v in fg(x[i].numpy()))
        np.testing.assert_allclose(f_c.ravel(), f_t[i].numpy(), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(g_c, g_t[i].numpy(), rtol=1e-12, atol=1e-12)
    # the drag is there: a moving body slows with no input, faster at higher speed
    z = torch.zeros(2, system.robot.n, dtype=torch.float64)
    z[:, 2] = torch.tensor([0.5, 1.0])
    decel = -system.robot.dynamics_torch(z)[0][:, 2]
    torch.testing.assert_close(decel, 2.0 * z[:, 2] ** 2, rtol=1e-6, atol=1e-9)
    # the default nominal controller, LQR on the linearisation at rest: the double
    # integrator's gains, but for the damping of the drag's smoothed |v| (3e-5 of c)
    np.testing.assert_allclose(
        system.robot.K, np.hstack([np.eye(2), np.sqrt(3) * np.eye(2)]), atol=1e-4
    )


def test_every_command_takes_the_plugins_setting():
    help_text = _run("studies.ablation", "--help").stdout
    assert "dragcar-8" in help_text
    out = _run("cbfirl.evaluate", "--env", "dragcar-8", "--policy", "nominal", "--episodes", "20")
    assert out.returncode == 0, out.stderr
    assert "collision rate" in out.stdout


BAD_ROBOT = """
from dataclasses import dataclass
import numpy as np
from cbfirl.systems import ControlAffineRobot, register_robot


@dataclass(frozen=True, kw_only=True)
class Bad(ControlAffineRobot):
    def dynamics(self, s, ops):
        return list(s), [[1.0], [1.0], [0.0], [0.0]]


register_robot(Bad(name="bad", state_names=("a", "b", "c", "d"), dt=0.1,
                   u_max=np.ones(2), dim=2))
"""


def test_a_bad_robot_in_a_plugin_is_one_line_before_any_work(tmp_path):
    bad = tmp_path / "bad_robot.py"
    bad.write_text(BAD_ROBOT)
    out = _run("studies.ablation", "--profile", "smoke", plugins=str(bad))
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        f"error: plugin {bad}: robot 'bad': g must be 4 rows of 2 inputs, got shape (4, 1)"
    ]
    missing = _run("cbfirl.evaluate", "--help", plugins=str(tmp_path / "none.py"))
    assert missing.returncode == 2 and "no such file" in missing.stderr


@pytest.mark.slow
def test_the_smoke_ablation_runs_on_the_plugins_robot(tmp_path):
    out = _run(
        "studies.ablation", "--envs", "dragcar-8", "--profile", "smoke", "--jobs", "2",
        "--no-figures", "--quiet", "--out", str(tmp_path / "out"),
        env={"CBFIRL_CACHE": str(tmp_path / "cache")},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    frame = pd.read_csv(tmp_path / "out" / "results" / "ablation.csv")
    assert set(frame["env"]) == {"dragcar-8"}
    assert {"airl", "cbfirl", "airl+qp", "airl+predictive"} <= set(frame["method"])


NUMPY_BIKE = """
from dataclasses import dataclass
import numpy as np
from cbfirl.systems import ControlAffineRobot, register_robot


@dataclass(frozen=True, kw_only=True)
class Bike(ControlAffineRobot):
    def dynamics(self, s, ops):
        px, py, th, v = s
        f = [v * np.cos(th), v * np.sin(th), 0.0 * v, 0.0 * v]
        return f, [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]


register_robot(Bike(name="npbike", state_names=("px", "py", "th", "v"), dt=0.1,
                    u_max=np.ones(2), dim=2))
"""
NAN_FAR = """
from dataclasses import dataclass
import numpy as np
from cbfirl.systems import ControlAffineRobot, register_robot


@dataclass(frozen=True, kw_only=True)
class Far(ControlAffineRobot):
    def dynamics(self, s, ops):
        px, py, vx, vy = s
        wall = ops.sqrt(25.0 - px * px)  # NaN past |px| = 5, which random states near 0 miss
        return [vx, vy, 0.0 * wall, 0.0 * wall], [[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]


register_robot(Far(name="far", state_names=("px", "py", "vx", "vy"), dt=0.1,
                   u_max=2 * np.ones(2), dim=2))
"""


@pytest.mark.parametrize(
    ("source", "message"),
    [
        (NUMPY_BIKE, "robot 'npbike': dynamics(s, ops) failed: Can't call numpy() on Tensor"),
        (NAN_FAR, "robot 'far': f or g is not finite at some states, e.g. s = ["),
        ("import sys; sys.exit(0)", "called sys.exit(0) while imported"),
        ("raise SystemExit(3)", "called sys.exit(3) while imported"),
        ("raise KeyboardInterrupt", "interrupted while imported"),
    ],
)
def test_a_plugins_mistake_or_exit_is_one_line_before_any_work(tmp_path, source, message):
    bad = tmp_path / "mine.py"
    bad.write_text(source)
    out = _run("cbfirl.evaluate", "--env", "racecar-8", "--policy", "nominal", plugins=str(bad))
    assert out.returncode == 2
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith(f"error: plugin {bad}: {message}")


def test_gymnasium_makes_a_plugins_env_and_an_unknown_env_names_the_plugins(tmp_path):
    code = "import gymnasium; e = gymnasium.make('cbfirl.envs:cbfirl/Dragcar8-v0'); "
    code += "print(e.reset(seed=0)[0].shape)"
    environ = {**os.environ, "CBFIRL_PLUGINS": str(PLUGIN)}
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=environ, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "(64,)"
    unset = _run("cbfirl.evaluate", "--env", "dragcar-8", "--policy", "nominal", plugins="")
    assert unset.returncode == 2
    assert "registered by a plugin: $CBFIRL_PLUGINS is unset" in unset.stderr
