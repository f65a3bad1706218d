import dataclasses
import math
from dataclasses import replace

import pytest
import torch
from torch import nn

from cbfirl import airl
from cbfirl.advantages import discounted_returns, fit_linear, predict_linear
from cbfirl.cbf_loss import (
    AUTHORS_DISCRIMINATOR,
    AUTHORS_POLICY,
    AUTHORS_SCRIPTS,
    AUTHORS_TRPO,
    CBFIRLConfig,
)
from cbfirl.checkpoints import agent_state, load_policy, restore_agent, save_run
from cbfirl.data import DataConfig, load_or_generate
from cbfirl.envs import make_env
from cbfirl.nets import GaussianPolicy, Normalizer, mlp
from solvers.config import ConfigError


class _Linear(nn.Module):
    def __init__(self, weights):
        super().__init__()
        self.w = torch.tensor(weights)

    def forward(self, x):
        return x @ self.w[:, None]


def test_discriminator_logit_is_f_minus_log_pi():
    disc = airl.Discriminator(2, gamma=0.9, hidden=(4,))
    disc.g, disc.v = _Linear([1.0, 1.0]), _Linear([2.0, 0.0])  # g = s0 + s1, V = 2 s0
    s, s2 = torch.tensor([[1.0, 2.0]]), torch.tensor([[3.0, -1.0]])
    # f = g(s) + gamma V(s') - V(s) = 3 + 0.9 * 6 - 2 = 6.4
    assert disc.f(s, s2).item() == pytest.approx(6.4)
    assert disc.logit(s, s2, torch.tensor([0.4])).item() == pytest.approx(6.0)


def _agent(obs_dim=3, nu=2):
    torch.manual_seed(0)
    policy = GaussianPolicy(obs_dim, nu, u_max=torch.ones(nu), hidden=(8,))
    value = nn.Sequential(Normalizer(obs_dim), mlp([obs_dim, 8, 1]))
    disc = airl.Discriminator(obs_dim, gamma=0.99, hidden=(8,))
    return airl.Agent(
        policy=policy,
        value=value,
        disc=disc,
        policy_opt=torch.optim.Adam(policy.parameters(), lr=1e-2),
        value_opt=torch.optim.Adam(value.parameters(), lr=1e-2),
        disc_opt=torch.optim.Adam(disc.parameters(), lr=1e-2),
    )


def _batch(agent, log_pi_shift):
    obs = torch.randn(4, 8, 3)
    with torch.no_grad():
        actions, _ = agent.policy.sample(obs)
        log_pi = agent.policy.log_prob(obs, actions) + log_pi_shift
    adv = torch.randn(4, 8)
    return {"obs": obs, "actions": actions, "log_pi": log_pi, "adv": adv, "returns": adv}


@pytest.mark.parametrize("shift,updates", [(0.0, True), (-1.0, False)])
def test_kl_stop(shift, updates):
    agent = _agent()
    batch = _batch(agent, shift)
    before = [p.clone() for p in agent.policy.parameters()]
    config = airl.AIRLConfig(minibatch=8, ppo_epochs=3, target_kl=0.01, bc_coef=0.0)
    stats = airl.ppo_update(agent, batch, config, torch.Generator().manual_seed(0))
    changed = any(
        not torch.equal(a, b) for a, b in zip(before, agent.policy.parameters(), strict=True)
    )
    assert changed == updates
    if not updates:
        # log ratio 1 everywhere: the estimate (r - 1) - log r is e - 2, over the bound
        assert stats["kl"] == pytest.approx(math.e - 2, rel=1e-5)


