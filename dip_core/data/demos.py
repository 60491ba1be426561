"""The on-disk demonstration dataset: a typed, versioned manifest plus one ``.npz`` per episode.

Layout of a dataset folder::

    manifest.json                     DemoManifest (pydantic), written last and atomically
    episodes/episode_000000.npz       frames (T+1,H,W,3) uint8, actions (T,) int64,
                                      task_reward (T,) float32, terminated () bool, truncated () bool

Episodes are written to a temporary name and renamed, then the manifest is rewritten (also by
rename), so a crash mid-recording leaves every finished episode listed and readable. Files are
never pickled (``np.load(allow_pickle=False)``). Loading checks every file against the manifest
(size, checksum, shapes, dtypes, length, logs) and raises :class:`DatasetError` naming the file, the
field and what was expected; a failed load never writes to disk.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import time
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dip_core.versioned import read_versioned, validate

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
EPISODE_PATH = "episodes/episode_{index:06d}.npz"
_ARRAY_KEYS = ("frames", "actions", "task_reward", "terminated", "truncated")


class DatasetError(ValueError):
    """A dataset file is missing, corrupt or does not match what was expected."""


class EpisodeEntry(BaseModel):
    """One episode's line in the manifest."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    index: int = Field(ge=0)
    file: str
    """Path of the episode's ``.npz``, relative to the dataset folder."""
    length: int = Field(ge=1)
    """Number of steps T (actions); the file holds T+1 frames."""
    logs: int = Field(ge=0)
    """Task reward summed over the episode, rounded (logs collected on TreeChop)."""
    task_return: float | None = None
    """Task reward summed over the episode (datasets written before this field: see ``logs``)."""
    success: bool
    world_seed: int | None = None
    source: str = "expert"
    """Who acted: ``expert``, ``noisy-expert``, ``random``, ``crafter-import``, ..."""
    source_file: str | None = None
    """The file an imported episode came from (its name), ``None`` for recorded ones."""
    source_sha256: str | None = None
    """SHA-256 of that file: importing it again is recognised and skipped."""
    sha256: str
    bytes: int = Field(ge=0)


class DemoManifest(BaseModel):
    """The dataset's ``manifest.json``. Unknown keys are ignored (forward compatible)."""

    model_config = ConfigDict(frozen=True, extra="ignore")

    schema_version: int
    kind: Literal["task", "diverse"]
    """``task``: demonstrations of the task; ``diverse``: non-task frames for the autoencoder."""
    env_id: str
    env_config: dict[str, Any]
    obs_shape: tuple[int, int, int]
    action_names: tuple[str, ...]
    created: float
    episodes: tuple[EpisodeEntry, ...] = ()
    planned: int | None = None
    """Episodes the recording set out to make (None: imported, or recorded before this field).
    Fewer listed means the recording was interrupted; ``dip-rl train`` records the rest."""

    @property
    def unfinished(self) -> bool:
        """An interrupted recording: fewer episodes listed than planned."""
        return self.planned is not None and len(self.episodes) < self.planned

    @property
    def total_steps(self) -> int:
        return sum(e.length for e in self.episodes)

    def source_kinds(self) -> set[str]:
        """Who acted in the episodes (``expert``, ``minari-import``, ...)."""
        return {e.source for e in self.episodes}


@dataclasses.dataclass(frozen=True)
class Episode:
    """One recorded episode."""

    frames: np.ndarray
    """Observations, shape (T+1, H, W, 3), uint8; row 0 is the reset frame."""
    actions: np.ndarray
    """Actions, shape (T,), int64; ``actions[t]`` was taken in ``frames[t]``."""
    task_reward: np.ndarray
    """Task reward, shape (T,), float32 (evaluation only; never read by the learner)."""
    terminated: bool
    truncated: bool

    def __post_init__(self) -> None:
        f, a, r = self.frames, self.actions, self.task_reward
        if f.dtype != np.uint8 or f.ndim != 4 or f.shape[-1] != 3:
            raise ValueError(f"frames: expected (T+1,H,W,3) uint8, got {f.shape} {f.dtype}")
        if a.ndim != 1 or a.dtype != np.int64:
            raise ValueError(f"actions: expected (T,) int64, got {a.shape} {a.dtype}")
        if len(a) < 1 or len(f) != len(a) + 1 or r.shape != a.shape:
            raise ValueError(
                f"lengths: frames {len(f)}, actions {len(a)}, task_reward {len(r)};"
                " expected T+1, T (T >= 1), T"
            )

    @property
    def length(self) -> int:
        return len(self.actions)

    @property
    def logs(self) -> int:
        return int(round(float(self.task_reward.sum())))

    @property
    def ret(self) -> float:
        """The task metric: summed task reward (logs on TreeChop)."""
        return float(self.task_reward.sum())


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``data`` to a temporary file, fsync it and rename it over ``path``: a crash leaves
    either the old file or the new one, never half of one."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


