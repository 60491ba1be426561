"""A run's folder: resolved config, metrics as JSON lines, checkpoints, store, summary.

Layout::

    <run>/config.json          TrainConfig (schema-versioned)
    <run>/metrics.jsonl        one JSON object per line, namespaced keys (episode/, losses/, ...)
    <run>/store.sqlite         the preference store (DIP-RL)
    <run>/checkpoints/latest.json   -> the newest complete checkpoint folder
    <run>/checkpoints/step_<N>/     agent.pt, reward.pt, replay.npz, state.json
    <run>/summary.json         final figures, written at the end

A checkpoint folder is complete before ``latest.json`` (written by atomic rename) points at it,
so a run killed at any moment resumes from its last complete checkpoint.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from dip_core.demos import write_atomic


class MetricsLog:
    """Append-only JSON-lines metrics; each line is flushed when written."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fh = open(path, "a")  # noqa: SIM115 - kept open for the run

    def write(self, step: int, values: dict[str, Any]) -> None:
        row = {"step": int(step), "time": round(time.time(), 3)}
        for key, value in values.items():
            row[key] = value.item() if isinstance(value, np.generic) else value
        self._fh.write(json.dumps(row) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    @staticmethod
    def read(path: Path) -> list[dict[str, Any]]:
        """All complete lines (a line cut by a crash is ignored)."""
        if not path.is_file():
            return []
        rows = []
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return rows

    @staticmethod
    def truncate_after(path: Path, step: int) -> None:
        """Drop lines logged after ``step`` (work a resumed run will redo)."""
        rows = [r for r in MetricsLog.read(path) if r.get("step", 0) <= step]
        write_atomic(path, "".join(json.dumps(r) + "\n" for r in rows))


class RunDir:
    """Paths of one run folder."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def store(self) -> Path:
        return self.root / "store.sqlite"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    def new_checkpoint(self, step: int) -> Path:
        path = self.checkpoints / f"step_{step:09d}.partial"
        if path.exists():
            shutil.rmtree(path)
        path.mkdir(parents=True)
        return path

    def commit_checkpoint(self, partial: Path, step: int, keep: int = 2) -> Path:
        """Make a written checkpoint the latest (atomically) and prune older ones."""
        final = partial.with_name(f"step_{step:09d}")
        if final.exists():
            shutil.rmtree(final)
        partial.rename(final)
        write_atomic(
            self.checkpoints / "latest.json", json.dumps({"step": step, "dir": final.name})
        )
        done = sorted(p for p in self.checkpoints.glob("step_*") if not p.name.endswith(".partial"))
        for old in done[:-keep]:
            shutil.rmtree(old, ignore_errors=True)
        return final

    def latest_checkpoint(self) -> Path | None:
        pointer = self.checkpoints / "latest.json"
        if not pointer.is_file():
            return None
        try:
            target = self.checkpoints / json.loads(pointer.read_text())["dir"]
        except (json.JSONDecodeError, KeyError) as exc:
            raise ValueError(f"{pointer}: corrupt checkpoint pointer ({exc})") from exc
        if not target.is_dir():
            raise ValueError(f"{pointer}: points at missing checkpoint {target}")
        return target

    def write_summary(self, summary: dict[str, Any]) -> None:
        write_atomic(self.summary, json.dumps(summary, indent=2))
