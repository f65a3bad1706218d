r"""Train AIRL, or a stage after it (CBFIRL, qp-loop, ...), on one env and seed, resumably.

    python -m cbfirl.train --method airl --env racecar-8 --seed 1 --out runs/airl-r8-s1
    python -m cbfirl.train --method cbfirl --env racecar-8 --seed 1 --out runs/cbfirl-r8-s1 \\
        --airl runs/airl-r8-s1 --cbfirl.weight 3
    python -m cbfirl.train --method qp-loop --env racecar-8 --seed 1 --out runs/loop-r8-s1 \\
        --airl runs/airl-r8-s1 --filter.alpha 5

A stage (:mod:`cbfirl.stages`: ``cbfirl``, ``qp-loop`` with the QP filter in its
rollouts, the others registered there, or a researcher's own) starts from an AIRL
checkpoint (``--airl``; without it, AIRL is trained first into ``OUT/airl``), trains the
barrier on the env's cached state sets or loads a given one, and changes AIRL's
iterations only through the hooks it registers. Every field
of the training configs is a flag (``--airl.bc-coef``, ``--cbfirl.alpha``, ``--barrier.steps``,
...; ``--help`` lists them), over the values of ``--profile``. Every iteration appends a
row to ``OUT/metrics.jsonl`` (and to TensorBoard event files in OUT when tensorboard is
installed), with the stage's agent-steps so far and the run's wall and CPU seconds so far
(its warm start included, and its earlier sessions when resumed); ``--steps`` sets the
stage's length in agent-steps instead of iterations. ``OUT/checkpoint.pt``
(:mod:`cbfirl.checkpoints`, written every 10 iterations and at the end) lets ``--resume``
continue exactly where a run stopped. The final policy is evaluated on 100 episodes of
evaluation seed 0 (``OUT/eval.json``, with every episode's outcome, the stage's
agent-steps and the whole run's wall and CPU seconds).
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from cbfirl import airl
from cbfirl.airl import Agent, AIRLConfig
from cbfirl.barrier import (
    Barrier,
    BarrierConfig,
    barrier_of_env,
    load_barrier,
    satisfaction,
    save_barrier,
)
from cbfirl.cbf_loss import CBFIRLConfig
from cbfirl.checkpoints import load_run, restore_agent, run_barrier, save_run
from cbfirl.cli import (
    Parser,
    add_config_arguments,
    check_choice,
    config_from_args,
    count_arg,
    given,
    guarded,
    progress_bar,
    refuse_flags,
    seed_arg,
    writable_cache,
    writable_folder,
)
from cbfirl.data import DataConfig, Dataset, load_or_generate
from cbfirl.envs import ENV_NAMES, BatchedEnv, make_env
from cbfirl.io import CheckpointError, write_text_atomic
from cbfirl.policies import observing
from cbfirl.rollout import evaluate_episodes
from cbfirl.stages import StageContext, StageHooks, stage_named, stages
from solvers.config import UsageError, require
from solvers.qp_filter import FilterConfig

SECTIONS = ("airl", "cbfirl", "barrier", "filter")
"""The config sections of a training profile."""
DERIVATIVE_LOSS_FIELDS = (
    "weight", "alpha", "unsafe_weight", "unsafe_margin", "loss", "lookahead", "gain",
    "authors_unsafe_weight", "authors_unsafe_margin", "states", "replacement",
)  # fmt: skip
"""The fields of :class:`CBFIRLConfig` that set the derivative loss, which only a stage with
the loss reads (:attr:`cbfirl.stages.TrainingStage.loss`)."""
AIRL_RUN_FIELDS = ("iterations", "bc_steps")
"""AIRL's fields that only its own run reads: a stage given ``--airl`` takes them from it."""
RUN_FILES = ("checkpoint.pt", "metrics.jsonl", "eval.json")
"""The files whose presence means a folder holds a training run."""
RUN_PARTS = (*RUN_FILES, "clock.json", "barrier.pt", "airl")
"""Everything a run writes in its folder, which ``--overwrite`` removes first."""
TRAIN_SEED_OFFSET = 10_000
"""Training episodes are drawn from seed + this, so they never repeat evaluation seeds."""


