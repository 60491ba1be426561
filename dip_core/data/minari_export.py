"""Export a demo dataset as a Minari dataset (the other direction:
:mod:`dip_core.data.minari_io`). Lossless: raw uint8 frames, the actions, the task rewards and
each episode's world or layout seed, with the dataset's own manifest in the metadata so that
an import gives back the same demos."""

from __future__ import annotations

import inspect
import os
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from dip_core.data.demos import MANIFEST_NAME, DatasetError, load_dataset
from dip_core.data.minari_io import (
    _DATASET_ID_RE,
    METADATA_KEY,
    _datasets_path,
    _minari,
    _minari_errors,
    validate_dataset_id,
)


def export_minari(
    dataset: str | Path,
    dataset_id: str,
    *,
    root: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Write a demo dataset as the Minari dataset ``dataset_id``; return its folder.

    Args:
        dataset: our dataset folder (``manifest.json`` + episodes); every episode is checked.
        dataset_id: ``(namespace/)name-vN``.
        root: Minari root to write into (``MINARI_DATASETS_PATH`` for the call only); default:
            Minari's own (``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``).
        overwrite: replace an existing Minari dataset with this id.

    Observations are ``Box(0, 255, (H, W, 3), uint8)`` stored raw (lossless), actions
    ``Discrete(len(action_names))``, ``task_reward`` the rewards, ``world_seed`` the episode
    seed. No env is created. The dataset is built under a hidden folder of the root and moved
    into place when complete, so a failure leaves an existing dataset with this id untouched.
    """
    dataset_id = validate_dataset_id(dataset_id)
    ds = load_dataset(dataset)
    m = ds.manifest
    if len(ds) == 0:
        raise DatasetError(f"{ds.root / MANIFEST_NAME}: the dataset has no episodes to export")
    minari = _minari()
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer
    from minari.namespace import create_namespace, list_local_namespaces
    from minari.storage import get_dataset_path

    n = len(m.action_names)
    obs_space = gym.spaces.Box(0, 255, tuple(m.obs_shape), np.uint8)
    kwargs: dict[str, Any] = {"data_format": "hdf5"}
    if "jpeg_encoding" in inspect.signature(minari.create_dataset_from_buffers).parameters:
        kwargs["jpeg_encoding"] = False  # JPEG is lossy; keep the frames exact
    description = (
        f"dip-rl demonstrations exported from {ds.root.name}: env {m.env_id}, {len(ds)} episodes,"
        f" {m.total_steps} steps, actions {list(m.action_names)}"
    )
    with _datasets_path(Path(root) if root is not None else None), _minari_errors():
        final = get_dataset_path(dataset_id)
        if final.exists() and not overwrite:
            raise FileExistsError(
                f"{final}: Minari dataset {dataset_id!r} already exists; replace it with"
                " --overwrite, or bump the version (-vN)"
            )
        staging = get_dataset_path() / f".dip-rl-export-{os.getpid()}"
        old = final.with_name(f".{final.name}.replaced-{os.getpid()}")
        shutil.rmtree(staging, ignore_errors=True)
        try:
            with _datasets_path(staging), warnings.catch_warnings():
                # Minari warns about every unset optional field (author, code_permalink, ...).
                warnings.filterwarnings("ignore", category=UserWarning, module=r"minari(\.|$)")
                mds = minari.create_dataset_from_buffers(
                    dataset_id=dataset_id,
                    buffer=[],
                    observation_space=obs_space,
                    action_space=gym.spaces.Discrete(n),
                    algorithm_name="dip-rl demos",
                    description=description,
                    **kwargs,
                )
                mds.storage.update_metadata(
                    {
                        METADATA_KEY: {
                            "env_id": m.env_id,
                            "env_config": m.env_config,
                            "kind": m.kind,
                            "action_names": list(m.action_names),
                            "obs_shape": list(m.obs_shape),
                        }
                    }
                )
                for entry in tqdm(m.episodes, desc="export", unit="ep", disable=not progress):
                    ep = ds.episode(entry.index)
                    if ep.actions.min() < 0 or ep.actions.max() >= n:
                        raise DatasetError(
                            f"{ds.root / entry.file}: field 'actions' has values outside"
                            f" 0..{n - 1} (the dataset's {n} action names)"
                        )
                    flags = np.zeros(ep.length, dtype=bool)
                    mds.update_dataset_from_buffer(
                        [
                            EpisodeBuffer(
                                seed=entry.world_seed,
                                observations=ep.frames,
                                actions=ep.actions,
                                rewards=ep.task_reward,
                                terminations=np.r_[flags[:-1], ep.terminated],
                                truncations=np.r_[flags[:-1], ep.truncated],
                            )
                        ]
                    )
            namespace = _DATASET_ID_RE.fullmatch(dataset_id)["namespace"]  # type: ignore[index]
            if namespace is not None and namespace not in list_local_namespaces():
                create_namespace(namespace)
            final.parent.mkdir(parents=True, exist_ok=True)
            if final.exists():
                os.replace(final, old)
            os.replace(staging / dataset_id, final)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
            shutil.rmtree(old, ignore_errors=True)
    return final
