"""Reading a training run's metrics JSONL for the labeler's status panel.

The trainer appends one JSON object per line. The labeler reads only these keys, declared in
:mod:`dip_core.run.metric_keys` (all optional; other keys and unparsable lines are ignored):

``step``
    Env step of the line (int).
``reward/acc_human``
    Reward-model accuracy on human-labelled pairs, in [0, 1].
``reward/retrained_at``
    Unix seconds when the reward model last finished retraining.
``reward/holdout_acc``, ``reward/acc_human_holdout``, ``reward/spearman``, ``reward/auc_has_log``,
``reward/agent_preferred``
    The reward diagnostics of the last round (:mod:`dip_core.reward.diagnostics`, held-out data only).
``reward/human_pairs``, ``reward/n_auto_holdout``, ``reward/n_human_holdout``,
``reward/n_segments``, ``reward/acc_auto_holdout``
    How many pairs or segments each rate rests on (shown beside it), and the auto-label accuracy.
``run/phase``
    ``last_round_done`` (no further reward round will use new answers), ``evaluating`` (the final
    evaluation), ``finished``.
``episode/<metric>``
    The task metric of a finished training episode (``episode/logs`` on TreeChop; the metric is
    named by the store's task record): a number (one episode) or a list of numbers (several
    episodes finished since the last line).

The file is read incrementally (only new complete lines), and read again from the start if it
was truncated or replaced.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
from pathlib import Path

from dip_core.run import metric_keys

logger = logging.getLogger(__name__)

MAX_EPISODES = 5000
"""Episodes kept for the plot (the oldest are dropped)."""


@dataclasses.dataclass(frozen=True)
class TrainingStatus:
    """What the metrics file said so far."""

    step: int | None = None
    """Newest ``step``."""
    acc_human: float | None = None
    """Newest ``reward/acc_human``."""
    retrained_at: float | None = None
    """Newest ``reward/retrained_at`` (unix seconds)."""
    holdout_acc: float | None = None
    """Newest ``reward/holdout_acc``: accuracy on the reward trainer's held-out pairs."""
    acc_human_holdout: float | None = None
    """Newest ``reward/acc_human_holdout``: accuracy on held-out human/teacher labels."""
    spearman: float | None = None
    """Newest ``reward/spearman``: learned vs true return of held-out agent segments."""
    auc_has_log: float | None = None
    """Newest ``reward/auc_has_log``: AUC of "the segment holds a log"."""
    agent_preferred: float | None = None
    """Newest ``reward/agent_preferred``: share of auto pairs where the model prefers the agent."""
    acc_auto_holdout: float | None = None
    """Newest ``reward/acc_auto_holdout``: accuracy on held-out auto-labelled pairs."""
    human_pairs: int | None = None
    """Person-labelled pairs behind ``acc_human``."""
    answers_trained: int | None = None
    """Newest ``reward/answers_trained``: people's answers the last refit trained on."""
    n_auto_holdout: int | None = None
    """Held-out auto pairs behind ``acc_auto_holdout``."""
    n_human_holdout: int | None = None
    """Held-out person pairs behind ``acc_human_holdout``."""
    n_segments: int | None = None
    """Held-out agent segments behind ``spearman`` and ``auc_has_log``."""
    phase: str = "training"
    """``training``, ``last_round_done``, ``evaluating`` or ``finished`` (``run/phase``)."""
    episode_returns: tuple[float, ...] = ()
    """The task metric (``episode/<metric>``, e.g. ``episode/logs``) per finished training
    episode, oldest first (at most MAX_EPISODES)."""


_KEYS = metric_keys.STATUS_KEYS
"""Metrics key -> (TrainingStatus field, type); the newest finite value wins."""


def _finite(value: object) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


class MetricsTail:
    """Follows a metrics JSONL file; :meth:`poll` returns the status so far."""

    def __init__(self, path: str | Path, metric: str = "logs") -> None:
        self.path = Path(path)
        self.metric_key = metric_keys.episode_key(metric)
        self._lock = threading.Lock()
        self._offset = 0
        self._inode: int | None = None
        self._status = TrainingStatus()
        self._logs: list[float] = []

    def poll(self) -> TrainingStatus:
        """Read lines appended since the last call (cheap if none)."""
        with self._lock:
            try:
                stat = self.path.stat()
            except FileNotFoundError:
                return self._status
            if stat.st_ino != self._inode or stat.st_size < self._offset:
                self._inode, self._offset = stat.st_ino, 0
                self._status, self._logs = TrainingStatus(), []
            if stat.st_size > self._offset:
                self._read_new()
            return self._status

    def _read_new(self) -> None:
        with self.path.open("rb") as f:
            f.seek(self._offset)
            chunk = f.read()
        end = chunk.rfind(b"\n") + 1  # a half-written last line waits for the next poll
        self._offset += end
        status = dataclasses.asdict(self._status)
        for raw in chunk[:end].splitlines():
            try:
                record = json.loads(raw)
            except ValueError:
                logger.debug("%s: skipping a line that is not JSON", self.path)
                continue
            if isinstance(record, dict):
                self._apply(record, status)
        del self._logs[:-MAX_EPISODES]
        status["episode_returns"] = tuple(self._logs)
        self._status = TrainingStatus(**status)

    def _apply(self, record: dict, status: dict) -> None:
        step = record.get("step")
        if isinstance(step, int) and not isinstance(step, bool):
            status["step"] = step
        for key, (field, cast) in _KEYS.items():
            value = _finite(record.get(key))
            if value is not None:
                status[field] = cast(value)
        phase = record.get(metric_keys.RUN_PHASE)
        if phase in metric_keys.PHASES:
            status["phase"] = phase
        logs = record.get(self.metric_key)
        values = logs if isinstance(logs, list) else [logs]
        self._logs.extend(v for v in map(_finite, values) if v is not None)
