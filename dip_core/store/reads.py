"""Read-only queries of the preference store: effective labels as arrays, and summary stats."""

from __future__ import annotations

import functools
import json
import sqlite3
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dip_core.reward.pairs import PreferenceData
from dip_core.store.records import (
    LABEL_PRECEDENCE,
    TARGET_OF_CHOICE,
    PersonCounts,
    StoreError,
    StoreStats,
)

LABEL_COLUMNS = (
    "id, pair_id, kind, choice, source, labeler, shown_at, answered_at, supersedes, undoes"
)
_SOURCE_RANK = (
    "CASE source "
    + " ".join(f"WHEN '{s}' THEN {r}" for r, s in enumerate(LABEL_PRECEDENCE))
    + " END"
)
PRECEDENCE = f"{_SOURCE_RANK}, id DESC"
"""ORDER BY of a pair's live labels for the effective one: human > teacher > auto, newest first."""
_EFFECTIVE_BY_SOURCE_SQL = (
    f"SELECT best, count(*) FROM (SELECT min({_SOURCE_RANK}) AS best FROM live_labels"
    " WHERE choice != 'skip' GROUP BY pair_id) AS e GROUP BY best"
)
"""Pairs by the source of their effective label: the effective label is the newest of the
best-ranked source, so its source is each pair's best rank (a grouped index scan; ranking every
label with a window took 3.4x as long at 20,000 pairs)."""
_DATA_SQL = """
SELECT p.id, e.choice, e.source, p.left_id, p.right_id
FROM ({effective}) AS e
JOIN pairs AS p ON p.id = e.pair_id
{where}
ORDER BY p.id
"""
_ARRAYS_SQL = """
SELECT id, emb, emb_dtype, emb_shape, act, act_dtype FROM segments
WHERE id IN (SELECT value FROM json_each(?))
"""
SegmentArrays = dict[int, tuple[bytes, bytes, str]]
"""Raw embeddings (float32) and actions (int64) and the (L, D) shape of segments by id, as
stored (segments never change and ids are never reused, so a reader may keep them between
calls). Kept as bytes: joining bytes is ~10x faster than ``np.stack`` of arrays over them."""

_AGREEMENT_SQL = """
WITH human AS (
    SELECT pair_id, choice FROM (
        SELECT pair_id, choice, ROW_NUMBER() OVER (PARTITION BY pair_id ORDER BY id DESC) AS rank
        FROM live_labels WHERE source = 'human' AND choice != 'skip'
    ) AS ranked WHERE rank = 1
)
SELECT count(*), coalesce(sum(CASE WHEN human.choice = auto.choice THEN 1 ELSE 0 END), 0)
FROM human JOIN live_labels AS auto ON auto.pair_id = human.pair_id AND auto.source = 'auto'
"""


_WAITING_SQL = """
SELECT p.kind, count(*) FROM pairs AS p
WHERE EXISTS (SELECT 1 FROM clips AS c WHERE c.segment_id = p.left_id)
  AND EXISTS (SELECT 1 FROM clips AS c WHERE c.segment_id = p.right_id)
  AND NOT EXISTS (
      SELECT 1 FROM live_labels AS l
      WHERE l.pair_id = p.id AND l.source IN ('human', 'teacher') AND l.choice != 'skip')
GROUP BY p.kind
"""
"""Pairs per kind that wait for a person (``StoreStats.waiting_for_people``)."""


@functools.lru_cache(maxsize=256)
def shape_text(shape: tuple[int, ...]) -> str:
    """``"20,50"`` for shape (20, 50) (cached: a store sees few shapes)."""
    return ",".join(str(int(n)) for n in shape)


def decode_array(blob: bytes, dtype: str, shape: str, *, where: str) -> np.ndarray:
    """Decode a raw-bytes column (read-only array), checking its size against dtype and shape."""
    dims = tuple(int(n) for n in shape.split(",")) if shape else ()
    array = np.frombuffer(blob, dtype=np.dtype(dtype))
    if array.size != int(np.prod(dims)):
        raise StoreError(
            f"{where}: blob holds {array.size} values but its shape column says {dims}; the "
            "store is damaged, restore it from a backup or an export"
        )
    return array.reshape(dims)


