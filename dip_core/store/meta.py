"""Resume marks, restore (import), the task record and summaries of the preference store.

:class:`StoreMeta` is a mixin of :class:`dip_core.store.PreferenceStore`, like
:class:`~dip_core.store.queue.LabelQueue`: it relies on the store's connection, its
``_read``/``_write`` transaction helpers, ``_next_id`` and ``_insert_segment_rows``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

from dip_core.store.reads import (
    LABEL_COLUMNS,
    load_answer_count,
    load_last_update,
    load_person_counts,
    load_stats,
)
from dip_core.store.records import (
    LabelRecord,
    PairRecord,
    PersonCounts,
    SegmentIn,
    StoreError,
    StoreStats,
)
from dip_core.task import TASK_META_KEY, TaskSpec


class StoreMeta:
    """Resume, restore, task-record and summary methods of :class:`~dip_core.store.PreferenceStore`."""

    # ----------------------------------------------------------------- resume

    def marks(self) -> dict[str, int]:
        """The largest segment, pair and label ids now in the store (a checkpoint keeps them)."""

        return self._read(
            lambda: {t: self._next_id(t) - 1 for t in ("segments", "pairs", "labels")}
        )

    def set_task(self, task: TaskSpec) -> None:
        """Record the task the store's pairs come from; the labeler reads its action names and
        question from here, so it needs no env code. A store keeps one task: a different one is
        refused (labels about one task say nothing about another)."""
        have = self.task()
        if have == task:
            return
        if have is not None:
            raise StoreError(
                f"{self.path}: field 'meta.task' is for env {have.env_id!r}"
                f" ({have.env_kwargs}), this run's task is {task.env_id!r} ({task.env_kwargs});"
                " use another store (--run-dir) for another task"
            )
        self._write(
            lambda: self._conn.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                (TASK_META_KEY, task.to_json()),
            )
        )

    def task(self) -> TaskSpec | None:
        """The task recorded by ``set_task`` (``None`` for a store no run has written to)."""
        row = self._read(
            lambda: (
                self._db()
                .execute("SELECT value FROM meta WHERE key = ?", (TASK_META_KEY,))
                .fetchone()
            )
        )
        if row is None:
            return None
        try:
            return TaskSpec.from_json(row[0])
        except ValueError as exc:
            raise StoreError(
                f"{self.path}: field 'meta.task' is not a valid task record ({exc})"
            ) from exc

    def bump_counter(self, key: str) -> int:
        """Add one to the counter ``key`` in the store's metadata; return the new value."""

        def txn() -> int:
            row = self._conn.execute(
                "SELECT CAST(value AS INTEGER) FROM meta WHERE key = ?", (f"counter:{key}",)
            ).fetchone()
            value = (0 if row is None else int(row[0])) + 1
            self._conn.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                (f"counter:{key}", str(value)),
            )
            return value

        return self._write(txn)

    def rewind(self, marks: dict[str, int]) -> tuple[int, int]:
        """Remove what a killed trainer wrote after ``marks`` (from :meth:`marks`) and no person
        has touched; return (pairs removed, pairs kept).

        A resumed run continues from a checkpoint and runs the rounds after it again, so the
        killed run's later auto-labelled pairs and queries would be trained on twice. Removed:
        pairs newer than the mark with no human or teacher label (even undone) and no lease,
        their auto labels, and newer segments no remaining pair uses (with their clips). A pair
        a person labelled is kept with its segments. This is the one place rows are deleted:
        what goes is the trainer's derived data, which the resumed run writes again.
        """

        def txn() -> tuple[int, int]:
            conn = self._conn
            for table in ("segments", "pairs", "labels"):  # ids are never reused
                conn.execute(
                    "INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)",
                    (f"high_water:{table}", str(self._next_id(table) - 1)),
                )
            newer = conn.execute(
                "SELECT count(*) FROM pairs WHERE id > ?", (marks["pairs"],)
            ).fetchone()[0]
            # Untouched by people: no human or teacher label and no lease (neither is deleted
            # below, so the same query names the same pairs before and after the labels go).
            untouched = (
                "SELECT p.id FROM pairs AS p WHERE p.id > ?"
                " AND NOT EXISTS (SELECT 1 FROM labels AS l WHERE l.pair_id = p.id"
                "                 AND l.source IN ('human', 'teacher'))"
                " AND NOT EXISTS (SELECT 1 FROM leases AS le WHERE le.pair_id = p.id)"
            )
            at = (marks["pairs"],)
            removed = conn.execute(f"SELECT count(*) FROM ({untouched}) AS u", at).fetchone()[0]
            conn.execute(f"DELETE FROM labels WHERE pair_id IN ({untouched})", at)
            conn.execute(f"DELETE FROM pairs WHERE id IN ({untouched})", at)
            orphans = (
                "SELECT s.id FROM segments AS s WHERE s.id > ?"
                " AND NOT EXISTS (SELECT 1 FROM pairs AS p"
                "                 WHERE p.left_id = s.id OR p.right_id = s.id)"
            )
            conn.execute(f"DELETE FROM clips WHERE segment_id IN ({orphans})", (marks["segments"],))
            conn.execute(f"DELETE FROM segments WHERE id IN ({orphans})", (marks["segments"],))
            return int(removed), int(newer - removed)

        return self._write(txn)

    def restore(
        self,
        segments: Sequence[tuple[int, SegmentIn]],
        pairs: Sequence[PairRecord],
        labels: Sequence[LabelRecord],
    ) -> None:
        """Fill an empty store with records keeping their ids (used by ``import_export``)."""

        def txn() -> None:
            if self._conn.execute("SELECT count(*) FROM segments").fetchone()[0]:
                raise StoreError(f"{self._path}: restore needs an empty store")
            self._insert_segment_rows(segments, time.time())
            self._conn.executemany(
                "INSERT INTO pairs (id, left_id, right_id, kind, demo_side, priority, created_at)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                [
                    (p.id, p.left_id, p.right_id, p.kind, p.demo_side, p.priority, p.created_at)
                    for p in pairs
                ],
            )
            self._conn.executemany(
                f"INSERT INTO labels ({LABEL_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [dataclasses.astuple(label)[:10] for label in sorted(labels, key=lambda r: r.id)],
            )

        self._write(txn)

    # ----------------------------------------------------------------- summaries

    def stats(self) -> StoreStats:
        """Counts, labels by source, human-vs-auto agreement and the last update time."""
        return self._read(lambda: load_stats(self._conn))

    def change_token(self) -> str | None:
        """The stamp every write transaction leaves (``None`` before the first write): while it
        is the same, :meth:`stats` and :meth:`person_counts` are too. One row read, where
        :meth:`stats` scans the store (~0.2 s at 20,000 pairs)."""
        return self._read(lambda: load_last_update(self._conn))

    def answer_count(self) -> int:
        """Answers of people and the teacher ever given (skips and re-answers included): one
        count, where :meth:`stats` scans the store."""
        return self._read(lambda: load_answer_count(self._conn))

    def person_counts(self, labeler_id: str) -> PersonCounts:
        """``labeler_id``'s live answers (and everyone's), for a labeller's status panel."""
        return self._read(lambda: load_person_counts(self._conn, labeler_id))

    def integrity_check(self) -> str:
        """``"ok"``, or the problems reported by sqlite's integrity and foreign-key checks (on
        PostgreSQL: missing store tables or unvalidated foreign keys)."""
        return self._read(lambda: "; ".join(self._txns.integrity_problems()) or "ok")
