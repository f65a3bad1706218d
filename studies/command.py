"""The command line every study shares: seeds, envs, how it runs and where it writes.

``studies.ablation`` and ``studies.diagnose`` take the ablation's profile flags
(:mod:`studies.grid`); ``studies.fidelity`` and ``studies.frontier`` have profiles of their
own and run through :func:`own_study_main` and :func:`run_own_study`.
"""

from __future__ import annotations

import multiprocessing
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cbfirl.cli import Parser, check_choice, writable_cache, writable_folder
from cbfirl.envs import ENV_NAMES
from cbfirl.io import digest
from cbfirl.rollout import unsolved_warning
from solvers.config import MAX_SEED, UsageError
from studies.cluster import WORKERS_WAIT, connect
from studies.profiles import MAX_SEEDS, ROOT, StudyProfile
from studies.runner import interruptible, run_study, study_cache


def parse_seeds(text: str) -> list[int]:
    """``--seeds``: a count N (seeds 1..N) or a comma-separated list of seeds."""
    try:
        count = None if "," in text else int(text)
        if count is not None and count > MAX_SEEDS:  # before building a list of them
            raise UsageError(f"--seeds takes at most {MAX_SEEDS} seeds, got {text!r}")
        seeds = [int(s) for s in text.split(",")] if count is None else list(range(1, count + 1))
    except ValueError:
        raise UsageError(f"--seeds must be a count or a list like 1,2,3, got {text!r}") from None
    if not seeds or any(s < 1 for s in seeds) or len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds must be a positive count or distinct seeds >= 1, got {text!r}")
    if len(seeds) > MAX_SEEDS or max(seeds) > MAX_SEED:
        raise UsageError(
            f"--seeds takes at most {MAX_SEEDS} seeds, each at most 2^32 - 1, got {text!r}"
        )
    return seeds


def choose(
    text: str | None, valid: Sequence[str], what: str, default: Sequence[str] | None = None
) -> list[str]:
    """``--envs``/``--methods``: a comma-separated subset of ``valid``, in its order.

    No text chooses ``default`` (all of ``valid`` if none). A value that is ``in`` valid
    without being one of its items (an env's variant, :mod:`cbfirl.envs`) comes after
    them, in the order given.
    """
    if text is None:
        return list(valid if default is None else default)
    chosen = [t.strip() for t in text.split(",") if t.strip()]
    for c in chosen:
        check_choice(c, valid, what)
    if not chosen:
        raise UsageError(f"--{what}s names none")
    items = tuple(valid)
    return [v for v in items if v in chosen] + [c for c in dict.fromkeys(chosen) if c not in items]


def add_own_profile_arguments(
    parser: Parser, profiles: dict[str, StudyProfile], envs: dict[str, tuple[str, ...]]
) -> None:
    """The flags of a study with profiles of its own (``studies.fidelity``, ``.frontier``)."""
    parser.add_argument(
        "--profile", default="paper",
        help=f"paper (default, {profiles['paper'].seeds} seeds) or smoke "
        f"({profiles['smoke'].seeds} seed{'s' * (profiles['smoke'].seeds > 1)}, tiny budgets)",
    )  # fmt: skip
    parser.add_argument(
        "--envs", default=None,
        help=f"comma-separated subset of {','.join(ENV_NAMES)} (default: "
        f"{','.join(envs['paper'])} for paper, {','.join(envs['smoke'])} for smoke)",
    )  # fmt: skip
    parser.add_argument(
        "--seeds", default=None, help="N for seeds 1..N, or a list (default: the profile's)"
    )
    add_run_arguments(parser, profiles["smoke"].out)


@dataclass(frozen=True)
class Study:
    """A registered study: its profiles and the nodes it reaches on each."""

    name: str
    """Its module's name (``python -m studies.NAME``)."""
    profiles: dict[str, StudyProfile]
    """Its profiles, by name."""
    reachable: Callable[[str], list]
    """``reachable(profile)``: its nodes on that profile (what ``studies.cache prune`` keeps)."""


STUDIES: dict[str, Study] = {}
"""Every registered study, by name: each study module registers itself when imported
(:func:`register_study`); ``studies.cache``, above them all, imports every module."""


def register_study(name: str, profiles: dict[str, StudyProfile], reachable) -> Study:
    """Register a study whose nodes the cache keeps; returns its :class:`Study`."""
    STUDIES[name] = Study(name, profiles, reachable)
    return STUDIES[name]


def own_study_main(argv, *, prog: str, description: str, profiles, envs, run) -> int:
    """The command line of a study with profiles of its own: its flags, then ``run(args)``.

    A kill stops it as Ctrl-C does (:func:`interruptible`).
    """
    parser = Parser(prog=prog, description=description)
    add_own_profile_arguments(parser, profiles, envs)
    args = parser.parse_args(argv)
    return interruptible(lambda: run(args))


def every_node(
    profiles: dict[str, StudyProfile], build_nodes, profile: str, envs: Sequence[str] | None = None
) -> list:
    """Every node of a study on profile ``profile`` on ``envs`` (default: every setting)."""
    settings = profiles[profile]
    envs = list(ENV_NAMES if envs is None else envs)
    return build_nodes(settings, envs, list(range(1, settings.seeds + 1)))[0]


