"""What every labelling session of one labeler server shares: the store, the view log, the
training run's metrics, the side randomisation and whether the labeler is invite-only."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np

from dip_core.store import PreferenceStore
from dip_core.task import TaskSpec
from labeler.metrics import MetricsTail
from labeler.viewlog import ViewLog

GENERIC_QUESTION = "Which clip is closer to doing the task well?"
"""Asked when the store names no task (a store written before task records existed)."""


@dataclasses.dataclass
class SessionContext:
    """What every session of one labeler server shares."""

    store: PreferenceStore
    views: ViewLog
    metrics: MetricsTail | None
    rng: np.random.Generator
    rng_lock: threading.Lock
    lease_seconds: float = 300.0
    invites: bool = False
    """Invite-only (:mod:`labeler.gate`): a person is who their invite token says, never a
    typed name."""
    sides: dict[tuple[str, int], bool] = dataclasses.field(default_factory=dict)
    """(labeler, pair) -> whether the pair was shown mirrored to that person."""
    _task: TaskSpec | None = None

    def task(self) -> TaskSpec | None:
        """The store's task record (action names, the question); ``None`` until a run or the
        server writes one."""
        if self._task is None:
            self._task = self.store.task()
        return self._task

    @property
    def question(self) -> str:
        task = self.task()
        return GENERIC_QUESTION if task is None else task.question

    @property
    def metric(self) -> str:
        task = self.task()
        return "return" if task is None else task.metric

    def flipped(self, labeler_id: str, pair_id: int) -> bool:
        """Whether to mirror the pair for this person: a fair coin the first time, the same
        answer after (an undone pair comes back with the clips where they were)."""
        with self.rng_lock:
            key = (labeler_id, pair_id)
            if key not in self.sides:
                self.sides[key] = bool(self.rng.random() < 0.5)
            return self.sides[key]
