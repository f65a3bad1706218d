import pytest
import torch

from cbfirl import airl, checkpoints
from cbfirl.barrier import Barrier, PositionBarrier, load_barrier, save_barrier
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import make_env
from cbfirl.io import CheckpointError


@pytest.fixture
def make(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path / "cache"))
    env = make_env("racecar-8", num_envs=4)
    data = load_or_generate(DataConfig(env="racecar-8", episodes=4, heldout_episodes=2))

    def agent(seed):
        torch.manual_seed(seed)
        return airl.make_agent(env, data, airl.AIRLConfig(policy_hidden=(8, 8)))

    return env, agent


def _record():
    return {
        "method": "cbfirl",
        "env": "racecar-8",
        "seed": 1,
        "profile": "smoke",
        "airl": {"policy_hidden": (8, 8)},
    }


def test_run_round_trip(make, tmp_path):
    env, agent = make
    a = agent(0)
    a.iteration, a.replay = 5, [{"obs": torch.ones(2, 3)}]
    gen = torch.Generator().manual_seed(4)
    barrier = Barrier(env.system)
    path = tmp_path / "run" / "checkpoint.pt"
    checkpoints.save_run(
        path, a, config=_record(), stage_iteration=2, generator=gen, barrier=barrier, complete=True
    )
    ckpt = checkpoints.load_run(tmp_path / "run")  # the folder works as well as the file
    assert (ckpt["stage_iteration"], ckpt["complete"], ckpt["seed"]) == (2, True, 1)
    b = agent(9)  # other weights, until restored
    checkpoints.restore_agent(b, ckpt)
    assert b.iteration == 5 and torch.equal(b.replay[0]["obs"], torch.ones(2, 3))
    for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        assert torch.equal(p, q)
    restored = checkpoints.run_barrier(ckpt, barrier.hidden)
    env.reset(seed=3)
    torch.testing.assert_close(restored(env.state), barrier(env.state))
    policy, name = checkpoints.load_policy(path)
    assert name == "racecar-8" and not policy.training
    obs = env.observe(env.state)
    torch.testing.assert_close(policy.act(obs), a.policy.act(obs))


def test_a_barrier_is_not_a_run(tmp_path):
    save_barrier(Barrier(make_env("racecar-8").system), tmp_path / "b.pt", env="racecar-8")
    with pytest.raises(CheckpointError, match="not a policy checkpoint but a barrier one"):
        checkpoints.load_run(tmp_path / "b.pt")


def test_weights_of_other_layer_sizes_are_a_checkpoint_error(make, tmp_path):
    env, agent = make
    path = tmp_path / "run.pt"
    checkpoints.save_run(
        path,
        agent(0),
        config=_record(),
        stage_iteration=1,
        generator=torch.Generator(),
        barrier=Barrier(env.system),
        complete=True,
    )
    ckpt = checkpoints.load_run(path)
    with pytest.raises(CheckpointError, match="do not fit the layer sizes it records"):
        checkpoints.run_barrier(ckpt, (16, 16))  # the barrier has other sizes
    ckpt["config"]["airl"]["policy_hidden"] = [16, 16]
    torch.save(ckpt, path)  # an edited file (unsealed now: loaded as it is)
    (tmp_path / "run.pt.sha256").unlink()
    with pytest.raises(CheckpointError, match=r"policy .* do not fit the layer sizes"):
        checkpoints.load_policy(path)
    save_barrier(Barrier(env.system), tmp_path / "b.pt", env="racecar-8")
    b = torch.load(tmp_path / "b.pt", weights_only=True)
    torch.save({**b, "hidden": [8, 8]}, tmp_path / "b.pt")
    (tmp_path / "b.pt.sha256").unlink()
    with pytest.raises(CheckpointError, match=r"barrier .* do not fit the layer sizes"):
        load_barrier(tmp_path / "b.pt")


def test_a_run_keeps_the_variant_of_its_barrier(make, tmp_path):
    env, agent = make
    barrier = PositionBarrier(env.system, hidden=(8, 8), observation_radius=0.5)
    path = tmp_path / "run.pt"
    checkpoints.save_run(
        path, agent(0), config=_record(), stage_iteration=1, generator=torch.Generator(),
        barrier=barrier, complete=True,
    )  # fmt: skip
    restored = checkpoints.run_barrier(checkpoints.load_run(path), (8, 8))
    assert isinstance(restored, PositionBarrier) and restored.observation_radius == 0.5
    env.reset(seed=1)
    torch.testing.assert_close(restored(env.state), barrier(env.state))


@pytest.mark.parametrize(
    ("method", "stage", "expected"),
    [("airl", "gaussian", "squashed"), ("cbfirl", "gaussian", "gaussian"),
     ("qp-loop", None, "squashed"), ("cbfirl", None, "squashed")],
)  # fmt: skip
def test_a_runs_policy_distribution_is_its_stages(method, stage, expected):
    record = {"method": method, "airl": {}, "cbfirl": {"policy": stage}}
    assert checkpoints.policy_distribution(record) == expected


def test_a_stage_with_the_authors_policy_loads_it_unbounded(make, tmp_path):
    env, agent = make
    a = agent(0)
    a.policy.squashed = False
    path = tmp_path / "checkpoint.pt"
    record = {**_record(), "cbfirl": {"policy": "gaussian"}}
    gen = torch.Generator().manual_seed(0)
    checkpoints.save_run(
        path, a, config=record, stage_iteration=1, generator=gen, barrier=None, complete=True
    )
    policy, _ = checkpoints.load_policy(path)
    assert policy.squashed is False
    env.reset(seed=2)
    obs = env.observe(env.state)
    torch.manual_seed(3)
    action, log_pi = policy.sample(obs)
    torch.testing.assert_close(policy.log_prob(obs, action), log_pi)


def test_a_runs_authors_barrier_comes_back_with_its_observed_set(make, tmp_path):
    env, agent = make
    barrier = PositionBarrier(env.system, hidden=(8,), epsilon=2e-4, top_k=3)
    path = tmp_path / "checkpoint.pt"
    gen = torch.Generator().manual_seed(0)
    checkpoints.save_run(
        path, agent(0), config=_record(), stage_iteration=1, generator=gen, barrier=barrier,
        complete=True,
    )  # fmt: skip
    restored = checkpoints.run_barrier(checkpoints.load_run(path), (8,))
    assert (restored.epsilon, restored.top_k) == (2e-4, 3)
    env.reset(seed=1)
    assert torch.equal(restored(env.state), barrier(env.state))
