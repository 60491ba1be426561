"""The labelers' side of the preference store: leases, labels and undo.

:class:`LabelQueue` is a mixin of :class:`dip_core.store.PreferenceStore`; it relies on the store's
connection and its ``_read``/``_write`` transaction helpers. Queue order and lease rules are
described in the :mod:`dip_core.store` docstring.
"""

from __future__ import annotations

import math
import time
from typing import Literal

from dip_core.store.reads import PRECEDENCE
from dip_core.store.records import CHOICES, Query, StoreError, check_choice

_ELIGIBLE_SQL = """
SELECT p.id FROM pairs AS p
WHERE p.kind IN ({kinds}){with_clips}{one_pair}
  AND NOT EXISTS (
      SELECT 1 FROM leases AS le
      WHERE le.pair_id = p.id AND le.expires_at > :now AND le.labeler != :me)
  AND NOT EXISTS (
      SELECT 1 FROM live_labels AS l
      WHERE l.pair_id = p.id AND l.source IN ('human', 'teacher')
        AND (l.choice != 'skip' OR l.labeler = :me))
ORDER BY p.priority DESC, p.id
{limit}"""
"""THE rule of who may be given a pair (people and simulated teachers alike): it is of a kind
the caller asks for, nobody holds a lease on it, nobody holds a live answer on it, and the caller
has not skipped it. Every way to lease a pair goes through this one query."""
_WITH_CLIPS = """
  AND EXISTS (SELECT 1 FROM clips AS c WHERE c.segment_id = p.left_id)
  AND EXISTS (SELECT 1 FROM clips AS c WHERE c.segment_id = p.right_id)"""
_TIERS: tuple[tuple[Literal["pending", "review"], str], ...] = (
    ("pending", "'query', 'added'"),
    ("review", "'auto'"),
)
_PERSON_SOURCES = ("human", "teacher")


def _kinds_sql(kinds: tuple[str, ...]) -> str:
    allowed = ("query", "added", "auto")
    if not kinds or any(k not in allowed for k in kinds):
        raise StoreError(f"pair kinds must be some of {allowed}, got {kinds!r}")
    return ", ".join(f"'{k}'" for k in kinds)


def _eligible(
    kinds: str, with_clips: bool, *, one_pair: bool = False, limit: int | None = None
) -> str:
    return _ELIGIBLE_SQL.format(
        kinds=kinds,
        with_clips=_WITH_CLIPS if with_clips else "",
        one_pair="\n  AND p.id = :pair" if one_pair else "",
        limit="" if limit is None else f"LIMIT {int(limit)}",
    )


def _check_labeler(labeler_id: object) -> str:
    if not isinstance(labeler_id, str) or not labeler_id or labeler_id == "auto":
        raise StoreError(
            f"labeler_id must be a non-empty str other than 'auto', got {labeler_id!r}"
        )
    return labeler_id


def _check_seconds(value: object, what: str) -> float:
    if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise StoreError(f"{what} must be a positive number of seconds, got {value!r}")
    return float(value)


