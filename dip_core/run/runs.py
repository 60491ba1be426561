"""A run's folder: resolved config, metrics as JSON lines, checkpoints, store, summary.

Layout::

    <run>/config.json          TrainConfig (schema-versioned)
    <run>/metrics.jsonl        one JSON object per line, namespaced keys (episode/, losses/, ...)
    <run>/tensorboard/         the same scalars as TensorBoard event files (only when the
                               optional ``tensorboard`` package is installed)
    <run>/store.sqlite         the preference store (DIP-RL), unless the run was given a
                               PostgreSQL store (``--store postgresql://...``), whose URL
    <run>/store.url            (without its password) is kept here for --resume
    <run>/checkpoints/latest.json   -> the newest complete checkpoint folder
    <run>/checkpoints/step_<N>/     agent.pt, reward.pt, replay.npz, state.json
    <run>/summary.json         final figures, written at the end

A checkpoint folder is complete before ``latest.json`` (written by atomic rename) points at it,
so a run killed at any moment resumes from its last complete checkpoint.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dip_core.data.demos import write_atomic

if TYPE_CHECKING:
    from tensorboard.summary.writer.event_file_writer import EventFileWriter

    from dip_core.store import PreferenceStore

logger = logging.getLogger(__name__)

TENSORBOARD_DIR = "tensorboard"
"""The folder (beside ``metrics.jsonl``) that holds a run's TensorBoard event files."""

TENSORBOARD_FLUSH_SECS = 30
"""How often the TensorBoard writer's background thread flushes its events to disk."""


class _TensorBoardWriter:
    """Scalars to a TensorBoard event file, one event per ``MetricsLog.write``.

    It uses tensorboard's own asynchronous writer (the one ``torch.utils.tensorboard`` wraps),
    about 4x cheaper a write than ``SummaryWriter.add_scalar`` per value. Constructing it
    imports tensorboard, and raises ImportError where that is not installed.
    """

    def __init__(self, log_dir: Path, purge_step: int) -> None:
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog
        from tensorboard.compat.proto.summary_pb2 import Summary
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = Event, Summary
        self._writer: EventFileWriter = EventFileWriter(
            str(log_dir), max_queue_size=1000, flush_secs=TENSORBOARD_FLUSH_SECS
        )
        # A session start: TensorBoard drops the events it has read at steps >= purge_step.
        start = SessionLog(status=SessionLog.START)
        self._writer.add_event(Event(step=purge_step, wall_time=time.time(), session_log=start))

    def write(self, step: int, wall_time: float, scalars: dict[str, float]) -> None:
        values = [self._summary.Value(tag=k, simple_value=v) for k, v in scalars.items()]
        summary = self._summary(value=values)
        self._writer.add_event(self._event(step=step, wall_time=wall_time, summary=summary))

    def close(self) -> None:
        self._writer.close()  # flushes


class MetricsLog:
    """Append-only JSON-lines metrics; each line is flushed when written.

    ``metrics.jsonl`` is the source of truth. When the optional ``tensorboard`` package is
    installed, every finite numeric value (int, float, bool, numpy scalar) is also written as a
    TensorBoard scalar, tag = its key, step = the line's step, into ``<run>/tensorboard/`` (so
    ``tensorboard --logdir runs/`` shows every run). Lists, strings, None, non-finite numbers
    and other values are skipped there (a list has no single value per step; it stays in the
    JSONL). The event file is flushed every ``TENSORBOARD_FLUSH_SECS`` seconds by a background
    thread and on ``close``. TensorBoard is a convenience: if its writer fails, a warning is
    logged once and the JSONL goes on alone.
    """

    def __init__(self, path: Path, tensorboard: bool | None = None) -> None:
        """Open ``path`` for appending.

        ``tensorboard``: None writes event files when the package is installed, False never,
        True always (a warning is logged if it cannot).
        """
        self.path = path
        self._fh = open(path, "a")  # noqa: SIM115 - kept open for the run
        self._tb: _TensorBoardWriter | None = None
        if tensorboard is not False:
            self._tb = self._open_tensorboard(required=tensorboard is True)

    @property
    def tensorboard_dir(self) -> Path:
        """Where this log's TensorBoard event files go."""
        return self.path.parent / TENSORBOARD_DIR

    def _open_tensorboard(self, required: bool) -> _TensorBoardWriter | None:
        log_dir = self.tensorboard_dir
        try:
            # A resumed run: truncate_after has dropped the JSONL lines the run will redo, so
            # events past the last step left are stale; the session start drops them. A new
            # run starts at 0 (nothing to drop): TensorBoard's Python loader takes a run's
            # first session start for its start and purges only at later ones.
            purge_step = 0
            if log_dir.is_dir() and any(log_dir.glob("events.out.tfevents.*")):
                steps = [r.get("step") for r in MetricsLog.read(self.path)]
                purge_step = max((s for s in steps if isinstance(s, int)), default=-1) + 1
            return _TensorBoardWriter(log_dir, purge_step)
        except ImportError as exc:  # the optional package is not installed
            if required:
                logger.warning("TensorBoard logging is off: %s", exc)
            return None
        except Exception as exc:  # noqa: BLE001 - TensorBoard must never stop a run
            logger.warning("TensorBoard logging is off: cannot write to %s (%s)", log_dir, exc)
            return None

    def write(self, step: int, values: dict[str, Any]) -> None:
        row = {"step": int(step), "time": round(time.time(), 3)}
        for key, value in values.items():
            row[key] = value.item() if isinstance(value, np.generic) else value
        self._fh.write(json.dumps(row) + "\n")
        self._fh.flush()
        if self._tb is not None:
            self._write_tensorboard(row)

    def _write_tensorboard(self, row: dict[str, Any]) -> None:
        assert self._tb is not None
        scalars = {}
        for key, value in row.items():
            scalar = None if key in ("step", "time") else _tb_scalar(value)
            if scalar is not None:
                scalars[key] = scalar
        if not scalars:
            return
        try:
            self._tb.write(row["step"], row["time"], scalars)
        except Exception as exc:  # noqa: BLE001 - TensorBoard must never stop a run
            logger.warning(
                "TensorBoard logging is off: writing to %s failed (%s); %s goes on",
                self.tensorboard_dir,
                exc,
                self.path.name,
            )
            self._close_tensorboard(quiet=True)  # warned once already

    def _close_tensorboard(self, quiet: bool = False) -> None:
        tb, self._tb = self._tb, None
        if tb is None:
            return
        try:
            tb.close()
        except Exception as exc:  # noqa: BLE001 - TensorBoard must never stop a run
            if not quiet:
                logger.warning("TensorBoard: closing %s failed (%s)", self.tensorboard_dir, exc)

    def close(self) -> None:
        self._fh.close()
        self._close_tensorboard()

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
        """Drop lines logged after ``step`` (work a resumed run will redo).

        Only the JSONL is rewritten. TensorBoard's event files are append-only: the next
        ``MetricsLog`` opened on this run starts its event file with a session start at one past
        the last step left here (what ``SummaryWriter``'s ``purge_step`` writes), so TensorBoard
        drops the stale events from that step on and shows the redone ones once.
        """
        rows = [r for r in MetricsLog.read(path) if r.get("step", 0) <= step]
        write_atomic(path, "".join(json.dumps(r) + "\n" for r in rows))


