r"""Train AIRL or CBFIRL on one env and seed, with checkpoints, metrics and resumption.

    python -m cbfirl.train --method airl --env racecar-8 --seed 1 --out runs/airl-r8-s1
    python -m cbfirl.train --method cbfirl --env racecar-8 --seed 1 --out runs/cbfirl-r8-s1 \\
        --airl runs/airl-r8-s1

CBFIRL starts from an AIRL checkpoint (``--airl``; without it, AIRL is trained first into
``OUT/airl``) and trains the barrier on the env's cached state sets. Every iteration
appends a row to ``OUT/metrics.jsonl`` (and to TensorBoard event files in OUT when
tensorboard is installed); ``OUT/checkpoint.pt`` (written atomically every
10 iterations and at the end) holds the networks, optimisers, random states, config,
seed and package versions, so ``--resume`` continues exactly where a run stopped. The
final policy is evaluated on 100 episodes of evaluation seed 0 (``OUT/eval.json``, with
every episode's outcome).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from tqdm import tqdm

from cbfirl import airl, cbfirl
from cbfirl.barrier import Barrier, BarrierConfig, barrier_of_env, satisfaction
from cbfirl.cli import UsageError, barrier_for, check_env, guarded
from cbfirl.data import DataConfig, load_or_generate, save_atomic, write_text_atomic
from cbfirl.envs import ENV_NAMES, make_env
from cbfirl.nets import GaussianPolicy

METHODS = ("airl", "cbfirl")
TRAIN_SEED_OFFSET = 10_000
"""Training episodes are drawn from seed + this, so they never repeat evaluation seeds."""


@dataclass(frozen=True)
class Profile:
    """Budgets of one training profile."""

    airl: airl.AIRLConfig = field(default_factory=airl.AIRLConfig)
    cbfirl: cbfirl.CBFIRLConfig = field(default_factory=cbfirl.CBFIRLConfig)
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    data_episodes: int = DataConfig.episodes


PROFILES = {
    "paper": Profile(),
    "smoke": Profile(
        airl=airl.AIRLConfig(
            iterations=3, steps_per_iteration=800, bc_steps=20, disc_warmup=10, ppo_epochs=2
        ),
        cbfirl=cbfirl.CBFIRLConfig(iterations=2),
        barrier=BarrierConfig(steps=100),
        data_episodes=12,
    ),
}


def versions() -> dict:
    """Versions of the packages a result depends on."""
    import casadi
    import numpy

    return {
        "torch": str(torch.__version__),
        "numpy": numpy.__version__,
        "casadi": casadi.__version__,
        "python": sys.version.split()[0],
    }


def load_checkpoint(path: Path) -> dict:
    """A training checkpoint (a file, or a run folder holding checkpoint.pt)."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.exists():
        raise UsageError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, weights_only=True)
    except Exception as e:  # truncated or foreign files raise many kinds
        raise UsageError(f"corrupt checkpoint {path} ({type(e).__name__})") from e
    if not isinstance(ckpt, dict) or ckpt.get("kind") != "policy":
        raise UsageError(f"{path} is not a training checkpoint")
    return ckpt


def load_policy(path: Path) -> tuple[GaussianPolicy, str]:
    """The policy of a checkpoint and its env name."""
    ckpt = load_checkpoint(path)
    env = make_env(ckpt["env"])
    hidden = tuple(ckpt["config"]["airl"]["policy_hidden"])
    policy = GaussianPolicy(env.obs_dim, env.system.nu, u_max=env.system.u_max, hidden=hidden)
    policy.load_state_dict(ckpt["policy"])
    return policy.eval(), ckpt["env"]


def _state(agent: airl.Agent) -> dict:
    return {
        "policy": agent.policy.state_dict(),
        "value": agent.value.state_dict(),
        "disc": agent.disc.state_dict(),
        "policy_opt": agent.policy_opt.state_dict(),
        "value_opt": agent.value_opt.state_dict(),
        "disc_opt": agent.disc_opt.state_dict(),
        "iteration": agent.iteration,
        "replay": agent.replay,
    }


def _restore(agent: airl.Agent, ckpt: dict, *, optimisers: bool = True) -> None:
    agent.policy.load_state_dict(ckpt["policy"])
    agent.value.load_state_dict(ckpt["value"])
    agent.disc.load_state_dict(ckpt["disc"])
    if optimisers:
        agent.policy_opt.load_state_dict(ckpt["policy_opt"])
        agent.value_opt.load_state_dict(ckpt["value_opt"])
        agent.disc_opt.load_state_dict(ckpt["disc_opt"])
    agent.replay = list(ckpt["replay"])


