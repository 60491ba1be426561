"""Import Crafter's own recordings (``crafter.Recorder``: one ``.npz`` per episode) as demos.

Crafter's recorder writes ``image (T+1,H,W,3)``, ``action (T+1,)`` (row 0 is filler for the reset
frame), ``reward``, ``done``, ``achievement_collect_wood (T+1,)`` and more; Crafter's published
human dataset has this format. Full-game actions 0-5 (noop, move_left, move_right, move_up,
move_down, do) map onto our six actions; the other eleven (sleep, place_*, make_*) have no
mapping, and how to treat a step that uses one is the caller's choice (``on_unmapped``).
Episodes are cut at the step that collects the ``logs_target``-th log (the task's termination).
"""

from __future__ import annotations

import dataclasses
import shutil
import zipfile
from pathlib import Path
from typing import Literal

import numpy as np
from crafter import constants
from tqdm import tqdm

from dip_core.data.demos import (
    MANIFEST_NAME,
    SCHEMA_VERSION,
    DatasetError,
    DemoManifest,
    DemoWriter,
    Episode,
    check_matches,
    file_sha256,
    load_manifest,
    replacing_folder,
)
from dip_core.envs.treechop.env import ACTION_NAMES, CRAFTER_ACTIONS

OnUnmapped = Literal["refuse", "noop", "drop-episode"]
IMPORT_ENV_ID = "crafter/Recorder"
_FULL_ACTIONS: tuple[str, ...] = tuple(constants.actions)
_MAP = {_FULL_ACTIONS.index(name): i for i, name in enumerate(CRAFTER_ACTIONS)}


@dataclasses.dataclass(frozen=True)
class ImportReport:
    """What an import did."""

    imported: int
    """Episodes written."""
    dropped: tuple[str, ...]
    """Files skipped because a step had an unmapped action (``on_unmapped='drop-episode'``)."""
    unmapped_steps: dict[str, int]
    """Full-game action name -> number of steps that used it (across all files read)."""
    replaced_with_noop: int
    """Steps whose unmapped action was replaced by noop (``on_unmapped='noop'``)."""
    already_imported: tuple[str, ...] = ()
    """Files skipped because the dataset already holds them (same SHA-256)."""