def _tb_scalar(value: Any) -> float | None:
    """A value's TensorBoard scalar: finite ints, floats, bools and numpy scalars; else None."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    elif isinstance(value, np.generic):
        value = value.item()
    if not isinstance(value, int | float):  # bool is an int
        return None
    try:
        scalar = float(value)
    except OverflowError:  # an int too large for a float
        return None
    return scalar if math.isfinite(scalar) else None


class RunDir:
    """Paths of one run folder."""

    def __init__(self, root: str | Path, *, store: str | Path | None = None) -> None:
        self.root = Path(root)
        self._store = store
        """The store the run was given (``--store``), if any."""

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def store(self) -> Path:
        return self.root / "store.sqlite"

    @property
    def store_url(self) -> Path:
        """Where a run on a PostgreSQL store keeps its URL (without the password)."""
        return self.root / "store.url"

    @property
    def encoder(self) -> Path:
        """The run's own copy of the frozen encoder it trained with (config and weights)."""
        return self.root / "encoder"

    def encoder_of(self, configured: str | Path) -> Path:
        """Where this run's encoder is: its own copy once the run has started (so a later
        ``pretrain-ae``, a move of the run folder or another working directory cannot change
        or lose it), else ``configured`` (the config's ``encoder``; runs made before the copy
        existed)."""
        if self.metrics.is_file() and (self.encoder / "config.json").is_file():
            return self.encoder
        return Path(configured)

    def keep_encoder(self, source: str | Path) -> None:
        """Copy the encoder in ``source`` into the run (``config.json`` last: a folder with
        one holds a complete encoder). Tens of kB; the decoder is not needed."""
        from dip_core.encoding.autoencoder import CONFIG_FILE, ENCODER_FILE

        self.encoder.mkdir(parents=True, exist_ok=True)
        (self.encoder / CONFIG_FILE).unlink(missing_ok=True)
        shutil.copyfile(Path(source) / ENCODER_FILE, self.encoder / ENCODER_FILE)
        write_atomic(self.encoder / CONFIG_FILE, (Path(source) / CONFIG_FILE).read_text())

    def store_location(self) -> Path | str:
        """The run's store: the one it was given, else the URL in ``store.url`` if the run has
        one, else ``store.sqlite``."""
        if self._store is not None:
            return self._store
        if self.store_url.is_file():
            return self.store_url.read_text().strip()
        return self.store

    def open_store(self, *, clip_cap_bytes: int) -> PreferenceStore:
        """Open (creating) the run's store; a PostgreSQL store's URL (without its password) is
        kept in ``store.url`` for a resume."""
        from dip_core.store import PreferenceStore

        store = PreferenceStore.open(self.store_location(), clip_cap_bytes=clip_cap_bytes)
        if store.backend == "postgresql":
            self.root.mkdir(parents=True, exist_ok=True)
            self.store_url.write_text(f"{store.path}\n")
        return store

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