class LabelQueue:
    """Queue, lease and label methods of :class:`~dip_core.store.PreferenceStore`."""

    def next_query(
        self, labeler_id: str, lease_seconds: float = 120.0, *, with_clips: bool = False
    ) -> Query | None:
        """Lease the next pair to show ``labeler_id``; ``None`` when nothing is left for them.

        A labeler holds one lease at a time: while it holds one, this renews and returns that pair.
        ``with_clips`` (a person looking at a screen) serves only pairs whose two segments both
        have clips; a simulated teacher needs none.
        """
        _check_labeler(labeler_id)
        lease_seconds = _check_seconds(lease_seconds, "lease_seconds")
        leased = self._write(lambda: self._acquire(labeler_id, lease_seconds, with_clips))
        if leased is None:
            return None
        pair_id, _, now = leased
        return self._query(pair_id, labeler_id, now, lease_seconds)

    def _query(self, pair_id: int, labeler_id: str, now: float, lease_seconds: float) -> Query:
        """The leased pair with both segments (and clips) as a :class:`Query`."""
        with self.snapshot():
            pair = self._load_pairs([pair_id])[0]
            left = self._load_segment(pair.left_id, True)
            right = self._load_segment(pair.right_id, True)
        return Query(
            pair_id=pair_id,
            kind=pair.kind,
            left=left,
            right=right,
            auto_choice=pair.auto_choice,
            demo_side=pair.demo_side,
            priority=pair.priority,
            tier="review" if pair.kind == "auto" else "pending",
            labeler_id=labeler_id,
            leased_at=now,
            lease_expires=now + lease_seconds,
        )

    def _acquire(
        self, labeler_id: str, lease_seconds: float, with_clips: bool = False
    ) -> tuple[int, str, float] | None:
        now = time.time()  # taken inside the write lock: later than any earlier commit
        conn = self._conn
        conn.execute("DELETE FROM leases WHERE expires_at <= ? AND labeler != ?", (now, labeler_id))
        held = conn.execute(
            "SELECT l.pair_id, p.kind FROM leases AS l JOIN pairs AS p ON p.id = l.pair_id"
            " WHERE l.labeler = ?",
            (labeler_id,),
        ).fetchone()
        if held is not None and not self._answered_by(held[0], labeler_id):
            conn.execute(
                "UPDATE leases SET leased_at = ?, expires_at = ? WHERE labeler = ?",
                (now, now + lease_seconds, labeler_id),
            )
            return held[0], "review" if held[1] == "auto" else "pending", now
        conn.execute("DELETE FROM leases WHERE labeler = ?", (labeler_id,))
        for tier, kinds in _TIERS:
            row = conn.execute(
                _eligible(kinds, with_clips, limit=1), {"me": labeler_id, "now": now}
            ).fetchone()
            if row is not None:
                conn.execute(
                    "INSERT INTO leases (pair_id, labeler, leased_at, expires_at)"
                    " VALUES (?, ?, ?, ?)",
                    (row[0], labeler_id, now, now + lease_seconds),
                )
                return row[0], tier, now
        return None

    def answerable(
        self, labeler_id: str, *, kinds: tuple[str, ...] = ("query", "added")
    ) -> list[int]:
        """Ids of the pairs ``labeler_id`` may be given now (the queue's rule), best first.

        A scripted label source (the simulated teacher) picks among these in its own order and
        takes each with :meth:`lease`, as the queue would.
        """
        _check_labeler(labeler_id)
        sql = _eligible(_kinds_sql(kinds), False)
        rows = self._read(
            lambda: self._conn.execute(sql, {"me": labeler_id, "now": time.time()}).fetchall()
        )
        return [int(r[0]) for r in rows]

    def lease(self, pair_id: int, labeler_id: str, lease_seconds: float = 120.0) -> Query | None:
        """Lease pair ``pair_id`` to ``labeler_id`` if the queue's rule lets them have it now
        (``None`` otherwise: someone holds it or answered it). Drops the labeler's other lease."""
        _check_labeler(labeler_id)
        lease_seconds = _check_seconds(lease_seconds, "lease_seconds")

        def txn() -> float | None:
            now = time.time()
            conn = self._conn
            conn.execute("DELETE FROM leases WHERE expires_at <= ?", (now,))
            conn.execute("DELETE FROM leases WHERE labeler = ?", (labeler_id,))
            kinds = _kinds_sql(("query", "added", "auto"))
            row = conn.execute(
                _eligible(kinds, False, one_pair=True, limit=1),
                {"me": labeler_id, "now": now, "pair": int(pair_id)},
            ).fetchone()
            if row is None:
                return None
            conn.execute(
                "INSERT INTO leases (pair_id, labeler, leased_at, expires_at) VALUES (?, ?, ?, ?)",
                (int(pair_id), labeler_id, now, now + lease_seconds),
            )
            return now

        now = self._write(txn)
        if now is None:
            return None
        return self._query(int(pair_id), labeler_id, now, lease_seconds)

    def _answered_by(self, pair_id: int, labeler_id: str) -> bool:
        row = self._conn.execute(
            "SELECT 1 FROM live_labels WHERE pair_id = ? AND labeler = ? LIMIT 1",
            (pair_id, labeler_id),
        ).fetchone()
        return row is not None

    def _answered_by_another(self, pair_id: int, labeler_id: str) -> bool:
        """Whether a person other than ``labeler_id`` holds a live answer (not a skip) on the pair.

        Such a pair is never leased to ``labeler_id``: one pair, one person's answer.
        """
        row = self._conn.execute(
            "SELECT 1 FROM live_labels WHERE pair_id = ? AND labeler != ? AND choice != 'skip'"
            " AND source IN ('human', 'teacher') LIMIT 1",
            (pair_id, labeler_id),
        ).fetchone()
        return row is not None

    def release(self, labeler_id: str) -> None:
        """Drop the lease ``labeler_id`` holds, if any (e.g. its browser tab disconnected)."""
        _check_labeler(labeler_id)
        self._write(
            lambda: self._conn.execute("DELETE FROM leases WHERE labeler = ?", (labeler_id,))
        )

    def submit_label(
        self,
        pair_id: int,
        choice: str,
        *,
        source: Literal["human", "teacher"],
        labeler_id: str,
        shown_at: float,
        answered_at: float | None = None,
        require_lease: bool = True,
    ) -> int:
        """Append a label for a pair leased to ``labeler_id``; return its id once committed.

        Refused with a :class:`StoreError` (nothing written) if the pair is not leased to this
        labeler: a stale click cannot label a pair that was never shown. A simulated teacher that
        labels without the queue passes ``require_lease=False`` (a pair leased to someone else is
        still refused). ``answered_at`` defaults to the commit time. The lease ends with the label.
        """
        where = f"{self._path}: label for pair {pair_id}"
        check_choice(choice, CHOICES, what="field 'choice'", where=where)
        check_choice(source, _PERSON_SOURCES, what="field 'source'", where=where)
        _check_labeler(labeler_id)
        _check_seconds(shown_at, f"{where}: field 'shown_at'")
        if answered_at is not None:
            _check_seconds(answered_at, f"{where}: field 'answered_at'")

        def txn() -> int:
            self._check_lease(int(pair_id), labeler_id, require_lease, where)
            supersedes = None if choice == "skip" else self._effective_id(int(pair_id))
            label_id = self._next_id("labels")
            self._conn.execute(
                "INSERT INTO labels (id, pair_id, kind, choice, source, labeler, shown_at,"
                " answered_at, supersedes) VALUES (?, ?, 'label', ?, ?, ?, ?, ?, ?)",
                (
                    *(label_id, int(pair_id), choice, source, labeler_id, float(shown_at)),
                    *(time.time() if answered_at is None else float(answered_at), supersedes),
                ),
            )
            self._conn.execute(
                "DELETE FROM leases WHERE pair_id = ? AND labeler = ?", (int(pair_id), labeler_id)
            )
            return label_id

        return self._write(txn)

    def _check_lease(self, pair_id: int, labeler_id: str, required: bool, where: str) -> None:
        if self._conn.execute("SELECT 1 FROM pairs WHERE id = ?", (pair_id,)).fetchone() is None:
            raise StoreError(f"{where}: no pair with id {pair_id}")
        row = self._conn.execute(
            "SELECT labeler FROM leases WHERE pair_id = ?", (pair_id,)
        ).fetchone()
        holder = None if row is None else row[0]
        if holder == labeler_id or (holder is None and not required):
            return
        held = "is leased to nobody" if holder is None else "is leased to another labeler"
        raise StoreError(
            f"{where}: refused, the pair {held} (not to {labeler_id!r}); lease it with "
            "next_query() and label the pair it returns"
        )

    def _effective_id(self, pair_id: int) -> int | None:
        row = self._conn.execute(
            "SELECT id FROM live_labels WHERE pair_id = ? AND choice != 'skip'"
            f" ORDER BY {PRECEDENCE} LIMIT 1",
            (pair_id,),
        ).fetchone()
        return None if row is None else int(row[0])

    def undo_last(self, labeler_id: str, *, lease_seconds: float = 120.0) -> int | None:
        """Cancel ``labeler_id``'s newest live label by appending an undo row; return its id.

        ``None`` if the labeler has nothing left to undo. The undone pair is leased back to the
        labeler, so the next :meth:`next_query` shows it again, unless someone else holds it or
        has answered it since (e.g. after this labeler's skip).
        """
        _check_labeler(labeler_id)
        lease_seconds = _check_seconds(lease_seconds, "lease_seconds")

        def txn() -> int | None:
            now = time.time()
            row = self._conn.execute(
                "SELECT id, pair_id, source FROM live_labels WHERE labeler = ?"
                " ORDER BY id DESC LIMIT 1",
                (labeler_id,),
            ).fetchone()
            if row is None:
                return None
            undo_id = self._next_id("labels")
            self._conn.execute(
                "INSERT INTO labels (id, pair_id, kind, source, labeler, answered_at, undoes)"
                " VALUES (?, ?, 'undo', ?, ?, ?, ?)",
                (undo_id, row[1], row[2], labeler_id, now, row[0]),
            )
            self._conn.execute("DELETE FROM leases WHERE labeler = ?", (labeler_id,))
            if not self._answered_by_another(row[1], labeler_id):
                self._conn.execute(
                    "INSERT OR IGNORE INTO leases (pair_id, labeler, leased_at, expires_at)"
                    " VALUES (?, ?, ?, ?)",
                    (row[1], labeler_id, now, now + lease_seconds),
                )
            return undo_id

        return self._write(txn)
