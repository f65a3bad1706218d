"""What the cache holds, and which of it the current code's studies still reach.

    python -m studies.cache list               # every entry: kind, size, reached or not
    python -m studies.cache prune              # what prune would remove (removes nothing)
    python -m studies.cache prune --delete     # remove the entries no study reaches

An entry is a cached dataset (``data/ENV-KEY.pt``, its seal and lock), a study node's
folder (``ablation/ENV/KIND-sSEED-KEY``) or a compiled CasADi function
(``casadi/*.so``). A dataset or node is *reached* when a study of :data:`STUDIES` (the
ablation, fidelity, frontier and robustness studies) on one of its profiles (every env
and seed of the profile, with the profile's settings) would use it: a changed config
leaves the old entries unreached, and only unreached ones are pruned. Runs made with
settings changed on a study's command line (``--filter.alpha 10``, ``--seeds 20``) are
unreached too, so prune lists what it would remove unless told ``--delete``. Compiled functions are
listed, never pruned (they are keyed by the barrier's weights and cost seconds to
rebuild). Prune removes only what the toolkit wrote: nothing from a folder without the
``CACHEDIR.TAG`` every command writes at the cache's root, and no dataset without its seal
or node folder without a ``node.json`` it can read.
"""

from __future__ import annotations

import importlib
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from cbfirl.cli import Parser, check_cache_folders, guarded, writable_folder
from cbfirl.data import DataConfig, cache_path
from cbfirl.envs import ENV_NAMES
from cbfirl.io import CACHE_TAG, default_cache_dir, is_toolkit_cache, seal_path
from solvers.config import UsageError
from studies.command import STUDIES as REGISTERED
from studies.command import Study, choose
from studies.runner import study_cache


def every_study() -> dict[str, Study]:
    """Every study: each module of the ``studies`` package imported, so that it registers."""
    for module in sorted(Path(__file__).parent.glob("*.py")):
        if not module.stem.startswith("_") and module.stem != "cache":
            importlib.import_module(f"studies.{module.stem}")
    return REGISTERED


STUDIES = every_study()
"""The studies whose nodes prune keeps: every registered one (:func:`register_study`
of :mod:`studies.command`, which a study calls once in its module)."""
PROFILE_NAMES = tuple(dict.fromkeys(name for s in STUDIES.values() for name in s.profiles))
"""Every study profile's name."""


@dataclass(frozen=True)
class Entry:
    """One thing in the cache: its paths, what it is, its size, whether it is reached."""

    paths: tuple[Path, ...]
    kind: str
    description: str
    bytes: int
    reached: bool
    prunable: bool


def reached_paths(profiles: tuple[str, ...] = PROFILE_NAMES) -> set[Path]:
    """What the current code reaches: every study's nodes on ``profiles``, and more.

    More: each env's default data, that of ``python -m cbfirl.data`` and ``cbfirl.barrier``.
    """
    cache = study_cache()
    reached = {cache_path(DataConfig(env=env)) for env in ENV_NAMES}
    for study in STUDIES.values():
        for profile in profiles:
            if profile not in study.profiles:
                continue
            for node in study.reachable(profile):
                reached.add(node.folder(cache))
                if (artefact := node.artefact(cache)) is not None:  # a dataset is elsewhere
                    reached.add(artefact)
    return {p.resolve() for p in reached}


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size if path.exists() else 0


def _node_record(folder: Path) -> dict | None:
    """The ``node.json`` a study wrote in ``folder``, or None where there is none it wrote."""
    try:
        record = json.loads((folder / "node.json").read_text())
    except (OSError, ValueError):
        return None
    fields = ("kind", "env", "seed")
    return record if isinstance(record, dict) and all(k in record for k in fields) else None


def _readable_seal(path: Path) -> bool:
    """Whether ``path`` has the seal the toolkit writes beside it: a SHA-256 in hex."""
    try:
        text = seal_path(path).read_text().strip()
    except (OSError, UnicodeDecodeError):
        return False
    return len(text) == 64 and all(c in "0123456789abcdef" for c in text)


def _describe_node(folder: Path, record: dict | None) -> str:
    if record is None:
        return "no node.json a study wrote: kept, as not surely the toolkit's"
    done = "finished" if (folder / "result.json").exists() else "unfinished"
    return f"{record['kind']} {record['env']} seed {record['seed']}, {done}"


