"""Every registered training stage trains from an AIRL run; a layer on the mean is the filter."""

import json

import pytest
import torch

from cbfirl import airl, train
from cbfirl.barrier import barrier_of_env, load_barrier, save_barrier
from cbfirl.checkpoints import load_run, restore_agent
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import make_env
from cbfirl.stages import StageContext, stages
from solvers.filters import make_filter

PROFILE = train.PROFILES["smoke"]


@pytest.fixture(scope="module")
def airl_run(tmp_path_factory):
    """One smoke AIRL run on racecar-8 and a barrier that every stage starts from, and
    their cache."""
    folder = tmp_path_factory.mktemp("stages")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("CBFIRL_CACHE", str(folder / "cache"))
        run = train.Run(method="airl", env="racecar-8", seed=1, out=folder / "airl",
                        profile="smoke", config=PROFILE)  # fmt: skip
        train.train(run)
        data = load_or_generate(DataConfig(env="racecar-8", episodes=PROFILE.data_episodes))
        barrier = barrier_of_env("racecar-8", data, config=PROFILE.barrier)
        save_barrier(barrier, folder / "barrier.pt", env="racecar-8")
    return folder


@pytest.mark.parametrize("name", list(stages()))
def test_every_stage_trains_from_an_airl_run_and_records_what_it_reads(name, airl_run, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(airl_run / "cache"))
    stage, out = stages()[name], airl_run / name
    run = train.Run(method=name, env="racecar-8", seed=1, out=out, profile="smoke",
                    config=PROFILE, airl_run=airl_run / "airl",
                    barrier_path=airl_run / "barrier.pt")  # fmt: skip
    result = train.train(run)
    rows = [json.loads(r) for r in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == PROFILE.cbfirl.iterations and result["method"] == name
    ckpt = load_run(out)
    assert ckpt["complete"] and "barrier" in ckpt
    assert ("filter" in ckpt["config"]) == stage.filter  # its record holds what it reads
    assert set(train.sections(name)) == set(stage.sections)


def _context(stage_name, folder):
    """A stage's context on the AIRL run: its agent, env, barrier, as train builds it."""
    data = load_or_generate(DataConfig(env="racecar-8", episodes=PROFILE.data_episodes))
    env = make_env("racecar-8", num_envs=4)
    agent = airl.make_agent(env, data, PROFILE.airl)
    restore_agent(agent, load_run(folder / "airl"))
    barrier = load_barrier(folder / "barrier.pt", env="racecar-8")[0]
    config = PROFILE.cbfirl.stage_airl(PROFILE.airl)
    return data, agent, StageContext(PROFILE, config, agent, env, barrier)


def test_a_layer_on_the_mean_is_the_filter_and_the_likelihood_goes_through_it(
    airl_run, monkeypatch
):
    monkeypatch.setenv("CBFIRL_CACHE", str(airl_run / "cache"))
    layered = 0
    for stage in stages().values():
        data, agent, context = _context(stage.name, airl_run)
        hooks = stage.hooks(context)
        if hooks.mean_layer is None:
            continue
        layered += 1
        policy = agent.policy
        policy.squashed = hooks.airl.policy == "squashed"
        policy.mean_layer = hooks.mean_layer
        x, obs = data.states[:2000], data.obs[:2000]
        with torch.no_grad():
            mu = policy.u_max * torch.tanh(policy.mean_net(policy.normalizer(obs)))
            mean = policy.distribution(obs, x).mean
        # the filtered mean is what the policy deployed behind the filter acts with
        flt = make_filter(context.env.system, context.barrier, context.config.filter)
        u, _ = flt(x, mu)
        assert torch.allclose(mean, u.to(mean.dtype), atol=1e-4)
        moved = (mean - mu).norm(dim=-1) > 1e-3
        assert 0 < moved.sum() < len(moved)  # the filter acts at some states, not at all
        # where it does not act, the layer is the identity; where it does, it blocks a
        # direction: the likelihood's gradient reaches the mean only through dF/du_ref
        for i, active in ((int(moved.nonzero()[0]), True), (int((~moved).nonzero()[0]), False)):
            jacobian = torch.autograd.functional.jacobian(
                lambda m, i=i, f=hooks.mean_layer, x=x: f(m[None], x[i : i + 1])[0], mu[i]
            )
            singular = torch.linalg.svdvals(jacobian)
            if active:
                assert singular.min() < 0.5
            else:
                assert torch.allclose(jacobian, torch.eye(len(mu[i])), atol=1e-5)
        action = mean[moved][:8] + 0.1
        with_layer = policy.log_prob(obs[moved][:8], action, x[moved][:8]).sum()
        without = policy.log_prob(obs[moved][:8], action).sum()
        grads = [torch.autograd.grad(lp, policy.log_std, retain_graph=True)[0]
                 for lp in (with_layer, without)]  # fmt: skip
        assert not torch.allclose(with_layer, without) and not torch.allclose(*grads)
    assert layered >= 1  # some registered stage takes its likelihood through a filter
