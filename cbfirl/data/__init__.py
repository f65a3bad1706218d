"""Demonstrations, the safe set S_s and the dangerous set S_pd; ``python -m cbfirl.data``.

Two modules: the demonstrations and the state sets, generated and cached
(:mod:`cbfirl.data.sets`), and their export in the field's formats
(:mod:`cbfirl.data.exports`). Their public names are this package's; the command lives
here::

    python -m cbfirl.data --envs racecar-8 --episodes 200
    python -m cbfirl.data --envs racecar-8 --export npz
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from cbfirl.cli import (
    Parser,
    add_config_arguments,
    check_choice,
    config_from_args,
    guarded,
    writable_cache,
    writable_folder,
)
from cbfirl.data.exports import (
    EXPORTS,
    check_export_targets,
    export_minari,
    export_npz,
    load_minari,
    load_npz,
    minari_id,
    minari_module,
    minari_root,
    to_trajectories,
)
from cbfirl.data.sets import (
    CONTACT_OFFSETS,
    CONTACT_PROBS,
    DATA_VERSION,
    OFFSET_PROBS,
    OFFSETS,
    REFERENCE_RADIUS,
    DataConfig,
    Dataset,
    cache_path,
    contact_states,
    dangerous_states,
    expert_rollout,
    generate,
    load_or_generate,
)
from cbfirl.envs import ENV_NAMES, PAPER_ENVS
from solvers.config import UsageError

__all__ = [
    "CONTACT_OFFSETS", "CONTACT_PROBS", "DATA_VERSION", "EXPORTS", "OFFSETS", "OFFSET_PROBS",
    "REFERENCE_RADIUS", "DataConfig", "Dataset", "cache_path", "check_export_targets",
    "contact_states", "dangerous_states", "expert_rollout", "export_minari", "export_npz",
    "generate", "load_minari", "load_npz", "load_or_generate", "main", "minari_id",
    "minari_module", "minari_root", "to_trajectories",
]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point: generate (or find cached) datasets and report them."""
    parser = Parser(
        prog="python -m cbfirl.data",
        description="Generate the expert demonstrations and the safe and potentially "
        "dangerous state sets of each env, or report them from the cache.",
    )
    parser.add_argument(
        "--envs",
        nargs="+",
        default=list(PAPER_ENVS),
        metavar="ENV",
        help=f"environments among {', '.join(ENV_NAMES)} (default: the paper's)",
    )
    parser.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="cache folder (default $CBFIRL_CACHE or .cache/cbfirl)",
    )
    parser.add_argument(
        "--export",
        choices=EXPORTS,
        default=None,
        help="also write each env's demonstrations episode by episode (observations and "
        "full states with the final ones, actions, terminations, truncations, the config): "
        "npz, a NumPy file EXPORT_DIR/ENV.npz; minari, the Minari dataset "
        "cbfirl/ENV/expert-v0 (full states in infos['state']; needs the minari extra)",
    )
    parser.add_argument(
        "--export-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where --export writes: npz, DIR (default exports/); minari, the root of the "
        "Minari datasets (default $MINARI_DATASETS_PATH or ~/.minari/datasets)",
    )
    add_config_arguments(parser, DataConfig, defaults=DataConfig(env=ENV_NAMES[0]), exclude=["env"])
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    configs = [
        config_from_args(args, DataConfig, DataConfig(env=check_choice(env, ENV_NAMES, "env")))
        for env in args.envs
    ]
    if args.cache_dir is None:
        writable_cache()
    else:
        writable_folder(args.cache_dir, "--cache-dir")
    if args.export_dir is not None and args.export is None:
        raise UsageError("--export-dir names where --export writes: give --export npz or minari")
    if args.export == "minari":
        minari_module()  # before any work: a missing extra is one line
    folder = args.export_dir
    if args.export == "npz" and folder is None:
        folder = Path("exports")
    if args.export is not None:
        check_export_targets(args.export, folder, [config.env for config in configs])
    torch.set_num_threads(1)
    for config in configs:
        path = cache_path(config, args.cache_dir)
        cached = path.exists()
        t0 = time.perf_counter()
        data = load_or_generate(config, args.cache_dir, progress=not args.quiet)
        meta = data.metadata
        print(
            f"{config.env}: {data.actions.shape[0]} transitions, "
            f"{'read from the cache' if cached else 'generated'} in "
            f"{time.perf_counter() - t0:.1f} s "
            f"(expert success {meta['expert_success_rate']:.3f}, "
            f"collisions {meta['expert_collision_rate']:.3f}) -> {path}"
        )
        if args.export == "npz":
            export_npz(data, folder / f"{config.env}.npz")
            print(f"{config.env}: exported -> {folder / f'{config.env}.npz'}")
        elif args.export == "minari":
            dataset = export_minari(data, root=folder)
            print(f"{config.env}: exported -> Minari dataset {dataset.spec.dataset_id}")
    return 0


