r"""Our AIRL beside the field's standard library, at the same agent-step budget.

The reference stack is imitation's AIRL (``imitation.algorithms.adversarial.airl``) with
a Stable-Baselines3 PPO generator and imitation's shaped reward net, trained on our
batched env (:class:`BatchedVecEnv`, an SB3 ``VecEnv`` over :class:`cbfirl.envs.BatchedEnv`:
B episodes in one torch batch, not B single envs) and our demonstrations
(:func:`cbfirl.data.to_trajectories`). Ours is ``cbfirl.train``'s AIRL with ``--steps``.
Both are evaluated by our metrics on the same 100 episodes of evaluation seed 0 (mean
actions), and timed: CPU seconds per 1e5 agent-steps and wall seconds, on one thread.

imitation 1.0.1 pins gymnasium ~0.29 and SB3 ~2.2, so the stack lives in its own venv:

    make reference                                   # builds .venv-reference, smoke profile
    .venv-reference/bin/python -m studies.reference  # paper profile: 3e5 steps x 3 seeds

Outputs ``results/reference.{md,json}`` (``--out``): the table and the settings of both
stacks, written out.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from cbfirl.cli import Parser, check_choice, guarded, writable_folder
from cbfirl.data import DataConfig, load_or_generate, to_trajectories
from cbfirl.envs import GymEnv, make_env
from cbfirl.io import write_text_atomic
from cbfirl.rollout import evaluate_episodes
from cbfirl.train import PROFILES as TRAIN_PROFILES
from cbfirl.train import Run, train, with_steps
from solvers.config import UsageError

ROOT = Path(__file__).resolve().parents[1]
INSTALL = "make reference (builds .venv-reference with imitation 1.0.1 and SB3 2.2.1)"
"""The one command that sets up the reference stack."""


@dataclass(frozen=True)
class PeerConfig:
    """imitation's AIRL with SB3's PPO (imitation's AIRL example, sized to our batch)."""

    num_envs: int = 64
    """Episodes stepped as one batch by the vector env (ours steps 64 per iteration)."""
    n_steps: int = 100
    """PPO rollout steps per env per update: one episode (the horizon)."""
    batch_size: int = 800
    """PPO minibatch (ours: 800)."""
    n_epochs: int = 5
    """PPO epochs per update (imitation's example: 5)."""
    learning_rate: float = 5e-4
    """PPO learning rate (imitation's example)."""
    gamma: float = 0.99
    """Discount (ours: 0.99)."""
    ent_coef: float = 0.0
    """Entropy bonus (imitation's example: 0)."""
    clip_range: float = 0.1
    """PPO clip (imitation's example: 0.1)."""
    demo_batch_size: int = 2048
    """Expert transitions per discriminator batch (imitation's example)."""
    gen_replay_buffer_capacity: int = 512
    """Generator samples kept for the discriminator (imitation's example)."""
    n_disc_updates_per_round: int = 16
    """Discriminator updates per round (imitation's example)."""


@dataclass(frozen=True)
class ReferenceProfile:
    """Budget and seeds of one profile."""

    steps: int
    """Agent-steps of each run, both stacks."""
    seeds: int
    """Training seeds 1..seeds."""
    train_profile: str = "paper"
    """``cbfirl.train`` profile of our AIRL and of the demonstrations."""
    episodes: int = 100
    """Evaluation episodes (seed 0)."""
    peer: PeerConfig = PeerConfig()
    """The reference stack's settings."""
    out: str = "."
    """Default output folder."""


PROFILES = {
    "paper": ReferenceProfile(steps=307_200, seeds=3),
    "smoke": ReferenceProfile(
        steps=12_800,
        seeds=1,
        train_profile="smoke",
        episodes=20,
        out="runs/reference-smoke",
        peer=PeerConfig(demo_batch_size=600),  # its 12 demonstrations hold 1200 transitions
    ),  # fmt: skip
}
ENV = "racecar-8"


def _peer_modules():
    """imitation and SB3, or one line naming the command that installs them."""
    try:
        import imitation  # noqa: F401
        import stable_baselines3  # noqa: F401
    except ImportError:
        raise UsageError(f"the reference stack is not installed here: run {INSTALL}") from None


def batched_vec_env(env_name: str, num_envs: int, seed: int):
    """An SB3 ``VecEnv`` stepping ``num_envs`` episodes of ``env_name`` as one torch batch."""
    from stable_baselines3.common.vec_env import VecEnv

    class BatchedVecEnv(VecEnv):
        """SB3's autoreset: a finished batch returns the next episodes' first observations.

        Every episode runs to the horizon, so all end together; ``terminal_observation``
        and ``TimeLimit.truncated`` in each info, as SB3 expects.
        """

        def __init__(self) -> None:
            self.batched = make_env(env_name, num_envs=num_envs, seed=seed)
            obs_space, act_space = GymEnv.spaces(self.batched)
            super().__init__(num_envs, obs_space, act_space)
            self._actions = None

        def reset(self):
            return self.batched.reset().numpy()

        def step_async(self, actions):
            self._actions = torch.as_tensor(np.asarray(actions, dtype=np.float32))

        def step_wait(self):
            obs, reward, terminated, truncated, info = self.batched.step(self._actions)
            obs, done = obs.numpy(), (terminated | truncated).numpy()
            infos = [
                {"collision": bool(c), "success": bool(s)}
                for c, s in zip(info["collision"], info["success"], strict=True)
            ]
            if done.all():
                for i, item in enumerate(infos):
                    item["terminal_observation"] = obs[i]
                    item["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                obs = self.batched.reset().numpy()
            return obs, reward.numpy(), done, infos

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            if attr_name == "render_mode":
                return [None] * len(self._indices(indices))
            raise AttributeError(attr_name)

        def set_attr(self, attr_name, value, indices=None):
            raise AttributeError(attr_name)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            raise AttributeError(method_name)

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._indices(indices))

        def _indices(self, indices):
            return range(self.num_envs) if indices is None else np.atleast_1d(indices)

    return BatchedVecEnv()


def train_peer(data, config: PeerConfig, *, steps: int, seed: int, log: Path):
    """imitation's AIRL + SB3 PPO for ``steps`` agent-steps; returns the SB3 model.

    Its logs go to ``log`` only (imitation's CSV), not to the terminal.
    """
    from imitation.algorithms.adversarial.airl import AIRL
    from imitation.rewards.reward_nets import BasicShapedRewardNet
    from imitation.util import logger
    from imitation.util.networks import RunningNorm
    from stable_baselines3 import PPO

    venv = batched_vec_env(ENV, config.num_envs, seed=seed)
    learner = PPO(
        "MlpPolicy",
        venv,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        learning_rate=config.learning_rate,
        gamma=config.gamma,
        ent_coef=config.ent_coef,
        clip_range=config.clip_range,
        seed=seed,
        device="cpu",
        verbose=0,
    )
    reward_net = BasicShapedRewardNet(
        observation_space=venv.observation_space,
        action_space=venv.action_space,
        normalize_input_layer=RunningNorm,
    )
    trainer = AIRL(
        demonstrations=to_trajectories(data),
        demo_batch_size=config.demo_batch_size,
        gen_replay_buffer_capacity=config.gen_replay_buffer_capacity,
        n_disc_updates_per_round=config.n_disc_updates_per_round,
        venv=venv,
        gen_algo=learner,
        reward_net=reward_net,
        allow_variable_horizon=False,
        custom_logger=logger.configure(folder=str(log), format_strs=["csv"]),
    )
    trainer.train(steps)
    return learner


def evaluate_peer(model, *, episodes: int) -> dict:
    """Our metrics of an SB3 model's mean actions on evaluation seed 0."""

    def make(env):
        def policy(x: torch.Tensor) -> torch.Tensor:
            action, _ = model.predict(env.observe(x).numpy(), deterministic=True)
            return torch.as_tensor(action, dtype=torch.float32)

        return policy

    m, _ = evaluate_episodes(ENV, make, episodes=episodes, seed=0)
    return {"success_rate": m.success_rate, "collisions_per_episode": m.collisions_per_episode}


def run_seed(profile: ReferenceProfile, seed: int, work: Path) -> list[dict]:
    """Both stacks on one seed: their metrics and times."""
    torch.set_num_threads(1)
    budgets = TRAIN_PROFILES[profile.train_profile]
    data = load_or_generate(DataConfig(env=ENV, episodes=budgets.data_episodes))
    rows = []

    config = with_steps(budgets, "airl", ENV, profile.steps)
    run = Run(
        method="airl", env=ENV, seed=seed, out=work / f"ours-s{seed}",
        profile=profile.train_profile, config=config, eval_episodes=profile.episodes,
    )  # fmt: skip
    r = train(run, resume=False, progress=False)
    # the clock at the last iteration: warm start and training, not the evaluation
    *_, last = (run.out / "metrics.jsonl").read_text().splitlines()
    clock = json.loads(last)
    rows.append({"stack": "ours", "seed": seed, "agent_steps": r["agent_steps"],
                 "success_rate": r["success_rate"],
                 "collisions_per_episode": r["collisions_per_episode"],
                 "wall_seconds": clock["wall_seconds"],
                 "cpu_seconds": clock["cpu_seconds"]})  # fmt: skip

    torch.manual_seed(seed)
    t0, c0 = time.perf_counter(), time.process_time()
    model = train_peer(
        data, profile.peer, steps=profile.steps, seed=seed, log=work / f"peer-s{seed}"
    )
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rows.append({"stack": "imitation AIRL + SB3 PPO", "seed": seed,
                 "agent_steps": int(model.num_timesteps),
                 **evaluate_peer(model, episodes=profile.episodes),
                 "wall_seconds": wall, "cpu_seconds": cpu})  # fmt: skip
    return rows


def markdown(rows: list[dict], profile: ReferenceProfile, versions) -> str:
    """The table (mean over seeds) and both stacks' settings."""
    lines = ["# Our AIRL beside imitation's, same budget", ""]
    lines += [
        f"{ENV}, {profile.seeds} seed(s), one thread, runs one after the other; both "
        f"evaluated by our metrics on {profile.episodes} episodes of evaluation seed 0 "
        "(mean actions). Mean (std) over seeds.",
        "",
        "| stack | agent-steps | CPU s per 1e5 steps | wall s | success | collisions / episode |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for stack in dict.fromkeys(r["stack"] for r in rows):
        g = [r for r in rows if r["stack"] == stack]

        def ms(values, fmt):
            v = np.array(values, dtype=float)
            return f"{v.mean():{fmt}} ({v.std():{fmt}})" if len(v) > 1 else f"{v.mean():{fmt}}"

        cpu = ms([r["cpu_seconds"] / r["agent_steps"] * 1e5 for r in g], ".0f")
        wall, success, collisions = (
            ms([r[k] for r in g], fmt)
            for k, fmt in (
                ("wall_seconds", ".0f"), ("success_rate", ".2f"), ("collisions_per_episode", ".2f")
            )
        )  # fmt: skip
        lines.append(
            f"| {stack} | {g[0]['agent_steps']} | {cpu} | {wall} | {success} | {collisions} |"
        )
    ours = with_steps(TRAIN_PROFILES[profile.train_profile], "airl", ENV, profile.steps).airl
    lines += ["", "## Settings", ""]
    lines += [f"- ours: `cbfirl.train --method airl --steps {profile.steps}`, profile "
              f"`{profile.train_profile}`: `{json.dumps(asdict(ours))}`"]  # fmt: skip
    lines += [f"- imitation AIRL + SB3 PPO: `{json.dumps(asdict(profile.peer))}`"]
    lines += [f"- versions: `{json.dumps(versions)}`", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m studies.reference",
        description="Train our AIRL and imitation's AIRL (SB3 PPO generator) on racecar-8 "
        "at the same agent-step budget over seeds, evaluate both by our metrics and time "
        f"them; writes results/reference.{{md,json}}. Needs the reference stack: {INSTALL}.",
    )
    parser.add_argument("--profile", default="paper", help="paper (3e5 steps x 3 seeds) or smoke")
    parser.add_argument("--out", type=Path, default=None, help="folder for results/")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    check_choice(args.profile, tuple(PROFILES), "profile")
    _peer_modules()
    profile = PROFILES[args.profile]
    out = args.out if args.out is not None else ROOT / profile.out
    writable_folder(out, "--out")
    work = out / "runs" / "reference"
    rows = []
    t0 = time.perf_counter()
    for seed in range(1, profile.seeds + 1):
        rows += run_seed(profile, seed, work)
        print(f"seed {seed}: " + "; ".join(
            f"{r['stack']} success {r['success_rate']:.2f}, collisions "
            f"{r['collisions_per_episode']:.2f}, {r['cpu_seconds']:.0f} CPU s" for r in rows[-2:]
        ), file=sys.stderr)  # fmt: skip
    import imitation
    import stable_baselines3

    versions = {"imitation": imitation.__version__, "torch": torch.__version__,
                "stable_baselines3": stable_baselines3.__version__}  # fmt: skip
    meta = {"profile": args.profile, "study": asdict(profile), "peer": asdict(profile.peer),
            "versions": versions, "rows": rows, "wall_seconds": time.perf_counter() - t0,
            "cpus": os.cpu_count()}  # fmt: skip
    text = markdown(rows, profile, versions)
    write_text_atomic(out / "results/reference.json", json.dumps(meta, indent=1) + "\n")
    write_text_atomic(out / "results/reference.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