@contextlib.contextmanager
def replacing_folder(out: Path) -> Iterator[Path]:
    """A temporary folder beside ``out`` to build a dataset in; on success it replaces ``out``
    (an existing one is swapped out, then removed), on an error it is removed and ``out`` is
    left as it was."""
    tmp = out.with_name(f".{out.name}.importing-{os.getpid()}")
    old = out.with_name(f".{out.name}.replaced-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        yield tmp
        if out.exists():
            os.replace(out, old)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)


class DemoWriter:
    """Writes a dataset one episode at a time; every finished episode survives a crash.

    Args:
        root: dataset folder (created). An existing dataset is appended to only if its env id,
            kind, settings and frame shape match; ``overwrite=True`` starts afresh instead.
        planned: how many episodes the recording will make (kept in the manifest, so an
            interrupted recording is known as one).
    """

    def __init__(
        self,
        root: str | Path,
        *,
        kind: Literal["task", "diverse"],
        env_id: str,
        env_config: Mapping[str, Any],
        obs_shape: tuple[int, int, int],
        action_names: tuple[str, ...],
        overwrite: bool = False,
        planned: int | None = None,
    ) -> None:
        self.root = Path(root)
        fresh = DemoManifest(
            schema_version=SCHEMA_VERSION,
            kind=kind,
            env_id=env_id,
            env_config=dict(env_config),
            obs_shape=obs_shape,
            action_names=action_names,
            created=time.time(),
        )
        manifest_path = self.root / MANIFEST_NAME
        if manifest_path.exists() and not overwrite:
            existing = load_manifest(self.root)
            check_matches(manifest_path, existing, fresh)
            self.manifest = existing
        else:
            if overwrite and (self.root / "episodes").exists():
                for old in (self.root / "episodes").glob("*.npz"):
                    old.unlink()
            self.manifest = fresh
        if planned is not None:
            self.manifest = self.manifest.model_copy(update={"planned": planned})
        (self.root / "episodes").mkdir(parents=True, exist_ok=True)
        self._flush_manifest()

    def __len__(self) -> int:
        return len(self.manifest.episodes)

    def append(
        self,
        episode: Episode,
        *,
        source: str = "expert",
        world_seed: int | None = None,
        source_file: str | None = None,
        source_sha256: str | None = None,
    ) -> EpisodeEntry:
        """Write one episode file, then list it in the manifest."""
        if episode.frames.shape[1:] != self.manifest.obs_shape:
            raise DatasetError(
                f"{self.root}: episode frames {episode.frames.shape[1:]} do not match the"
                f" dataset's obs_shape {self.manifest.obs_shape}"
            )
        index = len(self.manifest.episodes)
        rel = EPISODE_PATH.format(index=index)
        path = self.root / rel
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(
            tmp,
            frames=episode.frames,
            actions=episode.actions.astype(np.int64),
            task_reward=episode.task_reward.astype(np.float32),
            terminated=np.bool_(episode.terminated),
            truncated=np.bool_(episode.truncated),
        )
        os.replace(tmp, path)
        entry = EpisodeEntry(
            index=index,
            file=rel,
            length=episode.length,
            logs=max(0, episode.logs),
            task_return=episode.ret,
            success=bool(episode.terminated and episode.ret > 0),
            world_seed=world_seed,
            source=source,
            source_file=source_file,
            source_sha256=source_sha256,
            sha256=file_sha256(path),
            bytes=path.stat().st_size,
        )
        self.manifest = self.manifest.model_copy(
            update={"episodes": (*self.manifest.episodes, entry)}
        )
        self._flush_manifest()
        return entry

    def _flush_manifest(self) -> None:
        text = json.dumps(self.manifest.model_dump(mode="json"), indent=1)
        write_atomic(self.root / MANIFEST_NAME, text)


ADD_TO_OTHER_FIX = "write into another folder, or replace the dataset with --overwrite"
"""What to do when a recording or import would add to a dataset of another env or settings."""


def check_matches(
    path: Path,
    existing: DemoManifest,
    fresh: DemoManifest,
    *,
    what: str = "this recording",
    fields: tuple[str, ...] = ("kind", "env_id", "obs_shape", "action_names"),
) -> None:
    """Raise unless episodes like ``fresh``'s may be added to the dataset ``existing`` (its
    manifest at ``path``): same ``fields`` and the same settings for every key ``fresh`` has."""
    for field in fields:
        if getattr(existing, field) != getattr(fresh, field):
            raise DatasetError(
                f"{path}: field {field!r} is {getattr(existing, field)!r}, {what} has"
                f" {getattr(fresh, field)!r}; {ADD_TO_OTHER_FIX}"
            )
    check_env_config(path, existing.env_config, fresh.env_config, fix=ADD_TO_OTHER_FIX)