@dataclass(frozen=True)
class TrainProfile:
    """Budgets and hyper-parameters of a training run."""

    airl: AIRLConfig = field(default_factory=AIRLConfig)
    """AIRL, and its generator in the CBFIRL stage."""
    cbfirl: CBFIRLConfig = field(default_factory=CBFIRLConfig)
    """The CBFIRL stage."""
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    """The barrier a CBFIRL run trains when it is given none."""
    filter: FilterConfig = field(default_factory=FilterConfig)
    """The QP filter of a stage that trains with one (``qp-loop``; Table 1's filter)."""
    data_episodes: int = DataConfig.episodes
    """Expert demonstration episodes (the demonstrations and the barrier's state sets)."""

    def __post_init__(self) -> None:
        require(self, positive=("data_episodes",))


PROFILES = {
    "paper": TrainProfile(),
    "smoke": TrainProfile(
        airl=AIRLConfig(
            iterations=3, steps_per_iteration=800, bc_steps=20, disc_warmup=10, ppo_epochs=2
        ),
        cbfirl=CBFIRLConfig(iterations=2),
        barrier=BarrierConfig(steps=100),
        data_episodes=12,
    ),
}


@dataclass(frozen=True)
class Run:
    """One training run: what it trains, where, and how it is evaluated."""

    method: str
    """``airl`` or a stage's name (:func:`methods`)."""
    env: str
    """Environment name."""
    seed: int
    """Training seed."""
    out: Path
    """Run folder (checkpoint, metrics, evaluation)."""
    profile: str = "paper"
    """Name of the profile ``config`` came from (recorded with the run)."""
    config: TrainProfile = field(default_factory=TrainProfile)
    """Budgets and hyper-parameters."""
    airl_run: Path | None = None
    """A stage: the AIRL run to start from (None: train one in OUT/airl)."""
    barrier_path: Path | None = None
    """A stage: a trained barrier checkpoint (None: train one on the env's data, kept in
    OUT/barrier.pt)."""
    eval_episodes: int = 100
    """Episodes of the final evaluation."""
    eval_seed: int = 0
    """Evaluation seed of the final evaluation."""

    def record(self) -> dict:
        """What the checkpoint and the evaluation record of the run."""
        record = {
            "method": self.method,
            "env": self.env,
            "seed": self.seed,
            "profile": self.profile,
            "airl": asdict(self.config.airl),
            "cbfirl": asdict(self.config.cbfirl),
            "barrier": asdict(self.config.barrier),
        }
        if "filter" in sections(self.method):  # the others' records, and bytes, without it
            record["filter"] = asdict(self.config.filter)
        return record


def methods() -> tuple[str, ...]:
    """``airl`` and every registered stage's name: the values of ``--method``."""
    return ("airl", *stages())


def sections(method: str) -> tuple[str, ...]:
    """The config sections ``method`` reads: a flag of any other is refused, not ignored."""
    return ("airl",) if method == "airl" else stage_named(method).sections


@dataclass
class _Clock:
    """Wall and CPU seconds of a run: this session's, plus its earlier sessions' (resumed)."""

    wall0: float = field(default_factory=time.perf_counter)
    cpu0: float = field(default_factory=time.process_time)
    before: tuple[float, float] = (0.0, 0.0)

    def resume(self, path: Path) -> None:
        """Go on from the seconds a run's earlier sessions recorded (``OUT/clock.json``)."""
        try:
            seen = json.loads(path.read_text())
            self.before = (float(seen["wall_seconds"]), float(seen["cpu_seconds"]))
        except (OSError, ValueError, KeyError, TypeError):
            self.before = (0.0, 0.0)  # a run from before the clock: its time is unknown

    def elapsed(self) -> dict[str, float]:
        """``wall_seconds`` and ``cpu_seconds`` so far."""
        return {
            "wall_seconds": self.before[0] + time.perf_counter() - self.wall0,
            "cpu_seconds": self.before[1] + time.process_time() - self.cpu0,
        }