def effective_labels_sql(condition: str = "") -> str:
    """Effective label rows (as the ``effective_labels`` view), optionally pre-filtered.

    ``condition`` (e.g. ``"AND pair_id IN (...)"``) filters live labels before the window, so a
    lookup of a few pairs uses the pair index instead of ranking every label in the store.
    """
    return (
        f"SELECT {LABEL_COLUMNS} FROM (SELECT {LABEL_COLUMNS}, ROW_NUMBER() OVER (PARTITION BY"
        f" pair_id ORDER BY {PRECEDENCE}) AS rank FROM live_labels WHERE choice != 'skip'"
        f" {condition}) AS ranked WHERE rank = 1"
    )


def load_preference_data(
    conn: sqlite3.Connection,
    path: Path,
    human_weight: float,
    pair_ids: Sequence[int] | None,
    arrays: SegmentArrays,
) -> PreferenceData:
    """Read effective labels and their segments (call inside a read transaction). Segment
    arrays come from ``arrays`` where it has them; the others are read and added to it."""
    if not np.isfinite(human_weight) or human_weight < 0:
        raise StoreError(f"preference_data: human_weight must be >= 0, got {human_weight!r}")
    where, params = "", ()
    if pair_ids is not None:
        where = "WHERE p.id IN (SELECT value FROM json_each(?))"
        params = (json.dumps([int(i) for i in pair_ids]),)
    rows = conn.execute(
        _DATA_SQL.format(effective=effective_labels_sql(), where=where), params
    ).fetchall()
    if not rows:
        empty = np.zeros((0, 0, 0), np.float32)
        return PreferenceData(
            left_emb=empty,
            left_act=np.zeros((0, 0), np.int64),
            right_emb=empty.copy(),
            right_act=np.zeros((0, 0), np.int64),
            target=np.zeros(0, np.float32),
            weight=np.zeros(0, np.float32),
            pair_ids=np.zeros(0, np.int64),
            label_source=np.zeros(0, "<U7"),
        )
    _read_arrays(conn, path, {s for r in rows for s in r[3:5]} - arrays.keys(), arrays)
    _check_uniform(rows, arrays, path)
    shape = tuple(int(n) for n in arrays[rows[0][3]][2].split(","))
    source = np.array([r[2] for r in rows], dtype="<U7")

    def stack(side: int, field: int, dtype: str, item: tuple[int, ...]) -> np.ndarray:
        """One writable (N, *item) array of a field of the pairs' left (3) or right (4) side."""
        joined = bytearray().join(arrays[r[side]][field] for r in rows)
        return np.frombuffer(joined, dtype=np.dtype(dtype)).reshape((len(rows), *item))

    return PreferenceData(
        left_emb=stack(3, 0, "<f4", shape),
        left_act=stack(3, 1, "<i8", shape[:1]),
        right_emb=stack(4, 0, "<f4", shape),
        right_act=stack(4, 1, "<i8", shape[:1]),
        target=np.array([TARGET_OF_CHOICE[r[1]] for r in rows], dtype=np.float32),
        weight=np.where(
            np.isin(source, ("human", "teacher")), np.float32(human_weight), np.float32(1.0)
        ).astype(np.float32),
        pair_ids=np.array([r[0] for r in rows], dtype=np.int64),
        label_source=source,
    )


def _read_arrays(
    conn: sqlite3.Connection, path: Path, seg_ids: set[int], arrays: SegmentArrays
) -> None:
    """Add the arrays of segments ``seg_ids`` to ``arrays``; refuse other dtypes."""
    if not seg_ids:
        return
    for seg_id, emb, emb_dtype, emb_shape, act, act_dtype in conn.execute(
        _ARRAYS_SQL, (json.dumps(sorted(seg_ids)),)
    ):
        if (emb_dtype, act_dtype) != ("<f4", "<i8"):
            raise StoreError(
                f"{path}: segment {seg_id}: arrays are stored as {emb_dtype}/{act_dtype}, expected"
                " <f4 embeddings and <i8 actions; re-add the segments"
            )
        arrays[seg_id] = (bytes(emb), bytes(act), emb_shape)