def check_env_config(
    path: Path,
    have: Mapping[str, Any],
    want: Mapping[str, Any],
    *,
    fix: str = "record demos with these settings (dip-rl demos record) or change the run's env"
    " settings",
) -> None:
    """Raise if any setting in ``want`` differs from ``have`` (the dataset's)."""
    for key, value in want.items():
        if key not in have or have[key] != value:
            raise DatasetError(
                f"{path}: field 'env_config.{key}' is {have.get(key, '<missing>')!r}, expected"
                f" {value!r}; {fix}"
            )


def check_demo_worlds(
    ds: DemoDataset,
    train_seeds: Sequence[int],
    heldout_seeds: Sequence[int],
    *,
    evaluated_only: Sequence[int] | None = None,
) -> None:
    """Raise unless every episode was recorded in a training world (a demo in a held-out world
    would leak the evaluation set into training).

    ``evaluated_only``: the seeds of every world the run evaluates on (held-out, validation);
    only episodes in one of them are refused (a dataset made elsewhere, whose other seeds
    need not be this run's training worlds; episodes without a seed are not known to be
    anywhere)."""
    mpath = ds.root / MANIFEST_NAME
    for entry in ds.manifest.episodes:
        seed = entry.world_seed
        if seed is not None and seed in train_seeds:
            continue
        if evaluated_only is not None and (seed is None or seed not in evaluated_only):
            continue
        held = seed in heldout_seeds
        if evaluated_only is not None and not held:
            raise DatasetError(
                f"{mpath}: field 'episodes[{entry.index}].world_seed' is {seed!r}, a validation"
                " world of this run; the run must not train on worlds it evaluates on: drop"
                " that episode or record demos for this run's worlds (dip-rl demos record)"
            )
        where = "a held-out world" if held else "outside the training worlds"
        span = f"{train_seeds[0]}-{train_seeds[-1]}"
        raise DatasetError(
            f"{mpath}: field 'episodes[{entry.index}].world_seed' is {seed!r}, {where}; the run"
            f" trains on worlds {span}: record demos for this run's worlds (dip-rl demos record)"
        )


def demo_score(manifest: DemoManifest, task: Any) -> dict[str, float | int]:
    """The demos' own score, as a run's evaluation reports the agent's: episodes, mean and
    max of the task's metric (``task``: a :class:`~dip_core.task.TaskSpec`) and the share of
    episodes that reach its success threshold."""
    values = [e.logs if e.task_return is None else e.task_return for e in manifest.episodes]
    m = task.metric
    return {
        "episodes": len(values),
        f"mean_{m}": float(np.mean(values)) if values else 0.0,
        f"max_{m}": float(max(values, default=0.0)),
        "success": float(np.mean([task.succeeded(v) for v in values])) if values else 0.0,
    }


RECORDER_SOURCES = frozenset({"expert", "noisy-expert", "random"})
"""Episode sources of dip-rl's own recorder (``dip-rl demos record``)."""


def open_run_demos(root: str | Path, env: Any) -> DemoDataset:
    """The demo dataset a run on ``env`` (an env config) trains on, checked: the same env id
    and frame shape, and, for demos recorded by dip-rl (here, or elsewhere and brought back:
    a Minari export and import keeps their settings and world seeds), the env settings and
    training worlds of this run. Demos made elsewhere with world or layout seeds are still
    refused where a seed is a world the run evaluates on. Reads the manifest and the episode
    files' sizes only: quick enough to run before anything slow."""
    root = Path(root)
    manifest = load_manifest(root)
    task = env.task()
    if manifest.env_id != task.env_id:
        raise DatasetError(
            f"{root / MANIFEST_NAME}: field 'env_id' is {manifest.env_id!r}, this run trains on"
            f" {task.env_id!r}; record demos of this env (dip-rl demos record --env ...) or set"
            " field 'demos'"
        )
    identity = env.demo_identity()
    ours = manifest.source_kinds() <= RECORDER_SOURCES or set(identity) <= set(manifest.env_config)
    ds = load_dataset(
        root, kind="task", obs_shape=env.obs_shape, env_config=identity if ours else None
    )
    evaluated = None if ours else (*env.heldout_seeds, *env.validation_seeds)
    check_demo_worlds(ds, env.train_seeds, env.heldout_seeds, evaluated_only=evaluated)
    return ds


