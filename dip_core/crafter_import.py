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
import zipfile
from pathlib import Path
from typing import Literal

import numpy as np
from crafter import constants
from tqdm import tqdm

from dip_core.demos import DatasetError, DemoWriter, Episode
from dip_core.env import ACTION_NAMES, CRAFTER_ACTIONS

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

    With ``on_unmapped='refuse'`` every file is checked before anything is written, so a refused
    import leaves ``out`` untouched.
    """
    files = sorted(Path(src).glob("*.npz"))
    if not files:
        raise DatasetError(f"{src}: no .npz recordings found (expected crafter.Recorder output)")
    converted = [
        (f, *convert_recording(f, logs_target=logs_target, on_unmapped=on_unmapped))
        for f in tqdm(files, desc="read", unit="file", disable=not progress)
    ]
    first = next((ep for _, ep, _ in converted if ep is not None), None)
    if first is None:
        raise DatasetError(f"{src}: every recording was dropped for unmapped actions")
    writer = DemoWriter(
        out,
        kind="task",
        env_id=IMPORT_ENV_ID,
        env_config={
            "world_seed": None,
            "size": int(first.frames.shape[1]),
            "logs_target": logs_target,
        },
        obs_shape=tuple(first.frames.shape[1:]),
        action_names=ACTION_NAMES,
        overwrite=overwrite,
    )
    unmapped: dict[str, int] = {}
    dropped: list[str] = []
    noop_steps = 0
    for f, episode, counts in converted:
        for k, v in counts.items():
            unmapped[k] = unmapped.get(k, 0) + v
        if episode is None:
            dropped.append(f.name)
            continue
        noop_steps += sum(counts.values())
        writer.append(episode, source="crafter-import")
    return ImportReport(
        imported=len(converted) - len(dropped),
        dropped=tuple(dropped),
        unmapped_steps=unmapped,
        replaced_with_noop=noop_steps,
    )