@dataclass
class _Training:
    """A run in progress: what it trains, on what, with which random stream."""

    run: Run
    agent: Agent
    env: BatchedEnv
    data: Dataset
    gen: torch.Generator
    clock: _Clock
    barrier: Barrier | None = None


def train(run: Run, *, resume: bool = False, progress: bool = False, every: int = 10) -> dict:
    """Train ``run`` (resuming its checkpoint if asked), evaluate it, return the evaluation.

    Checkpoints are written every ``every`` iterations and at the end.
    """
    clock = _Clock()
    run.out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(run.seed)
    gen = torch.Generator().manual_seed(TRAIN_SEED_OFFSET + run.seed)
    data = load_or_generate(
        DataConfig(env=run.env, episodes=run.config.data_episodes), progress=progress
    )
    env = training_env(run.env, run.config.airl)
    t = _Training(run, airl.make_agent(env, data, run.config.airl), env, data, gen, clock)
    checkpoint = run.out / "checkpoint.pt"
    start = _resume(t, checkpoint) if resume and checkpoint.exists() else _start(t, progress)
    seconds = _iterate(t, start, progress, every)
    return _evaluate(t, seconds)


def _start(t: _Training, progress: bool) -> int:
    """Start a fresh run; returns its first stage iteration, 0.

    AIRL starts with its behaviour-cloning warm start, a stage (CBFIRL, qp-loop) from its
    AIRL run, with its barrier.
    """
    run = t.run
    (run.out / "metrics.jsonl").write_text("")
    if run.method == "airl":
        airl.behaviour_cloning(t.agent, t.data, run.config.airl, t.gen)
        return 0
    restore_agent(t.agent, _airl_start(run, progress))
    path = run.barrier_path
    if path is None:  # trained here, kept in OUT, then loaded as a given one would be
        path = run.out / "barrier.pt"
        barrier = barrier_of_env(run.env, t.data, config=run.config.barrier)
        save_barrier(barrier, path, env=run.env)
    # loading draws the same random numbers either way (the barrier's initialisation,
    # then overwritten), so a run that trains its barrier is the study's run that loads it
    t.barrier = load_barrier(path, env=run.env)[0]
    return 0


def _resume(t: _Training, path: Path) -> int:
    """Restore a run from its checkpoint; returns the stage iteration it had reached."""
    run, ckpt = t.run, load_run(path)
    check_same_run(ckpt, run.record(), path)
    # the barrier is built before the random states are restored: its initialisation
    # draws from the torch generator, which must continue exactly where the run stopped
    if run.method != "airl":  # a stage, with its barrier
        t.barrier = run_barrier(ckpt, run.config.barrier.hidden)
    restore_agent(t.agent, ckpt)
    t.clock.resume(run.out / "clock.json")
    t.gen.set_state(ckpt["gen_state"])
    torch.set_rng_state(ckpt["torch_rng"])
    return ckpt["stage_iteration"]


def check_same_run(ckpt: dict, record: dict, path: Path) -> None:
    """A UsageError naming the first field where checkpoint ``ckpt`` is not ``record``'s run.

    Resuming under another config would record the new one for the whole run while its
    first iterations ran the old; a field the checkpoint lacks (a record written before
    the field existed) is no difference, and neither is a section the method does not read
    (an AIRL run serves every CBFIRL weight).
    """
    unread = set(SECTIONS) - set(sections(record["method"]))
    wanted = {key: value for key, value in record.items() if key not in unread}
    saved = json.loads(json.dumps(ckpt.get("config", ckpt), default=str))
    difference = first_difference(saved, json.loads(json.dumps(wanted, default=str)))
    if difference is not None:
        name, old, new = difference
        raise UsageError(
            f"{path} holds another run ({name} is {old!r} there, {new!r} here); "
            "give the same settings, or another --out"
        )