def _read_recording(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable Crafter recording ({exc})") from exc
    for key in ("image", "action", "achievement_collect_wood"):
        if key not in data:
            raise DatasetError(
                f"{path}: field {key!r} is missing; expected a file written by crafter.Recorder"
            )
    image, action = data["image"], data["action"]
    if image.ndim != 4 or image.shape[-1] != 3 or image.dtype != np.uint8:
        raise DatasetError(
            f"{path}: field 'image' is {image.shape} {image.dtype}, expected (T+1,H,W,3) uint8"
        )
    if len(image) < 2 or action.shape != (len(image),):
        raise DatasetError(
            f"{path}: field 'action' has shape {action.shape}, expected ({len(image)},) to match"
            " 'image' (row 0 is the reset frame)"
        )
    return data


def convert_recording(
    path: Path, *, logs_target: int = 4, on_unmapped: OnUnmapped = "refuse"
) -> tuple[Episode | None, dict[str, int]]:
    """One recording as an :class:`Episode` (``None`` when dropped) and its unmapped-action counts."""
    data = _read_recording(path)
    full = data["action"][1:].astype(np.int64)
    wood = data["achievement_collect_wood"].astype(np.int64)
    reward = np.diff(wood).clip(min=0).astype(np.float32)
    cum = np.cumsum(reward)
    hit = np.flatnonzero(cum >= logs_target)
    end = int(hit[0]) + 1 if len(hit) else len(full)
    full, reward = full[:end], reward[:end]
    mapped = np.array([_MAP.get(int(a), -1) for a in full], np.int64)
    bad = mapped < 0
    counts: dict[str, int] = {}
    for a in full[bad]:
        name = _FULL_ACTIONS[int(a)]
        counts[name] = counts.get(name, 0) + 1
    if bad.any():
        if on_unmapped == "refuse":
            steps = np.flatnonzero(bad)[:5].tolist()
            raise DatasetError(
                f"{path}: field 'action' has {int(bad.sum())} steps with actions outside the"
                f" six-action set ({counts}; first steps {steps}); pass --unmapped noop to"
                " replace them with noop, or --unmapped drop-episode to skip such files"
            )
        if on_unmapped == "drop-episode":
            return None, counts
        mapped[bad] = ACTION_NAMES.index("noop")
    episode = Episode(
        frames=np.ascontiguousarray(data["image"][: end + 1]),
        actions=mapped,
        task_reward=reward,
        terminated=bool(len(hit)),
        truncated=not len(hit),
    )
    return episode, counts


def _manifest(shape: tuple[int, ...], logs_target: int, size: object) -> DemoManifest:
    """The manifest fields of an import: what an existing dataset must match to be added to."""
    return DemoManifest(
        schema_version=SCHEMA_VERSION,
        kind="task",
        env_id=IMPORT_ENV_ID,
        env_config={"world_seed": None, "size": size, "logs_target": logs_target},
        obs_shape=shape,
        action_names=ACTION_NAMES,
        created=0.0,
    )


def import_crafter(
    src: str | Path,
    out: str | Path,
    *,
    logs_target: int = 4,
    on_unmapped: OnUnmapped = "refuse",
    overwrite: bool = False,
    progress: bool = True,
) -> ImportReport:
    """Convert every ``*.npz`` under ``src`` into a demo dataset at ``out``.

    Every file is read and checked before anything is written, and the dataset is built in a
    temporary folder that replaces ``out`` only when complete: a refused or interrupted import
    leaves ``out`` as it was. Into an existing dataset (without ``overwrite``) only files not
    imported before are added (recognised by their SHA-256, recorded in the manifest).
    """
    src, out = Path(src), Path(out)
    files = sorted(src.glob("*.npz"))
    if not files:
        raise DatasetError(f"{src}: no .npz recordings found (expected crafter.Recorder output)")
    existing = None if overwrite or not (out / MANIFEST_NAME).is_file() else load_manifest(out)
    if existing is not None:  # before any file is read: a dataset of another env is refused
        check_matches(
            out / MANIFEST_NAME,
            existing,
            _manifest(tuple(existing.obs_shape), logs_target, existing.env_config.get("size")),
            what="this import",
            fields=("kind", "env_id", "action_names"),
        )
    seen = {e.source_sha256 for e in existing.episodes} if existing is not None else set()
    digests = {f: file_sha256(f) for f in files}
    already = [f.name for f in files if digests[f] in seen]
    files = [f for f in files if digests[f] not in seen]
    converted = []
    with tqdm(files, desc="read", unit="file", disable=not progress) as bar:
        for f in bar:  # the bar ends its line before any error is printed
            converted.append(
                (f, *convert_recording(f, logs_target=logs_target, on_unmapped=on_unmapped))
            )
    kept = [(f, ep) for f, ep, _ in converted if ep is not None]
    if not kept and not already:
        raise DatasetError(f"{src}: every recording was dropped for unmapped actions")
    shape = tuple(existing.obs_shape) if existing is not None else None
    for f, episode in kept:
        shape = shape or tuple(episode.frames.shape[1:])
        if tuple(episode.frames.shape[1:]) != shape:
            first = "the dataset at " + str(out) if existing is not None else kept[0][0].name
            raise DatasetError(
                f"{f}: field 'image' has frames {tuple(episode.frames.shape[1:])}, but {first} "
                f"has {shape}; import recordings of one size into one dataset (nothing written)"
            )
    if kept:
        _write_dataset(out, existing, kept, shape, logs_target, digests)
    unmapped: dict[str, int] = {}
    for _, _, counts in converted:
        for k, v in counts.items():
            unmapped[k] = unmapped.get(k, 0) + v
    return ImportReport(
        imported=len(kept),
        dropped=tuple(f.name for f, ep, _ in converted if ep is None),
        unmapped_steps=unmapped,
        replaced_with_noop=sum(sum(c.values()) for _, ep, c in converted if ep is not None),
        already_imported=tuple(already),
    )


def _write_dataset(
    out: Path,
    existing: DemoManifest | None,
    episodes: list[tuple[Path, Episode]],
    shape: tuple[int, ...],
    logs_target: int,
    digests: dict[Path, str],
) -> None:
    """Build the dataset (existing episodes + new ones) in a temporary folder, then swap it in.

    ``digests``: each source file's SHA-256, recorded in the manifest."""
    if not out.parent.is_dir():
        raise DatasetError(f"{out}: folder {out.parent} does not exist; create it first")
    with replacing_folder(out) as tmp:
        if existing is not None:
            shutil.copytree(out, tmp)
        m = _manifest(shape, logs_target, int(shape[0]))
        writer = DemoWriter(
            tmp, kind=m.kind, env_id=m.env_id, env_config=m.env_config, obs_shape=m.obs_shape,
            action_names=m.action_names,
        )  # fmt: skip
        for f, episode in episodes:
            writer.append(
                episode, source="crafter-import", source_file=f.name, source_sha256=digests[f]
            )
