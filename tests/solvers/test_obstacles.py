import pytest
import torch

from cbfirl.envs import make_env
from solvers.config import ConfigError
from solvers.obstacles import KNOWN, OBSTACLE_MODELS, ObstacleModel


def _bodies(name, seed=0):
    env = make_env(name, num_envs=16, seed=seed)
    env.reset()
    for _ in range(5):
        env.step(env.system.nominal(env.state))
    return env.system, env.system.bodies(env.state)[:, 1:]


@pytest.mark.parametrize("name", ["racecar-8", "unicycle-8", "drone-32", "quadrotor-16"])
def test_the_oracle_free_models_move_an_obstacle_at_its_velocity_and_ignore_its_goal(name):
    system, z = _bodies(name)
    robot = system.robot
    other_goals = z.clone()
    other_goals[..., robot.n :] += 3.0
    for kind in ("constant-velocity", "bounded"):
        model = ObstacleModel(kind)
        rate = model.drift(system, z)
        torch.testing.assert_close(rate, model.drift(system, other_goals))
        torch.testing.assert_close(rate[..., robot.pos], system.body_readout(z)[..., robot.vel])
        assert (rate[..., robot.dim :] == 0).all()
        path = model.paths(system, z, 4)
        assert path.shape == (5, *z.shape)
        torch.testing.assert_close(
            path[..., : robot.n], model.paths(system, other_goals, 4)[..., : robot.n]
        )
    # the oracle's drift is the system's, and reads the goal
    torch.testing.assert_close(KNOWN.drift(system, z), system.obstacle_drift(z))
    assert not torch.allclose(KNOWN.drift(system, z), KNOWN.drift(system, other_goals))


def test_the_tube_grows_with_the_worst_acceleration_and_only_for_the_bounded_model():
    r, w = ObstacleModel("bounded", 2.0).tube(torch.tensor([0.0, 0.5, 1.0]))
    torch.testing.assert_close(r, torch.tensor([0.0, 0.25, 1.0]))
    torch.testing.assert_close(w, torch.tensor([0.0, 1.0, 2.0]))
    for model in (KNOWN, ObstacleModel("constant-velocity"), ObstacleModel("bounded", 0.0)):
        assert not model.robust
        assert model.tube(1.0) == (0.0, 0.0)
    assert [ObstacleModel(k).uses_goal for k in OBSTACLE_MODELS] == [True, False, False]


@pytest.mark.parametrize(
    ("kind", "acceleration"), [("oracle", 2.0), ("bounded", -1.0), ("bounded", float("nan"))]
)
def test_a_bad_model_is_refused(kind, acceleration):
    with pytest.raises(ConfigError):
        ObstacleModel(kind, acceleration)