def test_a_trpo_iteration_stays_inside_its_trust_region(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    data = load_or_generate(DataConfig(env="racecar-8", episodes=4, heldout_episodes=2))
    config = airl.AIRLConfig(
        generator="trpo", trpo_steps=2, steps_per_iteration=400, ppo_epochs=1, minibatch=200
    )

    def run():
        torch.manual_seed(0)
        env = make_env("racecar-8", num_envs=4)
        agent = airl.make_agent(env, data, config)
        gen = torch.Generator().manual_seed(1)
        return [airl.iterate(agent, env, data, config, gen) for _ in range(3)], agent

    rows, agent = run()
    assert all(0 <= r["kl"] <= config.trpo.max_kl for r in rows)
    assert any(r["trpo_step_fraction"] > 0 for r in rows)  # steps were taken
    again, other = run()
    assert rows == again  # same seeds, same run
    for p, q in zip(agent.policy.parameters(), other.policy.parameters(), strict=True):
        assert torch.equal(p, q)


def test_training_episodes_can_start_from_the_demonstrations_scenarios(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    data = load_or_generate(DataConfig(env="racecar-8", episodes=3, heldout_episodes=2))
    env = make_env("racecar-8", num_envs=16)
    agent = airl.make_agent(env, data, airl.AIRLConfig())
    pool = data.scenarios
    batch = airl.collect(env, agent.policy, torch.Generator().manual_seed(0), pool)
    starts = batch["states"][0]
    # every episode starts from one of the 3 scenarios, and so do its obstacles' paths
    assert all((pool == x).all(dim=1).any() for x in starts)
    fresh = airl.collect(env, agent.policy, torch.Generator().manual_seed(0))["states"][0]
    assert not any((pool == x).all(dim=1).any() for x in fresh)
    with pytest.raises(ConfigError, match="scenarios"):
        airl.AIRLConfig(scenarios="replayed")


def test_the_env_executes_what_the_filter_in_the_loop_returns(tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    data = load_or_generate(DataConfig(env="racecar-8", episodes=3, heldout_episodes=2))
    env = make_env("racecar-8", num_envs=8)
    agent = airl.make_agent(env, data, airl.AIRLConfig())
    seen = []

    def halve(x, a):  # a stand-in filter: it must see the env's state and the policy's action
        seen.append((x.clone(), a.clone()))
        return 0.5 * a

    batch = airl.collect(env, agent.policy, torch.Generator().manual_seed(0), executed=halve)
    assert len(seen) == env.horizon
    for t, (x, a) in enumerate(seen):
        assert torch.equal(x, batch["states"][t]) and torch.equal(a, batch["actions"][t])
    # the env stepped with the filtered inputs; the batch kept the policy's actions
    states, actions = batch["states"], batch["actions"]
    torch.testing.assert_close(env.system.step(states[:-1], 0.5 * actions[:-1]), states[1:])
    assert not torch.allclose(env.system.step(states[:-1], actions[:-1]), states[1:])


def test_per_step_advantages_are_centred_and_scaled_at_each_time_step():
    torch.manual_seed(0)
    adv = torch.randn(7, 50) * torch.arange(1.0, 8.0)[:, None] + torch.arange(7.0)[:, None]
    per_step = airl.normalised_advantages(adv, "per-step").reshape(7, 50)
    torch.testing.assert_close(per_step.mean(1), torch.zeros(7), atol=1e-6, rtol=0)
    torch.testing.assert_close(per_step.std(1, correction=0), torch.ones(7))
    overall = airl.normalised_advantages(adv, "global")
    torch.testing.assert_close(overall, (adv.flatten() - adv.mean()) / (adv.std() + 1e-8))
    assert not torch.allclose(overall, per_step.flatten())


@pytest.mark.parametrize(("line_search", "same"), [("fixed", True), ("redrawn", False)])
def test_the_line_search_redraws_the_objectives_noise_only_when_asked(line_search, same):
    policy = GaussianPolicy(3, 2, u_max=torch.ones(2), hidden=(4,))
    flat = {"obs": torch.randn(8, 3), "actions": torch.rand(8, 2) - 0.5}
    with torch.no_grad():
        flat["log_pi"] = policy.log_prob(flat["obs"], flat["actions"])
    config = airl.AIRLConfig(generator="trpo", line_search=line_search)

    def noisy(batch):  # a regulariser that samples, as the derivative loss does
        return policy.sample(batch["obs"])[0].sum()

    terms = airl._trpo_terms(policy, flat, torch.ones(8), config, None, None, noisy)
    dist = policy.distribution(flat["obs"])
    first, second = terms(dist)[1].item(), terms(dist)[1].item()
    assert (first == second) is same


def test_the_stage_overrides_airls_generator_settings():
    stage = CBFIRLConfig(entropy_coef=0.01, advantages="per-step", line_search="redrawn",
                         policy="gaussian")  # fmt: skip
    config = stage.stage_airl(airl.AIRLConfig())
    assert (config.entropy_coef, config.advantages) == (0.01, "per-step")
    assert (config.line_search, config.policy) == ("redrawn", "gaussian")
    assert CBFIRLConfig().stage_airl(airl.AIRLConfig()) == airl.AIRLConfig()
    with pytest.raises(ConfigError, match="policy"):
        CBFIRLConfig(policy="beta")
    with pytest.raises(ConfigError, match="advantages"):
        airl.AIRLConfig(advantages="local")


def test_the_states_line_search_keeps_the_losss_states_and_redraws_its_noise():
    policy = GaussianPolicy(3, 2, u_max=torch.ones(2), hidden=(4,))
    flat = {"obs": torch.randn(8, 3), "actions": torch.rand(8, 2) - 0.5,
            "states": torch.randn(8, 5)}
    with torch.no_grad():
        flat["log_pi"] = policy.log_prob(flat["obs"], flat["actions"])
    seen = []

    def regularizer(batch, drawn=False):  # the derivative loss's interface (cbf_loss)
        states = batch["states"] if drawn else regularizer.draw(batch)["states"]
        seen.append(states)
        return states.sum() + policy.sample(batch["obs"])[0].sum()  # states and noise

    regularizer.draw = lambda batch: {"states": batch["states"][torch.randint(len(batch["states"]),
                                                                                (3,))]}  # fmt: skip
    config = airl.AIRLConfig(generator="trpo", line_search="states")
    terms = airl._trpo_terms(policy, flat, torch.ones(8), config, None, None, regularizer)
    dist = policy.distribution(flat["obs"])
    first, second = terms(dist)[1].item(), terms(dist)[1].item()
    assert torch.equal(seen[0], seen[1]) and len(seen[0]) == 3  # one draw of 3 states
    assert first != second  # the action noise drawn anew at each evaluation
    redrawn = airl._trpo_terms(policy, flat, torch.ones(8),
                               airl.AIRLConfig(generator="trpo", line_search="redrawn"), None,
                               None, regularizer)  # fmt: skip
    redrawn(dist), redrawn(dist)
    assert not torch.equal(seen[2], seen[3])  # redrawn: new states at every evaluation


@pytest.mark.parametrize("ratio", ["sampling", "previous-step"])
def test_trpos_ratio_is_against_the_sampling_policy_or_each_steps_start(ratio, monkeypatch):
    agent = _agent()
    batch = _batch(agent, 0.0)
    seen, terms = [], airl._trpo_terms

    def spy(policy, flat, *rest):
        seen.append((flat["log_pi"].clone(), [p.detach().clone() for p in policy.parameters()]))
        return terms(policy, flat, *rest)

    monkeypatch.setattr(airl, "_trpo_terms", spy)
    config = airl.AIRLConfig(generator="trpo", trpo_steps=2, ppo_epochs=1, minibatch=32,
                             bc_coef=0.0, trpo_ratio=ratio)  # fmt: skip
    airl.trpo_update(agent, batch, config, torch.Generator().manual_seed(0))
    (first, _), (second, params) = seen
    flat_log_pi = batch["log_pi"].flatten(0, 1)
    torch.testing.assert_close(first, flat_log_pi)  # step 1 starts at the sampling policy
    if ratio == "sampling":
        assert torch.equal(second, flat_log_pi)
    else:  # step 2's: the log-probabilities under the policy that step 1 left
        with torch.no_grad():
            for p, q in zip(agent.policy.parameters(), params, strict=True):
                p.copy_(q)
            expected = agent.policy.log_prob(batch["obs"].flatten(0, 1), batch["actions"]
                                             .flatten(0, 1))  # fmt: skip
        torch.testing.assert_close(second, expected)
        assert not torch.allclose(second, flat_log_pi)


def test_the_state_reward_g_is_fs_state_term_alone():
    disc = airl.Discriminator(2, gamma=0.9, hidden=(4,))
    disc.g, disc.v = _Linear([1.0, 1.0]), _Linear([2.0, 0.0])  # g = s0 + s1, V = 2 s0
    s = torch.tensor([[1.0, 2.0]])
    assert disc.g_reward(s).item() == pytest.approx(3.0)  # f would add 0.9 V(s') - V(s)


@pytest.mark.parametrize("reward", ["f", "g"])
def test_the_generator_is_rewarded_by_g_or_f_as_configured(reward, tmp_path, monkeypatch):
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    data = load_or_generate(DataConfig(env="racecar-8", episodes=4, heldout_episodes=2))
    config = airl.AIRLConfig(steps_per_iteration=400, ppo_epochs=1, minibatch=200, disc_steps=1,
                             disc_warmup=0, generator_reward=reward)  # fmt: skip
    env = make_env("racecar-8", num_envs=4)
    agent = airl.make_agent(env, data, config)
    seen, collect, advantages = {}, airl.collect, airl.advantages
    monkeypatch.setattr(airl, "collect", lambda *a: seen.setdefault("batch", collect(*a)))
    monkeypatch.setattr(airl, "advantages",
                        lambda r, *a: advantages(seen.setdefault("rewards", r), *a))  # fmt: skip
    airl.iterate(agent, env, data, config, torch.Generator().manual_seed(1))
    batch = seen["batch"]
    with torch.no_grad():  # the discriminator the rewards came from (updated before them)
        g, f = agent.disc.g_reward(batch["obs"]), agent.disc.f(batch["obs"], batch["next_obs"])
    torch.testing.assert_close(seen["rewards"], g if reward == "g" else f)
    assert not torch.allclose(g, f)


def test_the_stage_overrides_the_authors_trpo_settings():
    config = CBFIRLConfig(**AUTHORS_TRPO, generator="trpo").stage_airl(airl.AIRLConfig())
    assert (config.trpo_ratio, config.line_search) == ("previous-step", "states")
    assert (config.gae_lambda, config.generator_reward, config.baseline) == (0.98, "g", "linear")
    assert (config.steps_per_iteration, config.train_horizon) == (10_000, 50)
    with pytest.raises(ConfigError, match="baseline"):  # garage's TRPO's, not PPO's
        CBFIRLConfig(baseline="linear").stage_airl(airl.AIRLConfig())
    with pytest.raises(ConfigError, match="gae_lambda"):
        CBFIRLConfig(gae_lambda=1.5)
    with pytest.raises(ConfigError, match="trpo_ratio"):
        airl.AIRLConfig(trpo_ratio="old")


def test_the_replay_keeps_the_last_n_paths_whole_iterations_then_the_oldests_last_episodes():
    paths, steps = 4, 3  # each iteration: 4 episodes of 3 steps, time-major (t * 4 + episode)

    def iteration(i):
        episode = torch.arange(steps * paths) % paths
        return {"obs": (i * 10 + episode).float()[:, None]}  # obs tells iteration and episode

    replay = [iteration(i) for i in range(5)]
    kept = airl._replayed(replay, airl.AIRLConfig(replay_paths=10), paths)
    seen = sorted({int(v) for item in kept for v in item["obs"][:, 0]})
    # 10 paths: iterations 4 and 3 whole (8), and episodes 2 and 3 of iteration 2
    assert seen == [22, 23, 30, 31, 32, 33, 40, 41, 42, 43]
    assert all(len(item["obs"]) % steps == 0 for item in kept)  # whole paths
    assert airl._replayed(replay, airl.AIRLConfig(), paths) == replay  # 5 iterations: all
    assert len(airl._replayed(replay, airl.AIRLConfig(replay_iterations=2), paths)) == 2


def test_the_stage_sets_the_discriminators_step_size_and_the_authors_level():
    agent = _agent()
    config = CBFIRLConfig(**AUTHORS_DISCRIMINATOR).stage_airl(airl.AIRLConfig())
    assert (config.disc_lr, config.disc_batch, config.disc_noise) == (1e-2, 32, 0.0)
    assert config.replay_paths == 2000
    airl.use_rates(agent, airl.AIRLConfig(disc_lr=5e-3))
    assert [g["lr"] for g in agent.disc_opt.param_groups] == [5e-3]
    with pytest.raises(ConfigError, match="replay_paths"):
        CBFIRLConfig(replay_paths=0)


def test_the_authors_scripts_set_the_stages_weight_entropy_epochs_and_step_size():
    base = airl.AIRLConfig()
    scripts = {"racecar-8": (1000.0, 0.01, 65, 0.001), "racecar-16": (7500.0, 0.001, 75, 0.01)}
    for env, (w, entropy, epochs, kl) in scripts.items():
        stage = CBFIRLConfig(**AUTHORS_SCRIPTS[env])
        config = stage.stage_airl(base)
        assert (stage.weight, stage.iterations) == (w, epochs)
        assert (config.entropy_coef, config.trpo.max_kl) == (entropy, kl)
        assert replace(config.trpo, max_kl=base.trpo.max_kl) == base.trpo  # only the KL bound
    assert CBFIRLConfig().stage_airl(base) is base
    with pytest.raises(ConfigError, match="max_kl"):
        CBFIRLConfig(max_kl=0.0)


def test_the_linear_baseline_predicts_with_the_last_fit_and_refits_on_the_returns(
    tmp_path, monkeypatch
):
    """garage's order: values from the fit of the batch before (0 at first), no bootstrap
    after the tail, then the fit on this batch's discounted returns."""
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    data = load_or_generate(DataConfig(env="racecar-8", episodes=4, heldout_episodes=2))
    config = airl.AIRLConfig(steps_per_iteration=400, minibatch=200, disc_steps=1,
                             disc_warmup=0, generator="trpo", baseline="linear")  # fmt: skip
    env = make_env("racecar-8", num_envs=4)
    agent = airl.make_agent(env, data, config)
    seen, batches, collect, gae = [], [], airl.collect, airl.advantages

    def spy(rewards, values, last, *rest):
        seen.append((rewards, values, last))
        return gae(rewards, values, last, *rest)

    monkeypatch.setattr(airl, "collect", lambda *a: batches.append(collect(*a)) or batches[-1])
    monkeypatch.setattr(airl, "advantages", spy)
    gen = torch.Generator().manual_seed(1)
    for _ in range(2):
        before = agent.baseline
        airl.iterate(agent, env, data, config, gen)
        rewards, values, last = seen[-1]
        obs = batches[-1]["obs"]
        torch.testing.assert_close(values, predict_linear(before, obs))
        assert not last.any()
        expected = fit_linear(obs, discounted_returns(rewards, config.gamma))
        torch.testing.assert_close(agent.baseline, expected)
    assert not values.eq(0).all()  # the second batch's values are the first fit's
    resumed = airl.make_agent(env, data, config)
    restore_agent(resumed, {**agent_state(agent), "env": "racecar-8"})
    assert torch.equal(resumed.baseline, agent.baseline)  # a checkpoint keeps the fit


def test_the_authors_policy_trains_on_their_raw_observation_and_acts_from_its_checkpoint(
    tmp_path, monkeypatch
):
    """2x32 on the raw absolute observation: no scaling in the policy, value or
    discriminator, and an AIRL run on that env variant acts again from its checkpoint."""
    monkeypatch.setenv("CBFIRL_CACHE", str(tmp_path))
    name = "racecar-8:observation=absolute"
    data = load_or_generate(DataConfig(env=name, episodes=4, heldout_episodes=2))
    assert data.obs.shape[1] == 36
    config = airl.AIRLConfig(**AUTHORS_POLICY, steps_per_iteration=200, ppo_epochs=1,
                             minibatch=100, bc_steps=5, disc_warmup=2)  # fmt: skip
    torch.manual_seed(0)
    env = make_env(name, num_envs=2)
    agent = airl.make_agent(env, data, config)
    for scale in (agent.policy.normalizer, agent.value[0], agent.disc.normalizer):
        assert torch.equal(scale.mean, torch.zeros(36)) and torch.equal(scale.std, torch.ones(36))
    widths = [m.out_features for m in agent.policy.mean_net if isinstance(m, nn.Linear)]
    assert widths == [32, 32, 2] and agent.policy.squashed is False
    ours = airl.make_agent(make_env("racecar-8"), load_or_generate(
        DataConfig(env="racecar-8", episodes=4, heldout_episodes=2)), airl.AIRLConfig())
    assert not torch.equal(ours.policy.normalizer.std, torch.ones_like(ours.policy.normalizer.std))
    row = airl.iterate(agent, env, data, config, torch.Generator().manual_seed(1))
    assert math.isfinite(row["policy_loss"])
    record = {"method": "airl", "env": name, "seed": 1, "profile": "smoke",
              "airl": dataclasses.asdict(config)}  # fmt: skip
    path = tmp_path / "run" / "checkpoint.pt"
    save_run(path, agent, config=record, stage_iteration=0,
             generator=torch.Generator().manual_seed(0), barrier=None, complete=True)  # fmt: skip
    policy, env_name = load_policy(path)
    obs = env.observe(env.state)
    assert env_name == name and policy.squashed is False
    torch.testing.assert_close(policy.act(obs), agent.policy.act(obs))
