import pytest
import torch

from cbfirl.envs import make_env


@pytest.fixture(scope="module")
def nominal_scene():
    """(env name, episodes) -> (env, x, u_ref): the episodes 8 nominal-LQR steps in.

    Seeds torch's generator first, so that a barrier built next has the same weights in
    every test that asks for the same scene.
    """

    def make(env_name: str, num_envs: int):
        torch.manual_seed(0)
        env = make_env(env_name, num_envs=num_envs, seed=2)
        env.reset()
        for _ in range(8):
            env.step(env.system.nominal(env.state))
        u_ref = env.system.nominal(env.state).double().numpy()
        return env, env.state.double().numpy(), u_ref

    return make
