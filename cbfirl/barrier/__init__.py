"""The learned control barrier function h_w, its training, and ``python -m cbfirl.barrier``.

Two modules: the barriers themselves (:mod:`cbfirl.barrier.models`: a barrier of pairs,
the learned network on the pair's relative readout, the authors' on positions) and their
training (:mod:`cbfirl.barrier.training`: the config, the barrier loss of the paper's
eq. 3, the state sets, checkpoints). Their public names are this package's; the command
lives here::

    python -m cbfirl.barrier --env racecar-8 --out barrier.pt [--steps 3000 ...]
    python -m cbfirl.barrier --env racecar-8 --out barrier.pt --certify [--certify.rounds 5]

With ``--certify`` the barrier is then verified and retrained on its counterexamples
(:mod:`cbfirl.barrier.certified`) until R1 and R3 are certified or the rounds run out;
each round is a row of ``OUT.certify.jsonl``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from cbfirl.barrier.certified import CertifyConfig, certified_training
from cbfirl.barrier.models import BARRIERS, Barrier, PairBarrier, PositionBarrier, settings_radius
from cbfirl.barrier.pair import pair_dynamics
from cbfirl.barrier.training import (
    AUTHORS_DANGER_MARGIN,
    BarrierConfig,
    authors_barrier_loss,
    barrier_from_record,
    barrier_loss,
    barrier_of_env,
    check_scene,
    dangerous_set,
    load_barrier,
    make_barrier,
    satisfaction,
    save_barrier,
    train_barrier,
    variant_record,
)
from cbfirl.cli import (
    Parser,
    add_config_arguments,
    check_choice,
    config_from_args,
    guarded,
    refuse_flags,
    writable_cache,
    writable_folder,
)
from cbfirl.data import DataConfig, Dataset, load_or_generate
from cbfirl.envs import ENV_NAMES, get_setting, make_env
from cbfirl.io import write_text_atomic
from solvers.config import UsageError

__all__ = [
    "AUTHORS_DANGER_MARGIN", "BARRIERS", "Barrier", "BarrierConfig", "PairBarrier",
    "PositionBarrier", "authors_barrier_loss", "barrier_from_record", "barrier_loss",
    "barrier_of_env", "check_scene", "contact_states_heldout", "dangerous_set", "load_barrier",
    "main", "make_barrier", "satisfaction", "save_barrier", "settings_radius", "train_barrier",
    "variant_record",
]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point: train a barrier on an env's cached state sets."""
    parser = Parser(
        prog="python -m cbfirl.barrier",
        description="Train the barrier h_w with L_barrier on the demonstration states (S_s) "
        "and the potentially dangerous states (S_pd) of an env, report R1 and R2' on the "
        "held-out sets, and save it.",
    )
    parser.add_argument("--env", required=True, help=f"environment: {', '.join(ENV_NAMES)}")
    parser.add_argument("--out", required=True, type=Path, help="checkpoint path to write")
    add_config_arguments(parser, BarrierConfig)
    parser.add_argument(
        "--certify",
        action="store_true",
        help="verify the barrier (R1 and R3 for one pair, solvers.certify) and retrain it on "
        "the counterexamples until certified or --certify.rounds; rows in OUT.certify.jsonl "
        "(any robot whose readout velocity is its position's rate)",
    )
    add_config_arguments(parser, CertifyConfig, prefix="certify.")
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def contact_states_heldout(env_name: str, data: Dataset) -> torch.Tensor:
    """The authors' dangerous states on the held-out frames, for R2' on their set."""
    config = BarrierConfig(dangerous_set="contact")
    return dangerous_set(env_name, data, config, heldout=True)[0]


def _run(args) -> int:
    check_choice(args.env, ENV_NAMES, "env")
    config = config_from_args(args, BarrierConfig, BarrierConfig())
    certify = config_from_args(args, CertifyConfig, CertifyConfig(), prefix="certify.")
    if not args.certify:
        refuse_flags(args, ["certify."], "is read only with --certify")
    else:  # a robot or barrier the verifier cannot take is refused before any training
        system = make_env(args.env).system
        pair_dynamics(system, make_barrier(system, get_setting(args.env).collision_radius, config),
                      known=certify.known)  # fmt: skip
    if args.out.is_dir():
        raise UsageError(f"--out {args.out} is a folder; give the checkpoint's file name")
    writable_folder(args.out.parent, "--out's folder")
    writable_cache()
    torch.set_num_threads(1)
    data = load_or_generate(DataConfig(env=args.env), progress=not args.quiet)
    t0 = time.perf_counter()
    barrier = barrier_of_env(args.env, data, config=config, progress=not args.quiet)
    if args.certify:
        barrier = _certified(args, data, barrier, config, certify)
    rates = satisfaction(barrier, data.safe_heldout, data.dangerous_heldout)
    theirs = satisfaction(barrier, data.safe_heldout, contact_states_heldout(args.env, data))
    save_barrier(
        barrier,
        args.out,
        env=args.env,
        extra={"heldout": rates, "steps": config.steps, "seed": config.seed},
    )
    print(
        f"{args.env}: barrier trained in {time.perf_counter() - t0:.1f} s; held out: "
        f"R1 {rates['r1_safe']:.4f} of safe states with h >= 0, "
        f"R2' {rates['r2_dangerous']:.4f} of dangerous states with h < 0 "
        f"({theirs['r2_dangerous']:.4f} of the authors' contact states) -> {args.out}"
    )
    return 0


def _certified(args, data, barrier, config: BarrierConfig, certify: CertifyConfig):
    """The barrier after counterexample-guided retraining; its rounds printed and written."""
    system = make_env(args.env).system
    barrier, rows = certified_training(system, data, barrier, certify, margin=config.margin,
                                       batch_size=config.batch_size, seed=config.seed)  # fmt: skip
    path = args.out.with_suffix(".certify.jsonl")
    write_text_atomic(path, "".join(json.dumps(r) + "\n" for r in rows))
    for r in rows:
        print(
            f"round {r['round']}: R1 {r['R1_verdict']} ({r['R1_certified_share']:.2%} "
            f"certified), R3 {r['R3_verdict']} ({r['R3_certified_share']:.2%}); held out: R1 "
            f"{r['r1_safe']:.4f}, R2' {r['r2_dangerous']:.4f}, safe set "
            f"{r['safe_set_share']:.2%}; verified in {r['verify_seconds']:.1f} s"
        )
    print(f"rounds -> {path}")
    return barrier