def first_difference(saved: dict, wanted: dict, prefix: str = "") -> tuple | None:
    """(dotted name, saved value, wanted value) of the first field of ``wanted`` that differs."""
    for key, value in wanted.items():
        if key not in saved:
            continue
        if isinstance(value, dict) and isinstance(saved[key], dict):
            found = first_difference(saved[key], value, f"{prefix}{key}.")
            if found is not None:
                return found
        elif saved[key] != value:
            return f"{prefix}{key}", saved[key], value
    return None


def _airl_start(run: Run, progress: bool) -> dict:
    """The AIRL checkpoint CBFIRL starts from: ``run.airl_run``, or one trained in OUT/airl."""
    airl_run = run.airl_run
    if airl_run is None:
        airl_run = run.out / "airl"
        done = (airl_run / "checkpoint.pt").exists() and load_run(airl_run)["complete"]
        if not done:
            train(replace(run, method="airl", out=airl_run), resume=True, progress=progress)
    ckpt = load_run(airl_run)
    if ckpt["method"] != "airl" or ckpt["env"] != run.env:
        raise UsageError(f"{airl_run} is not an AIRL run on {run.env}")
    if run.airl_run is None:  # one of this run's own: made with its settings
        check_same_run(ckpt, replace(run, method="airl").record(), airl_run)
    return ckpt


def _hooks(t: _Training) -> StageHooks:
    """How the method changes AIRL's iterations: none for AIRL, its stage's hooks else."""
    run = t.run
    if run.method == "airl":
        hooks = StageHooks(run.config.airl)
    else:
        config = run.config.cbfirl.stage_airl(run.config.airl)  # its generator, cloning, ...
        batch = ("steps_per_iteration", "train_horizon")
        if any(getattr(config, k) != getattr(run.config.airl, k) for k in batch):
            t.env = training_env(run.env, config)  # the stage's own batch
        context = StageContext(run.config, config, t.agent, t.env, t.barrier)
        hooks = stage_named(run.method).hooks(context)
    t.agent.policy.squashed = hooks.airl.policy == "squashed"  # a stage may unsquash it
    t.agent.policy.mean_layer = hooks.mean_layer
    airl.use_rates(t.agent, hooks.airl)  # and set its discriminator's own step size
    return hooks


def _iterate(t: _Training, start: int, progress: bool, every: int) -> float:
    """The stage's iterations from ``start``: metrics rows, checkpoints; returns seconds."""
    run = t.run
    metrics = run.out / "metrics.jsonl"
    # keep only the rows the checkpoint covers, so a resumed run repeats none
    rows = metrics.read_text().splitlines() if metrics.exists() else []
    metrics.write_text("".join(r + "\n" for r in rows[:start]))
    total = getattr(run.config, stage_config(run.method)).iterations
    hooks = _hooks(t)
    t0 = time.perf_counter()
    bar = progress_bar(
        total=total, initial=start, desc=f"{run.method} {run.env} s{run.seed}", enabled=progress,
        unit="it",
    )  # fmt: skip
    board = _tensorboard(run.out)
    for i in range(start + 1, total + 1):
        m = airl.iterate(t.agent, t.env, t.data, hooks.airl, t.gen, hooks.term, hooks.executed)
        if hooks.metrics is not None:
            m |= hooks.metrics()
        m["stage_iteration"] = i
        m["agent_steps"] = i * t.env.num_envs * t.env.horizon
        m |= t.clock.elapsed()
        with metrics.open("a") as f:
            f.write(json.dumps(m) + "\n")
        if board is not None:
            for k, v in m.items():
                board.add_scalar(f"{run.method}/{k}", v, i)
        bar.set_postfix(
            steps=f"{m['agent_steps']:,}",
            reward=f"{m['reward']:.3f}",
            success=f"{m['success_rate']:.2f}",
            collision=f"{m['collision_rate']:.2f}",
            disc_acc=f"{m['disc_accuracy']:.2f}",
            refresh=False,
        )
        bar.update()
        if i == total or i % every == 0:
            save_run(
                run.out / "checkpoint.pt",
                t.agent,
                config=run.record(),
                stage_iteration=i,
                generator=t.gen,
                barrier=t.barrier,
                complete=i == total,
            )
            # beside the checkpoint, not in it: the checkpoint holds only what training
            # computed, so that the same run always gives the same bytes (and digest)
            write_text_atomic(run.out / "clock.json", json.dumps(t.clock.elapsed()) + "\n")
    bar.close()
    if board is not None:
        board.close()
    return time.perf_counter() - t0