def add_run_arguments(parser: Parser, smoke_out: str) -> None:
    """The flags of how a study runs and where it writes: --jobs, --scheduler, --out, --quiet."""
    parser.add_argument(
        "--jobs", type=int, default=multiprocessing.cpu_count(),
        help="parallel worker processes, one torch thread each (default: the CPU count)",
    )  # fmt: skip
    parser.add_argument(
        "--scheduler", default=None,
        help="address of a dask.distributed scheduler (e.g. tcp://host:8786) to run the nodes "
        "on instead of local processes; workers need this package and a shared cache folder "
        "(README, 'A dask cluster'), which are checked before any node is sent",
    )  # fmt: skip
    parser.add_argument(
        "--workers-wait", type=float, default=WORKERS_WAIT, metavar="SECONDS",
        help=f"with --scheduler: how long to wait for a first worker, and for one to come "
        f"back when all are lost, before stopping with an error (default {WORKERS_WAIT:g})",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=None,
        help=f"folder for results/ and paper/ (default: the repository root for paper, "
        f"{smoke_out} for smoke, on their envs; on other envs runs/STUDY-PROFILE-ENVS)",
    )  # fmt: skip
    parser.add_argument("--quiet", action="store_true", help="no progress report on stderr")


def default_out(study: str, profile_name: str, profile: StudyProfile, envs, default_envs) -> Path:
    """Where a study writes without ``--out``: its profile's folder, named by its env set.

    On the profile's own envs, the profile's folder (the repository root for ``paper``);
    on others, ``runs/STUDY-PROFILE-ENVS`` (a digest of the envs where their names make
    no short folder name), so that a run on one's own envs never overwrites the tables
    of another.
    """
    if list(envs) == list(default_envs):
        return ROOT / profile.out
    names = "+".join(envs)
    plain = len(names) <= 80 and all(c.isalnum() or c in "-+._" for c in names)
    tag = names if plain else f"envs-{digest(list(envs), 10)}"
    return ROOT / "runs" / f"{study}-{profile_name}-{tag}"


def run_target(args, profile: StudyProfile, *, default: Path | None = None) -> tuple[Path, object]:
    """The output folder and dask client (or None) of :func:`add_run_arguments`' flags.

    Checked before any work: ``--jobs``, the scheduler reached, the outputs and the cache
    probed writable. ``default``: the folder without ``--out`` (:func:`default_out`).
    """
    if args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    if not args.workers_wait > 0 or args.workers_wait == float("inf"):
        raise UsageError(f"--workers-wait must be a positive number, got {args.workers_wait}")
    if args.scheduler is None and args.workers_wait != WORKERS_WAIT:
        raise UsageError("--workers-wait is read only with --scheduler")
    out = args.out if args.out is not None else default or ROOT / profile.out
    client = None
    if args.scheduler is not None:  # before anything is written; "" is refused there
        client = connect(args.scheduler, wait=args.workers_wait, progress=not args.quiet)
    writable_folder(out, "--out")
    writable_cache()
    return out, client


@dataclass(frozen=True)
class StudyRun:
    """A study with profiles of its own, run: what its flags chose and what came back."""

    profile: StudyProfile
    envs: list[str]
    seeds: list[int]
    out: Path
    nodes: list
    rows: list
    results: dict
    ran: list
    seconds: float

    def summary(self) -> str:
        """The command's last lines: how many nodes, how many run now, where the outputs went.

        Then a warning for each filtered result its filter left largely unsolved.
        """
        line = (
            f"{len(self.nodes)} nodes ({len(self.ran)} run now) -> {self.out / 'results'}, "
            f"{self.out / 'paper'}"
        )
        return "\n".join([line, *unsolved_warnings(self.nodes, self.results)])


def unsolved_warnings(nodes, results: dict) -> list[str]:
    """The warning of every node whose filter left too many states unsolved."""
    found = (unsolved_warning(results[n].get("unsolved_fraction"), n.name) for n in nodes)
    return [w for w in found if w is not None]


def run_own_study(args, profiles, envs, build_nodes, desc: str) -> StudyRun:
    """Run a study with profiles of its own, from :func:`add_own_profile_arguments`' flags.

    The flags are checked before any work; ``build_nodes(profile, envs, seeds)`` gives the
    nodes and rows, which run cached and resumable.
    """
    check_choice(args.profile, tuple(profiles), "profile")
    profile = profiles[args.profile]
    chosen = choose(args.envs, ENV_NAMES, "env") if args.envs else list(envs[args.profile])
    seeds = parse_seeds(args.seeds) if args.seeds else list(range(1, profile.seeds + 1))
    default = default_out(desc, args.profile, profile, chosen, envs[args.profile])
    out, client = run_target(args, profile, default=default)
    nodes, rows = build_nodes(profile, chosen, seeds)
    t0 = time.perf_counter()
    results, ran = run_study(
        nodes, study_cache(), jobs=args.jobs, client=client, progress=not args.quiet, desc=desc,
        workers_wait=args.workers_wait,
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    return StudyRun(profile, chosen, seeds, out, nodes, rows, results, ran, seconds)
