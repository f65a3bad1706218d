"""The demonstrations in the field's formats: NumPy archives, Minari datasets, imitation.

``export_npz`` and ``export_minari`` write a dataset's demonstrations episode by episode
(final observations included, the full states in ``infos["state"]`` of Minari's);
``to_trajectories`` gives imitation's ``TrajectoryWithRew`` objects. Minari and imitation
are optional: imported when asked for.
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from pathlib import Path

import gymnasium
import numpy as np

from cbfirl.cli import (
    writable_folder,
)
from cbfirl.data.sets import Dataset
from cbfirl.envs import (
    GYM_ID,
)
from cbfirl.io import (
    write_atomic,
)
from solvers.config import UsageError


def export_npz(data: Dataset, path: Path) -> None:
    """Write the demonstrations of ``data`` episode by episode to a NumPy ``.npz`` file.

    The arrays of :meth:`Dataset.episodes`, and ``config`` (the DataConfig, as JSON).
    """
    arrays = data.episodes()
    config = np.array(json.dumps(data.metadata["config"], sort_keys=True))
    write_atomic(Path(path), lambda f: np.savez_compressed(f, config=config, **arrays))


def load_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of :func:`export_npz` (``config`` as the JSON string)."""
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


EXPORTS = ("npz", "minari")
"""The formats of ``--export``."""


def minari_id(env: str) -> str:
    """The Minari dataset id of an env's expert demonstrations."""
    return f"cbfirl/{env}/expert-v0"


def export_minari(data: Dataset, *, root: Path | None = None):
    """Write the demonstrations of ``data`` as a Minari dataset, one episode each.

    The dataset is :func:`minari_id` of the env, under ``root`` (default: Minari's own
    store, ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``), replacing an earlier
    export; its env spec is the gymnasium id of :mod:`cbfirl.envs`, so that
    ``recover_environment()`` makes the env. Each episode holds the arrays of
    :meth:`Dataset.episodes`, zero rewards (demonstrations have none) and the full
    states as ``infos["state"]``; the DataConfig is in the description.
    Returns the :class:`minari.MinariDataset`.
    """
    minari = minari_module()
    from minari.data_collector import EpisodeBuffer

    config = data.metadata["config"]
    dataset_id = minari_id(config["env"])
    arrays = data.episodes()
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=arrays["observations"][i],
            actions=arrays["actions"][i],
            rewards=np.zeros(arrays["actions"].shape[1]),
            terminations=arrays["terminations"][i],
            truncations=arrays["truncations"][i],
            infos={"state": arrays["states"][i]},
        )
        for i in range(arrays["actions"].shape[0])
    ]
    with _minari_root(root):
        if dataset_id in minari.list_local_datasets():
            minari.delete_dataset(dataset_id)
        spec = gymnasium.spec(GYM_ID[config["env"]])
        try:
            # Minari asks for an author, an e-mail and a permalink; the DataConfig says more
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".* is set to None")
                return minari.create_dataset_from_buffers(
                    dataset_id,
                    buffers,
                    env=spec,
                    eval_env=spec,
                    algorithm_name="expert (LQR nominal + model-based safety shield)",
                    description="CBFIRL expert demonstrations; DataConfig "
                    + json.dumps(config, sort_keys=True),
                )
        except BaseException:  # no half-written dataset
            if dataset_id in minari.list_local_datasets():
                minari.delete_dataset(dataset_id)
            raise


def minari_root(root: Path | None = None) -> Path:
    """Where Minari keeps datasets (Minari's own rule).

    ``root``, else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``.
    """
    if root is not None:
        return Path(root)
    if (path := os.environ.get("MINARI_DATASETS_PATH")) is not None:
        return Path(path)
    return Path.home() / ".minari" / "datasets"


def check_export_targets(export: str, folder: Path | None, envs: list[str]) -> None:
    """A UsageError, before any work, where ``export`` cannot write an env's export.

    npz writes ``folder/ENV.npz``; minari the dataset folder of :func:`minari_id` under
    :func:`minari_root` of ``folder``.
    """
    if export == "npz":
        writable_folder(folder, "--export-dir")
        for env in envs:
            if (folder / f"{env}.npz").is_dir():
                raise UsageError(f"--export-dir: {folder / f'{env}.npz'} is a folder, not a file")
        return
    root = writable_folder(minari_root(folder), "the Minari datasets folder")
    for env in envs:
        parts = Path(minari_id(env)).parts
        for depth in range(1, len(parts) + 1):
            path = root.joinpath(*parts[:depth])
            if path.exists() and not path.is_dir():
                raise UsageError(
                    f"the Minari dataset {minari_id(env)} goes in {root / minari_id(env)}, "
                    f"but {path} is a file"
                )


def load_minari(env: str, *, root: Path | None = None) -> dict[str, np.ndarray]:
    """The arrays of :meth:`Dataset.episodes` from the Minari export of ``env``."""
    minari = minari_module()
    with _minari_root(root):
        dataset = minari.load_dataset(minari_id(env))
        episodes = list(dataset.iterate_episodes())
    return {
        "observations": np.stack([e.observations for e in episodes]),
        "states": np.stack([e.infos["state"] for e in episodes]),
        "actions": np.stack([e.actions for e in episodes]),
        "terminations": np.stack([e.terminations for e in episodes]),
        "truncations": np.stack([e.truncations for e in episodes]),
    }


def minari_module():
    """Minari, imported on first use; a UsageError naming the extra where it is missing."""
    try:
        import minari
    except ImportError:
        raise UsageError(
            "exporting to Minari needs the minari extra: pip install -e '.[minari]'"
        ) from None
    return minari


@contextlib.contextmanager
def _minari_root(root: Path | None):
    """``$MINARI_DATASETS_PATH`` set to ``root`` for the block (Minari reads it per call)."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def to_trajectories(data: Dataset) -> list:
    """The demonstrations as imitation's ``TrajectoryWithRew`` objects, one per episode.

    Observations with the final one, actions, zero rewards, ``terminal=False`` (every
    episode is truncated at the horizon) and each step's full state in ``infos``. Needs
    imitation (``make reference`` installs it beside the toolkit).
    """
    try:
        from imitation.data.types import TrajectoryWithRew
    except ImportError:
        raise UsageError(
            "imitation is not installed here; `make reference` builds .venv-reference with it"
        ) from None
    arrays = data.episodes()
    return [
        TrajectoryWithRew(
            obs=arrays["observations"][i],
            acts=arrays["actions"][i],
            infos=np.array([{"state": x} for x in arrays["states"][i, :-1]]),
            terminal=False,
            rews=np.zeros(arrays["actions"].shape[1], dtype=np.float32),
        )
        for i in range(arrays["actions"].shape[0])
    ]