def train(
    method: str,
    env_name: str,
    seed: int,
    out: Path,
    *,
    profile: str = "paper",
    resume: bool = False,
    airl_run: Path | None = None,
    progress: bool = False,
    checkpoint_every: int = 10,
    cbfirl_config: cbfirl.CBFIRLConfig | None = None,
    barrier_path: Path | None = None,
    eval_episodes: int = 100,
    eval_seed: int = 0,
) -> dict:
    """Train one run; returns its final evaluation (see the module docstring).

    ``cbfirl_config`` overrides the profile's CBFIRL stage (w and lambda sweeps);
    ``barrier_path`` gives CBFIRL a trained barrier checkpoint instead of training one.
    The final policy is evaluated on ``eval_episodes`` episodes of ``eval_seed``.
    """
    from cbfirl.evaluate import evaluate_episodes, observing

    prof = PROFILES[profile]
    if cbfirl_config is not None:
        prof = replace(prof, cbfirl=cbfirl_config)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(TRAIN_SEED_OFFSET + seed)
    data = load_or_generate(DataConfig(env=env_name, episodes=prof.data_episodes))
    horizon = make_env(env_name).horizon
    env = make_env(env_name, num_envs=max(1, prof.airl.steps_per_iteration // horizon))
    agent = airl.make_agent(env, data, prof.airl)
    config = {
        "method": method,
        "env": env_name,
        "seed": seed,
        "profile": profile,
        "airl": asdict(prof.airl),
        "cbfirl": asdict(prof.cbfirl),
        "barrier": asdict(prof.barrier),
    }
    ckpt_path, metrics_path = out / "checkpoint.pt", out / "metrics.jsonl"

    barrier = None
    start_iteration = 0
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        if (ckpt["method"], ckpt["env"], ckpt["seed"]) != (method, env_name, seed):
            raise UsageError(f"{ckpt_path} belongs to another run; use another --out")
        _restore(agent, ckpt)
        agent.iteration = ckpt["iteration"]
        gen.set_state(ckpt["gen_state"])
        torch.set_rng_state(ckpt["torch_rng"])
        start_iteration = ckpt["stage_iteration"]
        if method == "cbfirl":
            barrier = Barrier(
                env.system, collision_radius=ckpt.get("barrier_radius"), hidden=prof.barrier.hidden
            )
            barrier.load_state_dict(ckpt["barrier"])
    else:
        if method == "airl":
            airl.behaviour_cloning(agent, data, prof.airl, gen)
        else:
            base = _airl_start(env_name, seed, out, profile, airl_run, progress)
            _restore(agent, base, optimisers=True)
            agent.iteration = base["iteration"]
            if barrier_path is not None:
                barrier = barrier_for(env_name, barrier_path)
            else:
                barrier = barrier_of_env(env_name, data, config=prof.barrier)
        metrics_path.write_text("")
    # keep only the rows the checkpoint covers, so a resumed run repeats none
    rows = metrics_path.read_text().splitlines() if metrics_path.exists() else []
    metrics_path.write_text("".join(r + "\n" for r in rows[:start_iteration]))

    total = prof.airl.iterations if method == "airl" else prof.cbfirl.iterations
    reg = None
    if method == "cbfirl":
        reg = cbfirl.regularizer(barrier, env, agent, prof.cbfirl)
    t0 = time.perf_counter()
    bar = tqdm(
        total=total,
        initial=start_iteration,
        desc=f"{method} {env_name} s{seed}",
        disable=not progress,
    )
    board = _tensorboard(out)
    for stage_iteration in range(start_iteration, total):
        m = airl.iterate(agent, env, data, prof.airl, gen, reg)
        m["stage_iteration"] = stage_iteration + 1
        with metrics_path.open("a") as f:
            f.write(json.dumps(m) + "\n")
        if board is not None:
            for k, v in m.items():
                board.add_scalar(f"{method}/{k}", v, stage_iteration + 1)
        bar.set_postfix(
            success=f"{m['success_rate']:.2f}",
            collision=f"{m['collision_rate']:.2f}",
            disc_acc=f"{m['disc_accuracy']:.2f}",
            refresh=False,
        )
        bar.update()
        last = stage_iteration + 1 == total
        if last or (stage_iteration + 1) % checkpoint_every == 0:
            _save(ckpt_path, agent, gen, config, stage_iteration + 1, barrier, complete=last)
    bar.close()
    if board is not None:
        board.close()
    seconds = time.perf_counter() - t0

    policy = agent.policy.eval()

    m, outcomes = evaluate_episodes(
        env_name, lambda e: observing(policy, e), episodes=eval_episodes, seed=eval_seed
    )
    result = {**config, **asdict(m), "train_seconds": seconds, "eval_seed": eval_seed}
    result["per_episode"] = outcomes.per_episode()
    if barrier is not None:
        result["barrier_heldout"] = satisfaction(barrier, data.safe_heldout, data.dangerous_heldout)
    write_text_atomic(out / "eval.json", json.dumps(result, indent=1) + "\n")
    return result


def _tensorboard(out: Path):
    """A TensorBoard writer on ``out``, or None when tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(log_dir=str(out))


def _save(path: Path, agent, gen, config, stage_iteration, barrier, *, complete: bool) -> None:
    save_atomic(
        {
            "kind": "policy",
            **{k: config[k] for k in ("method", "env", "seed", "profile")},
            "config": config,
            "stage_iteration": stage_iteration,
            "complete": complete,
            "gen_state": gen.get_state(),
            "torch_rng": torch.get_rng_state(),
            "versions": versions(),
            **_state(agent),
            **(
                {"barrier": barrier.state_dict(), "barrier_radius": barrier.collision_radius}
                if barrier is not None
                else {}
            ),
        },
        path,
    )


def _airl_start(env_name, seed, out, profile, airl_run, progress) -> dict:
    """The AIRL checkpoint CBFIRL starts from: ``airl_run``, or one trained in OUT/airl."""
    if airl_run is None:
        airl_run = out / "airl"
        done = (airl_run / "checkpoint.pt").exists() and load_checkpoint(airl_run)["complete"]
        if not done:
            train("airl", env_name, seed, airl_run, profile=profile, resume=True, progress=progress)
    ckpt = load_checkpoint(airl_run)
    if ckpt["method"] != "airl" or ckpt["env"] != env_name:
        raise UsageError(f"{airl_run} is not an AIRL run on {env_name}")
    return ckpt


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = argparse.ArgumentParser(
        prog="python -m cbfirl.train",
        description="Train AIRL, or CBFIRL from an AIRL run, on one env and seed.",
    )
    parser.add_argument("--method", required=True, help="airl or cbfirl")
    parser.add_argument("--env", required=True, help=f"environment: {', '.join(ENV_NAMES)}")
    parser.add_argument("--seed", type=int, default=1, help="training seed (default 1)")
    parser.add_argument("--out", required=True, type=Path, help="run folder to write")
    parser.add_argument(
        "--profile", default="paper", help="budget: paper (default) or smoke (seconds, for tests)"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue from OUT/checkpoint.pt instead of starting afresh",
    )
    parser.add_argument(
        "--airl",
        type=Path,
        default=None,
        help="cbfirl only: the AIRL run (folder or checkpoint) to start from",
    )
    default = cbfirl.CBFIRLConfig()
    parser.add_argument(
        "--weight",
        type=float,
        default=default.weight,
        help=f"cbfirl only: w of the derivative loss (default {default.weight})",
    )
    parser.add_argument(
        "--lam",
        type=float,
        default=default.lam,
        help=f"cbfirl only: lambda of alpha(h) = lambda h (default {default.lam})",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    if args.method not in METHODS:
        raise UsageError(f"unknown method {args.method!r}; valid: {', '.join(METHODS)}")
    check_env(args.env)
    if args.profile not in PROFILES:
        raise UsageError(f"unknown profile {args.profile!r}; valid: {', '.join(PROFILES)}")
    if args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    if args.airl is not None:
        if args.method != "cbfirl":
            raise UsageError("--airl is for --method cbfirl")
        load_checkpoint(args.airl)
    if args.weight < 0 or args.lam <= 0:
        raise UsageError("--weight must be non-negative and --lam positive")
    torch.set_num_threads(args.threads)
    stage = replace(PROFILES[args.profile].cbfirl, weight=args.weight, lam=args.lam)
    r = train(
        args.method,
        args.env,
        args.seed,
        args.out,
        profile=args.profile,
        resume=args.resume,
        airl_run=args.airl,
        progress=sys.stderr.isatty(),
        cbfirl_config=stage,
    )
    print(
        f"{args.method} {args.env} seed {args.seed}: success {r['success_rate']:.3f}, "
        f"collisions per episode {r['collisions_per_episode']:.3f}, "
        f"collision rate {r['collision_rate']:.3f} (100 episodes), "
        f"trained in {r['train_seconds']:.0f} s -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