def _check_uniform(rows: list[tuple], arrays: SegmentArrays, path: Path) -> None:
    """All segments must have one (L, D); name the odd pairs otherwise."""
    shapes: dict[str, list[int]] = {}
    for r in rows:
        for seg_id in r[3:5]:
            shapes.setdefault(arrays[seg_id][2], []).append(r[0])
    if len(shapes) > 1:
        found = ", ".join(f"(L, D) = ({s}) in pairs {ids[:5]}" for s, ids in shapes.items())
        raise StoreError(
            f"{path}: preference_data needs one segment shape, found {found}; pass pair_ids "
            "to select pairs of one shape"
        )


def load_stats(conn: sqlite3.Connection) -> StoreStats:
    """Summary numbers (call inside a read transaction)."""

    def one(sql: str) -> object:
        return conn.execute(sql).fetchone()[0]

    def by(sql: str) -> dict[str, int]:
        return dict(conn.execute(sql).fetchall())

    effective = {
        LABEL_PRECEDENCE[int(rank)]: int(n) for rank, n in conn.execute(_EFFECTIVE_BY_SOURCE_SQL)
    }
    n_pairs = int(one("SELECT count(*) FROM pairs"))
    agree_n, agree_yes = conn.execute(_AGREEMENT_SQL).fetchone()
    last = load_last_update(conn)
    return StoreStats(
        segments=int(one("SELECT count(*) FROM segments")),
        pairs=n_pairs,
        pairs_by_kind=by("SELECT kind, count(*) FROM pairs GROUP BY kind"),
        labels_by_source=by(
            "SELECT source, count(*) FROM labels WHERE kind = 'label' GROUP BY source"
        ),
        undos=int(one("SELECT count(*) FROM labels WHERE kind = 'undo'")),
        effective_by_source=effective,
        unlabelled_pairs=n_pairs - sum(effective.values()),
        waiting_for_people=by(_WAITING_SQL),
        agreement=(int(agree_yes) / agree_n) if agree_n else None,
        agreement_pairs=int(agree_n),
        clips=int(one("SELECT count(*) FROM clips")),
        clip_bytes=int(one("SELECT coalesce(sum(nbytes), 0) FROM clips")),
        last_update=float(last) if last is not None else None,
    )


def load_answer_count(conn: sqlite3.Connection) -> int:
    """Answers people (and the teacher) ever gave, skips and re-answers included: it grows with
    each new one (call inside a read transaction)."""
    sql = "SELECT count(*) FROM labels WHERE kind = 'label' AND source != 'auto'"
    return int(conn.execute(sql).fetchone()[0])


def load_last_update(conn: sqlite3.Connection) -> str | None:
    """The stamp every write transaction leaves in ``meta`` (``None`` before the first write)."""
    row = conn.execute("SELECT value FROM meta WHERE key = 'last_update'").fetchone()
    return None if row is None else str(row[0])


_PERSON_SQL = """
SELECT count(*), sum(CASE WHEN choice = 'skip' THEN 1 ELSE 0 END), avg(answered_at - shown_at)
FROM live_labels
WHERE labeler = ? AND source = 'human' AND shown_at IS NOT NULL
"""
_TEAM_SQL = "SELECT count(*), count(DISTINCT labeler) FROM live_labels WHERE source = 'human'"


def load_person_counts(conn: sqlite3.Connection, labeler_id: str) -> PersonCounts:
    """One labeler's live human labels and everyone's (call inside a read transaction)."""
    n, skips, mean = conn.execute(_PERSON_SQL, (labeler_id,)).fetchone()
    team, people = conn.execute(_TEAM_SQL).fetchone()
    return PersonCounts(
        labels=int(n),
        seconds_per_label=None if mean is None else float(mean),
        skips=int(skips or 0),
        team_labels=int(team),
        people=int(people),
    )
