"""What every labelling session of one labeler server shares: the store, the view log, the
training run's metrics, the side randomisation and whether the labeler is invite-only."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np

from dip_core.store import PersonCounts, PreferenceStore, StoreStats
from dip_core.task import TaskSpec
from labeler.metrics import MetricsTail
from labeler.viewlog import ViewLog

GENERIC_QUESTION = "Which clip is closer to doing the task well?"
"""Asked when the store names no task (a store written before task records existed)."""
FIGURES_MAX_AGE_S = 30.0
"""Store figures are read again after this long even if the store's change stamp stayed."""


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
    _figures: dict[object, tuple[str | None, float, object]] = dataclasses.field(
        default_factory=dict
    )
    """Store figures of the status panels: key -> (change stamp, when read, value)."""
    _figures_lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)

    def stats(self) -> StoreStats:
        """The store's :meth:`~dip_core.store.PreferenceStore.stats`, read again only once the
        store changed (another process's writes included) and shared by every tab: each tab
        refreshes its panel every poll, and at 20,000 pairs one read takes ~0.2 s."""
        return self._cached("stats", self.store.stats)

    def person_counts(self, labeler_id: str) -> PersonCounts:
        """:meth:`~dip_core.store.PreferenceStore.person_counts`, cached as :meth:`stats` is."""
        return self._cached(("person", labeler_id), lambda: self.store.person_counts(labeler_id))

    def _cached(self, key: object, read):
        token, now = self.store.change_token(), time.monotonic()
        with self._figures_lock:
            hit = self._figures.get(key)
        if hit is not None and hit[0] == token and now - hit[1] < FIGURES_MAX_AGE_S:
            return hit[2]
        value = read()  # stamped with the token read before it: a write in between reads again
        with self._figures_lock:
            self._figures[key] = (token, now, value)
        return value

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
