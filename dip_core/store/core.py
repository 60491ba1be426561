"""The preference store: segments, pairs and labels in one SQLite file or PostgreSQL database.

The store is the only channel between the trainer (which adds auto-labelled demo-vs-agent pairs
and agent-vs-agent queries, and reads effective labels) and the labelers (people in the web UI or
a simulated teacher, which lease pairs and answer them). Any number of processes may open the same
file: writes are short ``BEGIN IMMEDIATE`` transactions in WAL mode, retried with exponential
backoff inside the store, so "database is locked" never reaches a caller. Every write method
returns only after its transaction committed (``synchronous=FULL``): an acknowledged label id
survives a killed process. :meth:`PreferenceStore.open` also takes a ``postgresql://`` URL, for
labellers on many hosts: the same tables, rules and errors (see :mod:`dip_core.store.pg`).

Tables (schema in :mod:`dip_core.store.schema`): ``segments`` (embeddings and actions as raw
little-endian blobs with dtype/shape columns; never pickle), ``clips`` (zlib-compressed frames,
bounded), ``pairs``, ``labels`` (append-only), ``leases`` and ``meta``.

Effective label
    The label the reward trainer reads for a pair: its newest live (not undone) label that is not
    ``skip``, by precedence **human > teacher > auto** (a human label always beats a teacher label,
    which always beats the auto label, whatever their order in time). A pair whose only labels are
    skips, or undone, has no effective label and is left out of
    :meth:`PreferenceStore.preference_data`.
    Labels are never updated or deleted: an undo is a row of kind ``undo`` that names the label it
    cancels, and ``supersedes`` records which effective label a new label replaced. The one
    exception is :meth:`PreferenceStore.rewind` on resume, which removes pairs (with their auto
    labels) a killed trainer made after its last checkpoint and no person touched.

Queue
    :meth:`PreferenceStore.next_query` serves, for labeler X: first ``query``/``added`` pairs that
    no person (human or teacher) has answered, then ``auto`` pairs no person has reviewed, each
    tier by descending priority, then oldest first. A skip does not count as an answer for the
    others: the pair stays in their queue. Pairs X answered (skip included) are not served to X
    again unless undone, and a pair leased to someone is served to nobody else. A labeler holds at
    most one lease; asking again while holding one renews and returns the same pair (a reloaded
    browser tab gets its pair back). An expired lease still counts until another labeler takes
    the pair. Undo leases the undone pair back to its labeler.

Clip store
    Clips are capped at ``clip_cap_bytes`` compressed bytes. When a write goes over the cap, the
    oldest clips (by segment id) are evicted first, except clips of segments in a pair that has a
    human label (even undone) or a lease; if only such clips remain the cap is exceeded, with a
    warning.

Preference data
    :meth:`PreferenceStore.preference_data` stacks effective labels into arrays; all selected
    segments must share one (L, D), else it raises a :class:`StoreError` naming the shapes (no
    padding: select same-length pairs with ``pair_ids``).

``task_return`` of a segment is EVALUATION ONLY (simulated teacher, diagnostics): the learner
never reads it and ``preference_data`` does not return it.

Export and import to a dataset folder (JSONL or Parquet) live in :mod:`dip_core.store.export`.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sqlite3
import threading
import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Literal, TypeVar

import numpy as np

import dip_core.store.pg as store_pg
import dip_core.store.schema as store_schema
import dip_core.store.urls as store_urls
from dip_core.reward.pairs import PreferenceData
from dip_core.store.invites import StoreInvites
from dip_core.store.meta import StoreMeta
from dip_core.store.pg import PgConnection
from dip_core.store.queue import LabelQueue
from dip_core.store.reads import (
    LABEL_COLUMNS,
    SegmentArrays,
    decode_array,
    effective_labels_sql,
    load_preference_data,
    shape_text,
)
from dip_core.store.records import (
    PAIR_KINDS,
    SIDES,
    LabelRecord,
    PairRecord,
    Segment,
    SegmentIn,
    StoreError,
    check_choice,
    check_pair,
    check_segments,
    demo_side_of,
)

logger = logging.getLogger(__name__)
T = TypeVar("T")

DEFAULT_CLIP_CAP_BYTES = 256 * 2**20
CLIP_ZLIB_LEVEL = 3
_SEGMENT_COLUMNS = (
    "id, source, episode, start, length, emb, emb_dtype, emb_shape, act, act_dtype, act_shape, "
    "task_return"
)
_PAIR_COLUMNS = "p.id, p.left_id, p.right_id, p.kind, p.demo_side, p.priority, p.created_at"
_PROTECTED_CLIPS_SQL = """
WITH keep AS (SELECT pair_id FROM labels WHERE source = 'human' UNION SELECT pair_id FROM leases)
SELECT left_id FROM pairs WHERE id IN (SELECT pair_id FROM keep)
UNION SELECT right_id FROM pairs WHERE id IN (SELECT pair_id FROM keep)
"""


def _label_from_row(row: Sequence, undone: bool = False) -> LabelRecord:
    return LabelRecord(*row, undone=undone)


class PreferenceStore(LabelQueue, StoreMeta, StoreInvites):
    """Preference pairs and their label history in one SQLite file or PostgreSQL database (see
    module docstring).

    Safe to share between threads (one lock per store object) and between processes (one store
    object each). Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        conn: sqlite3.Connection | PgConnection,
        path: Path | str,
        clip_cap_bytes: int,
        txns: store_schema.SqliteTransactions | PgConnection | None = None,
    ) -> None:
        """Use :meth:`open`."""
        self._conn = conn
        self._path = path
        self._txns = txns if txns is not None else store_schema.SqliteTransactions(conn, path)
        self._clip_cap = int(clip_cap_bytes)
        self._lock = threading.RLock()
        self._snapshot_depth = 0
        self._arrays: SegmentArrays = {}
        """Segment arrays read so far (for ``preference_data``: a reward round reads only the
        new segments' arrays)."""

    @classmethod
    def open(
        cls,
        path: str | Path,
        *,
        clip_cap_bytes: int = DEFAULT_CLIP_CAP_BYTES,
        create: bool = True,
    ) -> PreferenceStore:
        """Open the store at ``path`` (a SQLite file, or a ``postgresql://`` URL), migrating an
        older schema.

        With ``create`` (for writers that start a store: training, import) a missing file becomes
        a new store; without it a missing file is refused. Raises :class:`StoreError` (leaving the
        file exactly as found) for an empty, corrupt, truncated or foreign file, or one written by
        a newer dip-rl. A database given by URL must exist; with ``create`` an empty one (no
        tables) becomes a new store, and one holding other tables is refused.
        """
        if clip_cap_bytes < 0:
            raise StoreError(f"clip_cap_bytes must be >= 0, got {clip_cap_bytes}")
        if isinstance(path, str):
            path = store_urls.parse_location(path)
        if isinstance(path, str):
            conn = store_pg.open_database(path, create=create)
            return cls(conn, store_urls.display(path), clip_cap_bytes, conn)
        return cls(store_schema.open_database(path, create=create), path, clip_cap_bytes)

    @property
    def path(self) -> Path | str:
        """The store file (a :class:`~pathlib.Path`), or its PostgreSQL URL without password."""
        return self._path

    @property
    def backend(self) -> str:
        """``"sqlite"`` or ``"postgresql"``."""
        return "postgresql" if isinstance(self._conn, PgConnection) else "sqlite"

    def close(self) -> None:
        """Close the connection (idempotent)."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __enter__(self) -> PreferenceStore:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ----------------------------------------------------------------- transactions

    def _db(self):
        if self._conn is None:
            raise StoreError(f"{self._path}: the store is closed; open it again")
        return self._conn

    def _write(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` in one short write transaction; return after the commit."""

        def txn() -> T:
            result = fn()
            self._conn.execute(
                "INSERT OR REPLACE INTO meta (key, value) VALUES ('last_update', ?)",
                (repr(time.time()),),
            )
            return result

        with self._lock:
            if self._snapshot_depth:
                raise StoreError("cannot write inside PreferenceStore.snapshot()")
            self._db()
            return self._txns.write(txn)

    def _read(self, fn: Callable[[], T]) -> T:
        with self._lock:
            if self._snapshot_depth:
                return fn()
            self._db()
            return self._txns.read(fn)

    @contextlib.contextmanager
    def snapshot(self) -> Iterator[PreferenceStore]:
        """Make the reads inside the block see one consistent state (no writes allowed)."""
        with self._lock:
            self._db()
            self._txns.begin_snapshot()
            self._snapshot_depth += 1
            try:
                yield self
            finally:
                self._snapshot_depth -= 1
                self._txns.end_snapshot()

    def _next_id(self, table: str) -> int:
        """One past the largest id the table has ever held: ids removed by :meth:`rewind` are
        never handed out again."""
        row = self._conn.execute(
            f"SELECT coalesce((SELECT max(id) FROM {table}), 0),"
            " coalesce((SELECT CAST(value AS INTEGER) FROM meta WHERE key = ?), 0)",
            (f"high_water:{table}",),
        ).fetchone()
        return max(int(row[0]), int(row[1])) + 1

    # ----------------------------------------------------------------- segments

    def add_segments(self, segs: Sequence[SegmentIn]) -> list[int]:
        """Insert segments (and their clips) in one transaction; return their ids."""
        segs = check_segments(segs, "add_segments")
        return self._write(lambda: self._insert_segments(segs, time.time()))

    def _insert_segments(self, segs: Sequence[SegmentIn], now: float) -> list[int]:
        first = self._next_id("segments")
        ids = list(range(first, first + len(segs)))
        self._insert_segment_rows(list(zip(ids, segs, strict=True)), now)
        return ids

    def _insert_segment_rows(self, rows: Sequence[tuple[int, SegmentIn]], now: float) -> None:
        seg_rows = [
            (
                *(seg_id, s.source, s.episode, s.start, len(s.actions)),
                *(s.embeddings.astype("<f4", copy=False).tobytes(), "<f4"),
                shape_text(s.embeddings.shape),
                *(
                    s.actions.astype("<i8", copy=False).tobytes(),
                    "<i8",
                    shape_text(s.actions.shape),
                ),
                *(s.task_return, now),
            )
            for seg_id, s in rows
        ]
        self._conn.executemany(
            "INSERT INTO segments (id, source, episode, start, length, emb, emb_dtype, emb_shape,"
            " act, act_dtype, act_shape, task_return, created_at)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            seg_rows,
        )
        clip_rows = [
            (seg_id, "zlib", "|u1", shape_text(s.clip.shape), data, len(data))
            for seg_id, s in rows
            if s.clip is not None
            for data in [zlib.compress(s.clip.tobytes(), CLIP_ZLIB_LEVEL)]
        ]
        if clip_rows:
            self._conn.executemany(
                "INSERT INTO clips (segment_id, codec, dtype, shape, data, nbytes)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                clip_rows,
            )
            self._enforce_clip_cap()

    def _enforce_clip_cap(self) -> int:
        """Evict clips oldest first until under the cap, sparing protected ones."""
        total = int(self._conn.execute("SELECT coalesce(sum(nbytes), 0) FROM clips").fetchone()[0])
        if total <= self._clip_cap:
            return 0
        protected = {row[0] for row in self._conn.execute(_PROTECTED_CLIPS_SQL)}
        candidates = self._conn.execute(
            "SELECT segment_id, nbytes FROM clips ORDER BY segment_id"
        ).fetchall()
        evict: list[tuple[int]] = []
        for seg_id, nbytes in candidates:
            if total <= self._clip_cap:
                break
            if seg_id not in protected:
                evict.append((seg_id,))
                total -= nbytes
        self._conn.executemany("DELETE FROM clips WHERE segment_id = ?", evict)
        if total > self._clip_cap:
            logger.warning(
                "%s: protected clips hold %d bytes, over the cap of %d bytes",
                self._path,
                total,
                self._clip_cap,
            )
        return len(evict)

    def segment(self, seg_id: int, *, with_clip: bool = False) -> Segment:
        """Read one segment (with its clip frames if ``with_clip`` and stored)."""
        return self._read(lambda: self._load_segment(seg_id, with_clip))

    def segments(self, seg_ids: Sequence[int]) -> list[Segment]:
        """Read segments by id, in the order given (one read; no clips)."""
        ids = [int(i) for i in seg_ids]
        sql = (
            f"SELECT {_SEGMENT_COLUMNS} FROM segments WHERE id IN (SELECT value FROM json_each(?))"
        )

        def read() -> list[Segment]:
            rows = {r[0]: r for r in self._conn.execute(sql, (json.dumps(sorted(set(ids))),))}
            missing = sorted(set(ids) - rows.keys())
            if missing:
                raise StoreError(f"{self._path}: no segments with ids {missing[:10]}")
            return [self._segment_of(rows[i], None) for i in ids]

        return self._read(read)

    def _load_segment(self, seg_id: int, with_clip: bool) -> Segment:
        row = self._conn.execute(
            f"SELECT {_SEGMENT_COLUMNS} FROM segments WHERE id = ?", (int(seg_id),)
        ).fetchone()
        if row is None:
            raise StoreError(f"{self._path}: no segment with id {seg_id}")
        return self._segment_of(row, self._load_clip(seg_id) if with_clip else None)

    def _segment_of(self, row: Sequence, clip: np.ndarray | None) -> Segment:
        where = f"{self._path}: segment {row[0]}"
        emb = decode_array(row[5], row[6], row[7], where=f"{where}, field 'emb'")
        act = decode_array(row[8], row[9], row[10], where=f"{where}, field 'act'")
        return Segment(*row[:5], embeddings=emb, actions=act, task_return=row[11], clip=clip)

    def clip(self, seg_id: int) -> np.ndarray | None:
        """Frames of a segment, shape (L, H, W, 3) uint8, or ``None`` (never stored, or evicted)."""
        return self._read(lambda: self._load_clip(seg_id))

    def _load_clip(self, seg_id: int) -> np.ndarray | None:
        row = self._conn.execute(
            "SELECT codec, dtype, shape, data FROM clips WHERE segment_id = ?", (int(seg_id),)
        ).fetchone()
        if row is None:
            return None
        where = f"{self._path}: clip of segment {seg_id}"
        return decode_array(zlib.decompress(row[3]), row[1], row[2], where=where)

    def segment_ids(self) -> list[int]:
        """All segment ids, ascending."""
        return self._read(
            lambda: [r[0] for r in self._conn.execute("SELECT id FROM segments ORDER BY id")]
        )

    def segment_origins(self, seg_ids: Sequence[int]) -> dict[int, tuple[str, str, int, int]]:
        """``(source, episode, start, length)`` of each segment id (no arrays are read)."""
        ids = json.dumps(sorted({int(i) for i in seg_ids}))
        sql = (
            "SELECT id, source, episode, start, length FROM segments"
            " WHERE id IN (SELECT value FROM json_each(?))"
        )

        def read() -> dict[int, tuple[str, str, int, int]]:
            rows = self._conn.execute(sql, (ids,))
            return {r[0]: (r[1], r[2], int(r[3]), int(r[4])) for r in rows}

        return self._read(read)

    # ----------------------------------------------------------------- pairs

    def add_pairs(
        self,
        pairs: Sequence[tuple[int, int]],
        kind: Literal["auto", "query", "added"],
        *,
        auto_choice: Literal["left", "right"] | None = None,
        priority: float = 0.0,
    ) -> list[int]:
        """Insert pairs of stored segments (left id, right id); return their ids.

        ``auto`` pairs need ``auto_choice`` (the demo side) and get their auto label in the same
        transaction; ``query`` and ``added`` pairs take no auto label.
        """
        check_choice(kind, PAIR_KINDS, what="kind", where="add_pairs")
        if (kind == "auto") != (auto_choice is not None):
            raise StoreError(
                f"add_pairs: auto_choice is required for kind 'auto' and not allowed for "
                f"{kind!r} (got {auto_choice!r})"
            )
        if auto_choice is not None:
            check_choice(auto_choice, SIDES, what="auto_choice", where="add_pairs")
        pairs = [(int(a), int(b)) for a, b in pairs]
        choices = [auto_choice] * len(pairs)
        return self._write(lambda: self._insert_pairs(pairs, kind, choices, float(priority)))

    def _insert_pairs(
        self,
        pairs: Sequence[tuple[int, int]],
        kind: str,
        choices: Sequence[str | None],
        priority: float,
        sources: dict[int, str] | None = None,
    ) -> list[int]:
        if sources is None:
            sources = self._segment_sources({i for pair in pairs for i in pair})
        for index, (left, right) in enumerate(pairs):
            check_pair(index, left, right, sources, choices[index])
        now = time.time()
        first = self._next_id("pairs")
        ids = list(range(first, first + len(pairs)))
        rows = [
            (pid, left, right, kind, demo_side_of(sources[left], sources[right]), priority, now)
            for pid, (left, right) in zip(ids, pairs, strict=True)
        ]
        self._conn.executemany(
            "INSERT INTO pairs (id, left_id, right_id, kind, demo_side, priority, created_at)"
            " VALUES (?, ?, ?, ?, ?, ?, ?)",
            rows,
        )
        if kind == "auto":
            first_label = self._next_id("labels")
            self._conn.executemany(
                "INSERT INTO labels (id, pair_id, kind, choice, source, labeler, answered_at)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                [
                    (first_label + i, pid, "label", choices[i], "auto", "auto", now)
                    for i, pid in enumerate(ids)
                ],
            )
        return ids

    def _segment_sources(self, seg_ids: set[int]) -> dict[int, str]:
        rows = self._conn.execute(
            "SELECT id, source FROM segments WHERE id IN (SELECT value FROM json_each(?))",
            (json.dumps(sorted(seg_ids)),),
        )
        return dict(rows.fetchall())

    def add_auto_pairs(
        self,
        demo_segs: Sequence[SegmentIn],
        agent_segs: Sequence[SegmentIn],
        *,
        demo_side: Sequence[Literal["left", "right"]] | None = None,
        priority: float = 0.0,
    ) -> list[int]:
        """Insert demo and agent segments, pair them one to one and auto-label the demo preferred.

        One transaction (the trainer's fast path). ``demo_side[i]`` puts demo ``i`` on that side;
        by default the demo alternates left (even ``i``) and right (odd ``i``), so position bias
        can be measured. Returns the pair ids.
        """
        if len(demo_segs) != len(agent_segs):
            raise StoreError(
                f"add_auto_pairs: {len(demo_segs)} demo segments but {len(agent_segs)} agent "
                "segments; pass one agent segment per demo segment"
            )
        demo_segs = check_segments(demo_segs, "add_auto_pairs demo_segs")
        agent_segs = check_segments(agent_segs, "add_auto_pairs agent_segs")
        n = len(demo_segs)
        sides = list(demo_side) if demo_side is not None else [SIDES[i % 2] for i in range(n)]
        if len(sides) != n:
            raise StoreError(f"add_auto_pairs: demo_side has {len(sides)} entries, expected {n}")
        for i, (demo, agent, side) in enumerate(zip(demo_segs, agent_segs, sides, strict=True)):
            check_choice(side, SIDES, what="demo_side", where=f"add_auto_pairs pair {i}")
            if demo.source != "demo" or agent.source != "agent":
                raise StoreError(
                    f"add_auto_pairs pair {i}: demo_segs must have source 'demo' and agent_segs "
                    f"source 'agent', got {demo.source!r} and {agent.source!r}"
                )
        ordered: list[SegmentIn] = []
        for demo, agent, side in zip(demo_segs, agent_segs, sides, strict=True):
            ordered.extend((demo, agent) if side == "left" else (agent, demo))

        def txn() -> list[int]:
            seg_ids = self._insert_segments(ordered, time.time())
            sources = {seg_id: seg.source for seg_id, seg in zip(seg_ids, ordered, strict=True)}
            pairs = list(zip(seg_ids[0::2], seg_ids[1::2], strict=True))
            return self._insert_pairs(pairs, "auto", sides, float(priority), sources)

        return self._write(txn)

    def set_priorities(self, pair_ids: Sequence[int], priorities: Sequence[float]) -> None:
        """Set review priorities (higher is served to people first)."""
        if len(pair_ids) != len(priorities):
            raise StoreError(
                f"set_priorities: {len(pair_ids)} pair ids but {len(priorities)} priorities"
            )
        rows = [(float(p), int(i)) for i, p in zip(pair_ids, priorities, strict=True)]

        def txn() -> None:
            missing = sorted({i for _, i in rows} - self._pair_ids_known([i for _, i in rows]))
            if missing:
                raise StoreError(f"set_priorities: no pairs with ids {missing[:10]}")
            self._conn.executemany("UPDATE pairs SET priority = ? WHERE id = ?", rows)

        self._write(txn)

    def _pair_ids_known(self, pair_ids: Sequence[int]) -> set[int]:
        rows = self._conn.execute(
            "SELECT id FROM pairs WHERE id IN (SELECT value FROM json_each(?))",
            (json.dumps(list(pair_ids)),),
        )
        return {r[0] for r in rows}

    def pairs(self, pair_ids: Sequence[int] | None = None) -> list[PairRecord]:
        """Pairs with their auto and effective labels, by id (all pairs by default)."""
        return self._read(lambda: self._load_pairs(pair_ids))

    def pair(self, pair_id: int) -> PairRecord:
        """One pair (see :meth:`pairs`)."""
        found = self.pairs([pair_id])
        if not found:
            raise StoreError(f"{self._path}: no pair with id {pair_id}")
        return found[0]

    def _load_pairs(self, pair_ids: Sequence[int] | None) -> list[PairRecord]:
        where, params = "", ()
        if pair_ids is not None:
            where = "WHERE p.id IN (SELECT value FROM json_each(?))"
            params = (json.dumps([int(i) for i in pair_ids]),)
        effective = effective_labels_sql(where.replace("WHERE p.id", "AND pair_id"))
        rows = self._conn.execute(
            f"SELECT {_PAIR_COLUMNS}, a.choice, e.* FROM pairs AS p"
            " LEFT JOIN labels AS a ON a.pair_id = p.id AND a.source = 'auto' AND a.kind = 'label'"
            f" LEFT JOIN ({effective}) AS e ON e.pair_id = p.id {where} ORDER BY p.id",
            params * 2,
        )
        return [
            PairRecord(*r[:8], effective=_label_from_row(r[8:18]) if r[8] is not None else None)
            for r in rows
        ]

    # ----------------------------------------------------------------- labels

    def history(self, pair_id: int) -> list[LabelRecord]:
        """All label rows of a pair, oldest first, with ``undone`` filled in."""
        return self.histories([pair_id]).get(int(pair_id), [])

    def histories(self, pair_ids: Sequence[int] | None = None) -> dict[int, list[LabelRecord]]:
        """Label histories keyed by pair id (all pairs with labels by default)."""
        where, params = "", ()
        if pair_ids is not None:
            where = "WHERE l.pair_id IN (SELECT value FROM json_each(?))"
            params = (json.dumps([int(i) for i in pair_ids]),)
        sql = (
            f"SELECT {', '.join('l.' + c for c in LABEL_COLUMNS.split(', '))},"
            " EXISTS (SELECT 1 FROM labels AS u WHERE u.undoes = l.id)"
            f" FROM labels AS l {where} ORDER BY l.id"
        )

        def read() -> dict[int, list[LabelRecord]]:
            out: dict[int, list[LabelRecord]] = {}
            for row in self._conn.execute(sql, params):
                out.setdefault(row[1], []).append(_label_from_row(row[:10], bool(row[10])))
            return out

        return self._read(read)

    def preference_data(
        self, *, human_weight: float = 1.0, pair_ids: Sequence[int] | None = None
    ) -> PreferenceData:
        """Effective labels as arrays for the reward trainer, ordered by pair id.

        Pairs without an effective label (skip only) are excluded. All segments must share one
        length and embedding size; otherwise a :class:`StoreError` names the shapes found (select
        same-length pairs with ``pair_ids``).
        """
        return self._read(
            lambda: load_preference_data(
                self._conn, self._path, human_weight, pair_ids, self._arrays
            )
        )