def _evaluate(t: _Training, seconds: float) -> dict:
    """The final policy on the evaluation episodes, written to OUT/eval.json."""
    run, policy = t.run, t.agent.policy.eval()
    m, outcomes = evaluate_episodes(
        run.env, lambda e: observing(policy, e), episodes=run.eval_episodes, seed=run.eval_seed
    )
    result = {**run.record(), **asdict(m), "train_seconds": seconds, "eval_seed": run.eval_seed}
    total = getattr(run.config, stage_config(run.method)).iterations
    result["agent_steps"] = total * t.env.num_envs * t.env.horizon
    result |= t.clock.elapsed()  # the whole run: warm start, iterations and this evaluation
    result["per_episode"] = outcomes.per_episode()
    if t.barrier is not None:
        heldout = satisfaction(t.barrier, t.data.safe_heldout, t.data.dangerous_heldout)
        result["barrier_heldout"] = heldout
    write_text_atomic(run.out / "eval.json", json.dumps(result, indent=1) + "\n")
    return result


def _tensorboard(out: Path):
    """A TensorBoard writer on ``out``, or None when tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(log_dir=str(out))


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m cbfirl.train",
        description="Train AIRL, or from an AIRL run one of its stages, on one env and seed. "
        "Every field of the training configs is a flag; each overrides the value of --profile.",
    )
    summaries = "; ".join(f"{s.name}: {s.summary}" for s in stages().values())
    parser.add_argument(
        "--method", required=True, help=f"airl, or a stage from an AIRL run ({summaries})"
    )
    parser.add_argument("--env", required=True, help=f"environment: {', '.join(ENV_NAMES)}")
    parser.add_argument("--seed", type=seed_arg, default=1, help="training seed (default 1)")
    parser.add_argument("--out", required=True, type=Path, help="run folder to write")
    parser.add_argument(
        "--profile",
        default="paper",
        help="budgets the flags below start from: paper (default, shown) or smoke "
        "(seconds, for tests)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue from OUT/checkpoint.pt instead of starting afresh",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="start afresh in an OUT that holds a run, replacing it (without this or "
        "--resume such an OUT is refused)",
    )
    parser.add_argument(
        "--airl",
        type=Path,
        default=None,
        help="a stage: the AIRL run (folder or checkpoint) to start from (without it, AIRL "
        "is trained first into OUT/airl)",
    )
    parser.add_argument(
        "--steps",
        type=count_arg,
        default=None,
        help="the stage's length in agent-steps (AIRL's, or CBFIRL's after it), rounded up "
        "to whole iterations; instead of --airl.iterations or --cbfirl.iterations",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    add_config_arguments(
        parser,
        TrainProfile,
        defaults=PROFILES["paper"],
        aliases={"cbfirl.weight": ["--weight"], "cbfirl.alpha": ["--lam"]},
    )
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def episodes_per_iteration(config: AIRLConfig, horizon: int) -> int:
    """The episodes each iteration steps to the horizon: steps_per_iteration of them, whole."""
    return max(1, config.steps_per_iteration // horizon)


def training_horizon(env: str, config: AIRLConfig) -> int:
    """The steps of each training episode: ``train_horizon``, else the env's horizon."""
    return config.train_horizon or make_env(env).horizon


def training_env(env: str, config: AIRLConfig) -> BatchedEnv:
    """The batched env an iteration steps: its episodes of ``train_horizon`` steps, whole."""
    horizon = training_horizon(env, config)
    out = make_env(env, num_envs=episodes_per_iteration(config, horizon))
    out.horizon = horizon
    return out


