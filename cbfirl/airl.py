"""Adversarial inverse RL (Fu et al. 2018) with a PPO or TRPO generator, on batched envs.

Discriminator (state-only reward g, shaping potential V; no terminal states here, since
episodes are only truncated, so V(s') is always used):

    f(s, s') = g(s) + gamma V(s') - V(s)
    D(s, a, s') = sigmoid(f(s, s') - log pi(a | s))
    L_D = BCE(D, 1) on expert transitions + BCE(D, 0) on policy transitions

Generator: PPO (clipped surrogate, GAE, value net, entropy bonus, a KL stop), or the
paper's TRPO (``generator = "trpo"``: :func:`trpo_update`), on the learned reward
r = f(s, s'), or on AIRL's r = f - log pi = log D - log(1 - D) with
``entropy_reward``; a behaviour-cloning warm start and a small behaviour-cloning term
keep it on the demonstrations' support while the discriminator learns (see the config).
``policy_regularizer`` adds a term to each PPO minibatch loss; CBFIRL passes
w * L_derivative there (:mod:`cbfirl.cbf_loss`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import nn

from cbfirl.advantages import (
    advantages,
    discounted_returns,
    fit_linear,
    normalised_advantages,
    predict_linear,
)
from cbfirl.data import Dataset
from cbfirl.envs import BatchedEnv, sample_episodes
from cbfirl.nets import GaussianPolicy, Normalizer, gradient_comparison, mlp
from cbfirl.trpo import TRPOConfig, trpo_step
from solvers.config import ConfigError, require

Generator = Literal["ppo", "trpo"]
"""The policy updates of AIRL and of the CBFIRL stage."""
Scenarios = Literal["fresh", "demonstrations"]
"""Where training episodes may start (``AIRLConfig.scenarios``)."""
Advantages = Literal["global", "per-step"]
"""How TRPO normalises its advantages: over the whole batch, or per time step (garage's)."""
LineSearch = Literal["fixed", "redrawn", "states"]
"""The random draws of TRPO's line search: fixed for the step, drawn anew (garage's
objective), or the states fixed and the action noise drawn anew (the authors' CBF term)."""
TRPORatio = Literal["sampling", "previous-step"]
"""What TRPO's surrogate ratio is taken against: the sampling policy, or the policy the
step starts from (the authors' stage: their old policy reset after every step)."""
GeneratorReward = Literal["f", "g"]
"""The generator's reward: AIRL's shaped f(s, s'), or the state reward g(s) alone."""
Baseline = Literal["network", "linear"]
"""GAE's baseline: the value network, or garage's linear feature baseline (the authors')."""
PolicyDistribution = Literal["squashed", "gaussian"]
"""The policy's distribution (:class:`cbfirl.nets.GaussianPolicy`): tanh-squashed into
the input box, or an unbounded Gaussian (garage's)."""


@dataclass(frozen=True)
class AIRLConfig:
    """Hyper-parameters of AIRL (defaults chosen on racecar-8, checked on racecar-16)."""

    iterations: int = 90
    """Policy iterations (one batch of full episodes each)."""
    steps_per_iteration: int = 6400
    """Agent-steps per iteration (episodes = steps / horizon)."""
    train_horizon: int | None = None
    """Steps of each training episode (None: the env's horizon, which evaluation keeps; the
    authors' stage: 50, train_trpo_cbf.py:142). The env's: training sees what is scored."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    policy_lr: float = 1e-4
    """Adam step size of the policy."""
    value_lr: float = 1e-3
    """Adam step size of the value net."""
    ppo_epochs: int = 10
    """Passes over each batch."""
    minibatch: int = 800
    """PPO minibatch size."""
    clip: float = 0.2
    """PPO ratio clip."""
    target_kl: float = 0.01
    """Stop an iteration's PPO epochs once the mean KL from the old policy exceeds this
    (the trust region of the paper's TRPO step, 0.01)."""
    entropy_coef: float = 1e-3
    """Entropy bonus (of the pre-squash Gaussian)."""
    max_grad_norm: float = 0.5
    """Gradient clipping of policy and value updates."""
    disc_lr: float = 3e-4
    """Adam step size of the discriminator."""
    disc_steps: int = 10
    """Discriminator minibatch updates per policy iteration (as in the paper's code)."""
    disc_noise: float = 0.2
    """Instance noise: std of Gaussian noise added to the discriminator's normalised
    inputs, which hides differences finer than the policy's own exploration jitter (an
    expert at rest at its goal against a stochastic policy jittering there)."""
    disc_warmup: int = 200
    """Discriminator updates before the first policy update, so its reward means something."""
    disc_batch: int = 512
    """Expert and policy transitions per discriminator update."""
    replay_iterations: int = 5
    """Policy samples of this many past iterations feed the discriminator."""
    replay_paths: int | None = None
    """The discriminator's replay as the last N sampled paths instead (the authors' stage:
    2 000, train_trpo_cbf.py:166-170); None: ``replay_iterations``' iterations."""
    policy_hidden: tuple[int, ...] = (64, 64)
    """Policy and value net hidden widths."""
    reward_hidden: tuple[int, ...] = (32, 32)
    """g and V hidden widths (2x32, as in the paper's code)."""
    entropy_reward: bool = False
    """Reward f - log pi (AIRL's log D - log(1 - D)) instead of the learned f alone. Off by
    default: with a squashed policy, -log pi pays for small actions (the tanh Jacobian),
    which drove the policy away from its goal (``docs/experiments.md``)."""
    bc_coef: float = 0.5
    """Weight of a behaviour-cloning term -log pi(a_E | s_E) in every PPO minibatch. It
    keeps the policy on the demonstrations' support while the discriminator's reward is
    uninformative; 0.5 is where the policy came to rest on its goal rather than around
    the success radius (validation episodes, ``docs/experiments.md``)."""
    bc_steps: int = 500
    """Behaviour-cloning warm start of the policy mean (0 for pure AIRL)."""
    generator: Generator = "ppo"
    """The policy update: ``ppo`` (clipped surrogate, Adam, the KL stop) or ``trpo`` (the
    paper's: a natural-gradient step in a hard KL bound, :mod:`cbfirl.trpo`). PPO: it
    trained our AIRL to the success the paper reports (``docs/experiments.md``)."""
    trpo: TRPOConfig = field(default_factory=TRPOConfig)
    """The TRPO step, with ``generator = "trpo"`` (garage's defaults, as the paper ran)."""
    trpo_steps: int = 1
    """TRPO steps per iteration, each from the current policy, with ``generator = "trpo"``
    (one, as garage's AIRL; the authors' CBFIRL stage took 10)."""
    scenarios: Scenarios = "fresh"
    """Where training episodes start: ``fresh`` (drawn anew from the env, as evaluation's)
    or ``demonstrations`` (drawn from the demonstrations' own, whose obstacles then replay
    their recorded paths: the paper's code, trained and tested on one pool). Fresh: a
    policy should not be scored on the episodes it trained on."""
    advantages: Advantages = "global"
    """TRPO's advantage normalisation: ``global`` ((A - mean) / std over the batch) or
    ``per-step`` (over the episodes at each time step, garage's ``center_adv``, the
    paper's code). Global: one scale for the whole batch, as PPO's minibatches have."""
    line_search: LineSearch = "fixed"
    """TRPO's line search: ``fixed`` (the objective's random draws, such as the derivative
    loss's sampled actions, the same at every trial step), ``redrawn`` (new ones at each
    evaluation) or ``states`` (the derivative loss's states drawn once for the step, before,
    for the gradient and at every backtrack, its action noise anew: the authors' code,
    irl_npo_comb.py:317-323, 629-631; conjugate_gradient_optimizer.py:488-519). Fixed: the
    search then compares like with like."""
    trpo_ratio: TRPORatio = "sampling"
    """TRPO's surrogate ratio pi / pi_old against ``sampling`` (the policy that sampled the
    batch, for every step) or ``previous-step`` (the policy each step starts from: the
    authors' stage resets its old policy after each of its 10 steps, irl_npo_comb.py:356,
    486). Sampling: every step then weighs the batch's advantages as sampled."""
    baseline: Baseline = "network"
    """GAE's baseline, with ``generator = "trpo"``: ``network`` (the value net, bootstrapped
    at the horizon) or ``linear`` (garage's ridge fit on the observations and the time,
    fitted on the batch before, no bootstrap: the authors', train_trpo_cbf.py:216;
    :mod:`cbfirl.advantages`). Network: it fits our 100-step episodes' returns closely."""
    generator_reward: GeneratorReward = "f"
    """The generator's reward: ``f`` (f(s, s') = g(s) + gamma V(s') - V(s)) or ``g`` (the
    state reward g(s) alone, the authors' airl_state.py:28, 238-243). f: AIRL's shaped
    reward, whose potential term is the one that recovers the expert's reward."""
    policy: PolicyDistribution = "squashed"
    """The policy's distribution: ``squashed`` (u_max tanh(z), inside the input box) or
    ``gaussian`` (unbounded, around the same mean action, the paper's code; the env clips
    inputs outside the box). Squashed: its log-probabilities are those of what the robot
    executes."""
    normalise: bool = True
    """The policy's, value's and discriminator's inputs scaled by the demonstrations' mean
    and std (ours: the features' scales differ by orders) or raw (the authors',
    train_trpo_cbf.py:160-162)."""

    def __post_init__(self) -> None:
        require(self, positive=(
            "iterations", "steps_per_iteration", "policy_lr", "value_lr", "ppo_epochs",
            "minibatch", "clip", "target_kl", "max_grad_norm", "disc_lr", "disc_batch",
            "replay_iterations", "policy_hidden", "reward_hidden",
        ), nonnegative=("entropy_coef", "disc_steps", "disc_noise", "disc_warmup", "bc_coef"),
            fraction=("gamma", "gae_lambda"))  # fmt: skip
        require(self, nonnegative=("bc_steps",), positive=("trpo_steps",))
        if self.train_horizon is not None and self.train_horizon < 1:
            raise ConfigError("train_horizon", f"must be positive, got {self.train_horizon}")
        if self.replay_paths is not None and self.replay_paths < 1:
            raise ConfigError("replay_paths", f"must be positive, got {self.replay_paths}")
        if self.baseline == "linear" and self.generator != "trpo":
            raise ConfigError("baseline", "linear is garage's TRPO's baseline; set generator trpo")


class Discriminator(nn.Module):
    """AIRL's f(s, s') = g(s) + gamma V(s') - V(s) on normalised observations."""

    def __init__(self, obs_dim: int, *, gamma: float, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.normalizer = Normalizer(obs_dim)
        self.g = mlp([obs_dim, *hidden, 1], nn.ReLU)
        self.v = mlp([obs_dim, *hidden, 1], nn.ReLU)
        self.gamma = gamma

    def f(self, obs: torch.Tensor, next_obs: torch.Tensor, noise: float = 0.0) -> torch.Tensor:
        """Shaped reward f(s, s') [B]; ``noise`` adds instance noise to the inputs."""
        s, s2 = self.normalizer(obs), self.normalizer(next_obs)
        if noise > 0:
            s, s2 = s + noise * torch.randn_like(s), s2 + noise * torch.randn_like(s2)
        return (self.g(s) + self.gamma * self.v(s2) - self.v(s)).squeeze(-1)

    def g_reward(self, obs: torch.Tensor) -> torch.Tensor:
        """The state reward g(s) [B] alone (``AIRLConfig.generator_reward = "g"``)."""
        return self.g(self.normalizer(obs)).squeeze(-1)

    def logit(self, obs, next_obs, log_pi, noise: float = 0.0) -> torch.Tensor:
        """Discriminator logit f(s, s') - log pi(a | s)."""
        return self.f(obs, next_obs, noise) - log_pi


@dataclass
class Agent:
    """Everything AIRL trains, with its optimisers (what a checkpoint holds)."""

    policy: GaussianPolicy
    value: nn.Module
    disc: Discriminator
    policy_opt: torch.optim.Optimizer
    value_opt: torch.optim.Optimizer
    disc_opt: torch.optim.Optimizer
    iteration: int = 0
    replay: list[dict] = field(default_factory=list)
    baseline: torch.Tensor | None = None
    """The linear baseline's coefficients (``AIRLConfig.baseline = "linear"``), once fitted."""


def make_agent(env: BatchedEnv, data: Dataset, config: AIRLConfig) -> Agent:
    """Fresh networks sized for ``env``, observations scaled by the demonstrations."""
    obs_dim, nu = env.obs_dim, env.system.nu
    policy = GaussianPolicy(
        obs_dim,
        nu,
        u_max=env.system.u_max,
        hidden=config.policy_hidden,
        squashed=config.policy == "squashed",
    )
    value = nn.Sequential(Normalizer(obs_dim), mlp([obs_dim, *config.policy_hidden, 1]))
    disc = Discriminator(obs_dim, gamma=config.gamma, hidden=config.reward_hidden)
    if config.normalise:
        for scale in (policy.normalizer, value[0], disc.normalizer):
            scale.fit(data.obs)
    return Agent(
        policy=policy,
        value=value,
        disc=disc,
        policy_opt=torch.optim.Adam(policy.parameters(), lr=config.policy_lr),
        value_opt=torch.optim.Adam(value.parameters(), lr=config.value_lr),
        disc_opt=torch.optim.Adam(disc.parameters(), lr=config.disc_lr),
    )


def behaviour_cloning(agent: Agent, data: Dataset, config: AIRLConfig, gen: torch.Generator):
    """Warm start: maximise log pi(a_E | s_E) on demonstrations for ``bc_steps`` steps."""
    opt = torch.optim.Adam(agent.policy.parameters(), lr=1e-3)
    for _ in range(config.bc_steps):
        i = torch.randint(data.obs.shape[0], (config.minibatch,), generator=gen)
        loss = -agent.policy.log_prob(data.obs[i], data.actions[i]).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


@torch.no_grad()
def collect(
    env: BatchedEnv,
    policy: GaussianPolicy,
    gen: torch.Generator,
    scenarios: torch.Tensor | None = None,
    executed: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
) -> dict:
    """One batch of full episodes with the stochastic policy, as [T, B, ...] tensors.

    ``scenarios`` [E, nx]: the episodes start from these, drawn with replacement.
    ``executed(x, a)``: the input the env executes for the policy's action ``a`` at full
    state ``x`` (a safety filter in the loop, part of the environment the policy learns
    in); the batch keeps the policy's own actions, whose log-probabilities PPO and the
    discriminator use.
    """
    if scenarios is None:
        x0 = sample_episodes(env.system, env.setting, env.num_envs, gen)
    else:
        x0 = scenarios[torch.randint(scenarios.shape[0], (env.num_envs,), generator=gen)]
    obs = env.reset(state=x0)
    keys = ("obs", "actions", "log_pi", "next_obs", "states")
    out: dict[str, list] = {k: [] for k in keys}
    success = torch.zeros(env.num_envs, dtype=torch.bool)
    collided = torch.zeros(env.num_envs, dtype=torch.bool)
    for _ in range(env.horizon):
        action, log_pi = policy.sample(obs, states=env.state)
        out["states"].append(env.state)
        u = action if executed is None else executed(env.state, action)
        next_obs, _, _, _, info = env.step(u)
        for k, v in zip(keys[:4], (obs, action, log_pi, next_obs), strict=True):
            out[k].append(v)
        success |= info["success"]
        collided |= info["collision"]
        obs = next_obs
    batch = {k: torch.stack(v) for k, v in out.items()}
    # each step's recorded next state, and which steps end their path (the authors' look-ahead)
    batch["next_states"] = torch.cat([batch["states"][1:], env.state[None]])
    batch["last"] = torch.zeros(batch["states"].shape[:2], dtype=torch.bool)
    batch["last"][-1] = True
    batch["success_rate"] = success.float().mean().item()
    batch["collision_rate"] = collided.float().mean().item()
    return batch


def _replayed(replay: list[dict], config: AIRLConfig, paths: int) -> list[dict]:
    """The replay kept: the last ``replay_iterations`` iterations, or ``replay_paths`` paths.

    ``paths``: the episodes of each iteration's batch, whose transitions lie time-major
    (index t * paths + episode), so the oldest iteration kept keeps its last episodes.
    """
    if config.replay_paths is None:
        return replay[-config.replay_iterations :]
    kept, left = [], config.replay_paths
    for item in reversed(replay):
        if left <= 0:
            break
        if left < paths:  # part of the oldest iteration kept: its last ``left`` episodes
            episode = torch.arange(len(item["obs"])) % paths
            item = {k: v[episode >= paths - left] for k, v in item.items()}
        kept.append(item)
        left -= paths
    return kept[::-1]


def use_rates(agent: Agent, config: AIRLConfig) -> None:
    """Set the discriminator's step size to ``config``'s (a stage's may differ from AIRL's)."""
    for group in agent.disc_opt.param_groups:
        group["lr"] = config.disc_lr


def update_discriminator(
    agent: Agent, data: Dataset, config: AIRLConfig, gen: torch.Generator, steps: int
):
    """``steps`` BCE updates on expert against replayed policy transitions."""
    # the states only where a layer on the mean action needs them (iterate keeps them)
    pol = {k: torch.cat([b[k] for b in agent.replay]) for k in agent.replay[-1]}
    bce = nn.functional.binary_cross_entropy_with_logits
    accuracy = 0.0
    for _ in range(steps):
        i = torch.randint(data.obs.shape[0], (config.disc_batch,), generator=gen)
        j = torch.randint(pol["obs"].shape[0], (config.disc_batch,), generator=gen)
        states = pol["states"][j] if "states" in pol else None
        with torch.no_grad():
            lp_e = agent.policy.log_prob(data.obs[i], data.actions[i], data.states[i])
            lp_p = agent.policy.log_prob(pol["obs"][j], pol["actions"][j], states)
        expert = agent.disc.logit(data.obs[i], data.next_obs[i], lp_e, config.disc_noise)
        fake = agent.disc.logit(pol["obs"][j], pol["next_obs"][j], lp_p, config.disc_noise)
        loss = bce(expert, torch.ones_like(expert)) + bce(fake, torch.zeros_like(fake))
        agent.disc_opt.zero_grad()
        loss.backward()
        agent.disc_opt.step()
        accuracy = 0.5 * ((expert > 0).float().mean() + (fake < 0).float().mean()).item()
    return accuracy


def ppo_update(
    agent: Agent,
    batch: dict,
    config: AIRLConfig,
    gen: torch.Generator,
    policy_regularizer: Callable[[dict], torch.Tensor] | None = None,
    data: Dataset | None = None,
) -> dict:
    """PPO epochs on the batch; ``policy_regularizer`` adds to every minibatch loss.

    With a regulariser, the stats say whether it was active: the means over minibatches
    of its ``diagnostics`` (prefixed ``derivative_``), and, on the first minibatch,
    ``regularizer_grad_ratio`` = |grad reg| / |grad policy loss| and their cosine
    ``regularizer_grad_cosine``, on the policy's parameters.
    """
    flat = {k: v.flatten(0, 1) for k, v in batch.items() if isinstance(v, torch.Tensor)}
    n = flat["obs"].shape[0]
    stats = {"policy_loss": 0.0, "regularizer": 0.0, "kl": 0.0}
    diagnostics: dict[str, list[float]] = {}
    for _ in range(config.ppo_epochs):
        with torch.no_grad():
            log_pi = agent.policy.log_prob(flat["obs"], flat["actions"], flat.get("states"))
            log_ratio = log_pi - flat["log_pi"]
            stats["kl"] = ((log_ratio.exp() - 1) - log_ratio).mean().item()
        if stats["kl"] > config.target_kl:
            break
        for idx in torch.randperm(n, generator=gen).split(config.minibatch):
            mb = {k: v[idx] for k, v in flat.items()}
            log_pi = agent.policy.log_prob(mb["obs"], mb["actions"], mb.get("states"))
            ratio = (log_pi - mb["log_pi"]).exp()
            adv = (mb["adv"] - mb["adv"].mean()) / (mb["adv"].std() + 1e-8)
            surrogate = torch.min(ratio * adv, ratio.clamp(1 - config.clip, 1 + config.clip) * adv)
            value_loss = (agent.value(mb["obs"]).squeeze(-1) - mb["returns"]).square().mean()
            entropy = agent.policy.distribution(mb["obs"]).entropy().sum(-1).mean()
            loss = -surrogate.mean() - config.entropy_coef * entropy
            if config.bc_coef > 0 and data is not None:
                e = torch.randint(data.obs.shape[0], (config.minibatch,), generator=gen)
                loss = (
                    loss
                    - config.bc_coef
                    * agent.policy.log_prob(data.obs[e], data.actions[e], data.states[e]).mean()
                )
            reg = policy_regularizer(mb) if policy_regularizer is not None else None
            if reg is not None:
                for k, v in getattr(policy_regularizer, "diagnostics", {}).items():
                    diagnostics.setdefault(f"derivative_{k}", []).append(v)
                if "regularizer_grad_ratio" not in stats:
                    stats |= gradient_comparison(agent.policy, reg, loss)
                loss = loss + reg
                stats["regularizer"] = reg.item()
            agent.policy_opt.zero_grad()
            agent.value_opt.zero_grad()
            (loss + value_loss).backward()
            nn.utils.clip_grad_norm_(agent.policy.parameters(), config.max_grad_norm)
            nn.utils.clip_grad_norm_(agent.value.parameters(), config.max_grad_norm)
            agent.policy_opt.step()
            agent.value_opt.step()
            stats["policy_loss"] = loss.item()
            stats["value_loss"] = value_loss.item()
    return stats | {k: sum(v) / len(v) for k, v in diagnostics.items()}


def trpo_update(
    agent: Agent,
    batch: dict,
    config: AIRLConfig,
    gen: torch.Generator,
    policy_regularizer: Callable[[dict], torch.Tensor] | None = None,
    data: Dataset | None = None,
) -> dict:
    """The value net as in :func:`ppo_update`, then ``trpo_steps`` TRPO steps of the policy.

    Each step minimises -mean(ratio A) - entropy bonus (+ behaviour cloning, + the
    regulariser on the whole batch) inside the KL bound around the policy it starts from.
    The random draws inside the objective (the regulariser's sampled actions, the
    behaviour-cloning rows) are fixed for the step, so its line search compares like with
    like: torch's generator is set back to the step's state before every evaluation.
    """
    flat = {k: v.flatten(0, 1) for k, v in batch.items() if isinstance(v, torch.Tensor)}
    if config.baseline == "linear":  # fitted after the batch's advantages, as garage's
        agent.baseline = fit_linear(batch["obs"], batch["discounted"])
        value_loss = (predict_linear(agent.baseline, batch["obs"]) - batch["discounted"]).square()
        value_loss = value_loss.mean()
    else:
        value_loss = _fit_value(agent, flat, config, gen)
    adv = normalised_advantages(batch["adv"], config.advantages)
    stats: dict = {"regularizer": 0.0}
    diagnostics: dict[str, list[float]] = {}
    for _ in range(config.trpo_steps):
        expert = None
        if config.bc_coef > 0 and data is not None:
            expert = torch.randint(data.obs.shape[0], (config.minibatch,), generator=gen)
        start = agent.policy.distribution(flat["obs"], flat.get("states"))
        old = flat["log_pi"]  # the sampling policy's; or the step's start's (the authors')
        if config.trpo_ratio == "previous-step":
            old = agent.policy.log_prob_under(start, flat["actions"]).detach()
        terms = _trpo_terms(agent.policy, {**flat, "log_pi": old}, adv, config, data, expert,
                            policy_regularizer)  # fmt: skip
        loss_before = None
        if policy_regularizer is not None:
            policy_loss, reg = terms(start)
            loss_before = policy_loss + reg
            stats["regularizer"] = reg.item()
            for k, v in getattr(policy_regularizer, "diagnostics", {}).items():
                diagnostics.setdefault(f"derivative_{k}", []).append(v)
            if "regularizer_grad_ratio" not in stats:
                stats |= gradient_comparison(agent.policy, reg, policy_loss)
        step = trpo_step(
            agent.policy,
            lambda dist, terms=terms: sum(terms(dist)),
            lambda: agent.policy.distribution(flat["obs"], flat.get("states")),
            config.trpo,
            start=start,
            loss_before=loss_before,
        )
        stats |= {"policy_loss": step["loss_after"], "kl": step["kl"]}
        stats["trpo_step_fraction"] = step["step_fraction"]
    stats["value_loss"] = value_loss.item()
    return stats | {k: sum(v) / len(v) for k, v in diagnostics.items()}


def _fit_value(agent: Agent, flat: dict, config: AIRLConfig, gen: torch.Generator):
    """The value net's minibatch epochs on the returns (TRPO's); the last loss."""
    value_loss = torch.zeros(())
    for _ in range(config.ppo_epochs):
        for idx in torch.randperm(flat["obs"].shape[0], generator=gen).split(config.minibatch):
            value_loss = (agent.value(flat["obs"][idx]).squeeze(-1) - flat["returns"][idx]).square()
            value_loss = value_loss.mean()
            agent.value_opt.zero_grad()
            value_loss.backward()
            nn.utils.clip_grad_norm_(agent.value.parameters(), config.max_grad_norm)
            agent.value_opt.step()
    return value_loss


def _trpo_terms(policy, flat, adv, config, data, expert, policy_regularizer):
    """The TRPO objective's two parts given the policy's Gaussian over the batch: a function.

    It returns (policy loss, regulariser or 0). With a ``fixed`` line search it draws the
    same random numbers at every call (torch's generator set back to its state when the
    function was made); ``redrawn``, new ones each time; ``states``, the regulariser's
    states once (its ``draw``) and its other draws anew. ``flat["log_pi"]``: the
    log-probabilities the surrogate ratio is taken against.
    """
    draws = torch.get_rng_state()
    drawn = None  # ``states``: the regulariser's states, drawn once for the step
    if config.line_search == "states" and hasattr(policy_regularizer, "draw"):
        drawn = {**flat, **policy_regularizer.draw(flat)}

    def terms(dist: torch.distributions.Normal) -> tuple[torch.Tensor, torch.Tensor]:
        if config.line_search == "fixed":
            torch.set_rng_state(draws)
        ratio = (policy.log_prob_under(dist, flat["actions"]) - flat["log_pi"]).exp()
        loss = -(ratio * adv).mean() - config.entropy_coef * dist.entropy().sum(-1).mean()
        if expert is not None:
            loss = (
                loss
                - config.bc_coef
                * policy.log_prob(
                    data.obs[expert], data.actions[expert], data.states[expert]
                ).mean()
            )
        if policy_regularizer is None:
            reg = loss.new_zeros(())
        else:
            reg = policy_regularizer(flat) if drawn is None else policy_regularizer(drawn, True)
        return loss, reg

    return terms


def iterate(
    agent: Agent,
    env: BatchedEnv,
    data: Dataset,
    config: AIRLConfig,
    gen: torch.Generator,
    policy_regularizer: Callable[[dict], torch.Tensor] | None = None,
    executed: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
) -> dict:
    """One AIRL iteration: collect, update D, reward, GAE, PPO. Returns its metrics.

    ``executed``: a filter between the policy and the env (:func:`collect`).
    """
    pool = data.scenarios if config.scenarios == "demonstrations" else None
    batch = collect(env, agent.policy, gen, pool, executed)
    # the states only where the policy's likelihood reads them (kept in checkpoints)
    replayed = ("obs", "actions", "next_obs", *(("states",) if agent.policy.mean_layer else ()))
    agent.replay = [
        *agent.replay,
        {k: batch[k].flatten(0, 1) for k in replayed},
    ]
    agent.replay = _replayed(agent.replay, config, batch["obs"].shape[1])
    steps = config.disc_steps + (config.disc_warmup if agent.iteration == 0 else 0)
    disc_accuracy = update_discriminator(agent, data, config, gen, steps)
    with torch.no_grad():
        if config.generator_reward == "g":
            rewards = agent.disc.g_reward(batch["obs"])
        else:
            rewards = agent.disc.f(batch["obs"], batch["next_obs"])
        if config.entropy_reward:
            rewards = rewards - batch["log_pi"]
        if config.baseline == "linear":  # the last batch's fit; no bootstrap after the tail
            values = predict_linear(agent.baseline, batch["obs"])
            last = torch.zeros_like(values[0])
            batch["discounted"] = discounted_returns(rewards, config.gamma)
        else:
            values = agent.value(batch["obs"]).squeeze(-1)
            last = agent.value(batch["next_obs"][-1]).squeeze(-1)
    batch["adv"], batch["returns"] = advantages(
        rewards, values, last, config.gamma, config.gae_lambda
    )
    update = trpo_update if config.generator == "trpo" else ppo_update
    stats = update(agent, batch, config, gen, policy_regularizer, data)
    agent.iteration += 1
    return {
        "iteration": agent.iteration,
        "success_rate": batch["success_rate"],
        "collision_rate": batch["collision_rate"],
        "disc_accuracy": disc_accuracy,
        "reward": rewards.mean().item(),
        **stats,
    }