def entries(root: Path | None = None, profiles: tuple[str, ...] = PROFILE_NAMES) -> list[Entry]:
    """Every entry of the cache at ``root`` (default: the cache folder), sorted by path.

    An entry is reached when a study on one of ``profiles`` uses it.
    """
    root = Path(root or default_cache_dir())
    check_cache_folders(root)
    reached = reached_paths(profiles)
    ours = is_toolkit_cache(root)  # prune removes nothing from a folder it did not write
    found = []
    for data in sorted((root / "data").glob("*.pt")):
        extra = [
            p for p in (data.with_name(data.name + s) for s in (".sha256", ".lock")) if p.exists()
        ]
        hit = data.resolve() in reached
        sealed = _readable_seal(data)  # what the toolkit writes beside its datasets
        what = data.stem if sealed else f"{data.stem}, unsealed: kept, as not surely the toolkit's"
        size = sum(map(_size, (data, *extra)))
        found.append(Entry((data, *extra), "dataset", what, size, hit, ours and sealed))
    for folder in sorted((root / "ablation").glob("*/*")):
        if folder.is_dir():
            hit = folder.resolve() in reached
            record = _node_record(folder)
            what = _describe_node(folder, record)
            prunable = ours and record is not None
            found.append(Entry((folder,), "run", what, _size(folder), hit, prunable))
    for fn in sorted((root / "casadi").glob("*")):
        found.append(Entry((fn,), "compiled", fn.name, _size(fn), True, False))
    return found


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    parser = Parser(
        prog="python -m studies.cache",
        description="List the cache ($CBFIRL_CACHE or .cache/cbfirl) with each entry's size "
        "and whether the current code's studies reach it, or prune the entries none reaches.",
    )
    parser.add_argument("action", choices=["list", "prune"], help="list, or prune")
    parser.add_argument(
        "--profiles",
        default=None,
        help=f"comma-separated study profiles whose nodes count as reached (default all: "
        f"{','.join(PROFILE_NAMES)}); a node of none of them is unreached",
    )
    parser.add_argument("--delete", action="store_true", help="prune: remove the unreached entries")
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="prune: say what would go, remove nothing (what prune does without --delete)",
    )
    args = parser.parse_args(argv)
    return guarded(lambda: _run(args))


def _run(args) -> int:
    if args.delete and args.dry_run:
        raise UsageError("--delete and --dry-run contradict each other: give one")
    if args.delete and args.action != "prune":
        raise UsageError("--delete goes with prune")
    profiles = tuple(choose(args.profiles, PROFILE_NAMES, "profile"))
    found = entries(profiles=profiles)
    if args.action == "list":
        for e in found:
            state = "kept" if not e.prunable else "reached" if e.reached else "UNREACHED"
            print(
                f"{state:9s} {e.bytes / 1e6:9.1f} MB  {e.kind:8s} {e.paths[0]}  ({e.description})"
            )
        unreached = [e for e in found if not e.reached]
        print(
            f"{len(found)} entries, {sum(e.bytes for e in found) / 1e6:.1f} MB; "
            f"{len(unreached)} unreached, {sum(e.bytes for e in unreached) / 1e6:.1f} MB"
        )
        return 0
    root = default_cache_dir()
    if not is_toolkit_cache(root) and any(not e.reached for e in found):
        raise UsageError(
            f"{root} has no {CACHE_TAG}, which the toolkit writes in every cache it uses: "
            "it is not a cache of ours (an older one gets the tag from the next command run "
            "on it), so prune removes nothing from it"
        )
    gone = [e for e in found if e.prunable and not e.reached]
    if args.delete and gone:
        writable_folder(root, "the cache folder ($CBFIRL_CACHE)")
    for i, e in enumerate(gone):
        print(f"{'removing' if args.delete else 'would remove'} {e.paths[0]} ({e.description})")
        if args.delete:
            try:
                for p in e.paths:
                    shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
            except OSError as err:
                raise UsageError(
                    f"cannot remove {err.filename or e.paths[0]} ({err.strerror}); "
                    f"{i} of {len(gone)} unreached entries removed before it"
                ) from None
    verb = "freed" if args.delete else "would free"
    print(f"{len(gone)} entries, {verb} {sum(e.bytes for e in gone) / 1e6:.1f} MB")
    if gone and not args.delete:
        print("nothing removed: prune --delete removes them")
    return 0


if __name__ == "__main__":
    sys.exit(main())