def with_steps(config: TrainProfile, method: str, env: str, steps: int) -> TrainProfile:
    """``config`` with the stage of ``method`` long enough for ``steps`` agent-steps.

    An iteration steps every one of its episodes to the horizon, so the stage gets
    ceil(steps / (episodes x horizon)) iterations.
    """
    airl_config = config.airl if method == "airl" else config.cbfirl.stage_airl(config.airl)
    horizon = training_horizon(env, airl_config)
    per_iteration = episodes_per_iteration(airl_config, horizon) * horizon
    name = stage_config(method)
    stage = getattr(config, name)
    return replace(config, **{name: replace(stage, iterations=-(-steps // per_iteration))})


def stage_config(method: str) -> str:
    """The field of :class:`TrainProfile` that holds ``method``'s iterations."""
    return "airl" if method == "airl" else "cbfirl"


def _refuse_unread_flags(args) -> None:
    """The flags of a method other than ``args.method``, refused in one line each."""
    unread = [f"{s}." for s in SECTIONS if s not in sections(args.method)]
    refuse_flags(args, unread, f"is not read by --method {args.method}")
    if args.method != "airl" and not stage_named(args.method).loss:
        loss = [f"cbfirl.{name}" for name in DERIVATIVE_LOSS_FIELDS]
        refuse_flags(args, loss, f"sets the derivative loss, which --method {args.method} has not")
    if args.method != "airl" and args.airl is not None:
        own = [f"airl.{name}" for name in AIRL_RUN_FIELDS]
        refuse_flags(args, own, "is the AIRL run's own; --airl gives a finished one")


def _run(args) -> int:
    check_choice(args.method, methods(), "method")
    check_choice(args.env, ENV_NAMES, "env")
    check_choice(args.profile, tuple(PROFILES), "profile")
    if args.threads < 1:
        raise UsageError(f"--threads must be positive, got {args.threads}")
    if args.resume and args.overwrite:
        raise UsageError("--resume and --overwrite contradict each other: give one")
    _refuse_unread_flags(args)
    if args.airl is not None:
        if args.method == "airl":
            raise UsageError(f"--airl is for a stage: --method {' or '.join(stages())}")
        try:
            load_run(args.airl)
        except CheckpointError as e:
            raise UsageError(f"--airl: {e}") from None
        start = args.airl if args.airl.is_dir() else args.airl.parent
        if start.resolve() == args.out.resolve():
            raise UsageError(f"--out {args.out} is the AIRL run it starts from; give another --out")
    config = config_from_args(args, TrainProfile, PROFILES[args.profile])
    if args.steps is not None:
        config = with_steps(config, args.method, args.env, args.steps)
        if given(args, f"{stage_config(args.method)}.iterations"):
            raise UsageError(
                f"--steps and --{stage_config(args.method)}.iterations both set the length; "
                "give one"
            )
    held = [name for name in RUN_FILES if (args.out / name).exists()]
    if held and not (args.resume or args.overwrite):
        raise UsageError(
            f"--out {args.out} holds a run ({held[0]}); --resume continues it, --overwrite "
            "replaces it, or give another --out"
        )
    writable_folder(args.out, "--out")  # checked last, so that bad input writes nothing
    writable_cache()
    if args.overwrite:  # nothing of the old run may mix with the new one's files
        keep = args.airl.resolve() if args.airl is not None else None
        for part in (args.out / name for name in RUN_PARTS):
            if keep is not None and keep.is_relative_to(part.resolve()):
                continue  # the AIRL run given by --airl, which the stage starts from
            shutil.rmtree(part) if part.is_dir() else part.unlink(missing_ok=True)
    torch.set_num_threads(args.threads)
    run = Run(
        method=args.method,
        env=args.env,
        seed=args.seed,
        out=args.out,
        profile=args.profile,
        config=config,
        airl_run=args.airl,
    )
    r = train(run, resume=args.resume, progress=not args.quiet)
    print(
        f"{args.method} {args.env} seed {args.seed}: success {r['success_rate']:.3f}, "
        f"collisions per episode {r['collisions_per_episode']:.3f}, "
        f"collision rate {r['collision_rate']:.3f} ({run.eval_episodes} episodes), "
        f"trained in {r['train_seconds']:.0f} s -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