def load_manifest(root: str | Path) -> DemoManifest:
    """Read and validate ``manifest.json`` (no episode files are opened)."""
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError(f"{path}: no dataset manifest here; record one with dip-rl demos record")
    fix = "the file is corrupt or from another dip-rl version: re-record the dataset"
    raw, _ = read_versioned(path, (SCHEMA_VERSION,), fix=fix, error=DatasetError)
    return validate(DemoManifest, raw, path, error=DatasetError)


class DemoDataset:
    """A loaded dataset: the manifest, with episodes read (and checked) on demand."""

    def __init__(self, root: str | Path, manifest: DemoManifest) -> None:
        self.root = Path(root)
        self.manifest = manifest

    def __len__(self) -> int:
        return len(self.manifest.episodes)

    def episode(self, index: int) -> Episode:
        entry = self.manifest.episodes[index]
        return _load_episode(self.root / entry.file, entry, self.manifest.obs_shape)

    def __iter__(self) -> Iterator[Episode]:
        return (self.episode(i) for i in range(len(self)))

    def frames(self, max_frames: int | None = None) -> np.ndarray:
        """All frames of all episodes, (N,H,W,3) uint8 (the first ``max_frames`` only)."""
        out: list[np.ndarray] = []
        total = 0
        for ep in self:
            out.append(ep.frames)
            total += len(ep.frames)
            if max_frames is not None and total >= max_frames:
                break
        frames = np.concatenate(out) if out else np.zeros((0, *self.manifest.obs_shape), np.uint8)
        return frames[:max_frames] if max_frames is not None else frames


def load_dataset(
    root: str | Path,
    *,
    kind: Literal["task", "diverse"] | None = None,
    env_config: Mapping[str, Any] | None = None,
    obs_shape: tuple[int, int, int] | None = None,
) -> DemoDataset:
    """Open a dataset and check it is what the caller expects (kind, env settings, frame shape).

    Every episode file is checked for presence and size here; contents are checked when read.
    """
    root = Path(root)
    manifest = load_manifest(root)
    mpath = root / MANIFEST_NAME
    if kind is not None and manifest.kind != kind:
        raise DatasetError(f"{mpath}: field 'kind' is {manifest.kind!r}, expected {kind!r}")
    if obs_shape is not None and tuple(manifest.obs_shape) != tuple(obs_shape):
        raise DatasetError(
            f"{mpath}: field 'obs_shape' is {manifest.obs_shape}, expected {tuple(obs_shape)};"
            " re-record the demos at this image size"
        )
    if env_config is not None:
        check_env_config(mpath, manifest.env_config, env_config)
    for entry in manifest.episodes:
        path = root / entry.file
        if not path.is_file():
            raise DatasetError(
                f"{path}: missing (listed in {mpath}, episodes[{entry.index}]); restore the file"
                " or re-record"
            )
        if path.stat().st_size != entry.bytes:
            raise DatasetError(
                f"{path}: field 'bytes' is {path.stat().st_size}, the manifest expects"
                f" {entry.bytes}: the file is truncated or was replaced; re-record it"
            )
    return DemoDataset(root, manifest)


def _load_episode(path: Path, entry: EpisodeEntry, obs_shape: tuple[int, ...]) -> Episode:
    if not path.is_file():
        raise DatasetError(f"{path}: missing; restore the file or re-record the dataset")
    if file_sha256(path) != entry.sha256:
        raise DatasetError(f"{path}: field 'sha256' does not match the manifest: file is corrupt")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in _ARRAY_KEYS if k not in npz.files]
            if missing:
                raise DatasetError(f"{path}: field {missing[0]!r} is missing from the episode")
            arrays = {k: npz[k] for k in _ARRAY_KEYS}
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise DatasetError(f"{path}: unreadable episode file ({exc}); re-record it") from exc
    _check_array(path, "frames", arrays["frames"], np.uint8, (entry.length + 1, *obs_shape))
    _check_array(path, "actions", arrays["actions"], np.int64, (entry.length,))
    _check_array(path, "task_reward", arrays["task_reward"], np.float32, (entry.length,))
    episode = Episode(
        frames=arrays["frames"],
        actions=arrays["actions"],
        task_reward=arrays["task_reward"],
        terminated=bool(arrays["terminated"]),
        truncated=bool(arrays["truncated"]),
    )
    if episode.logs != entry.logs:
        raise DatasetError(f"{path}: field 'logs' is {episode.logs}, manifest says {entry.logs}")
    return episode


def _check_array(
    path: Path, field: str, value: np.ndarray, dtype: Any, shape: tuple[int, ...]
) -> None:
    if value.dtype != dtype or value.shape != shape:
        raise DatasetError(
            f"{path}: field {field!r} is {value.shape} {value.dtype}, expected {shape}"
            f" {np.dtype(dtype)}"
        )
