"""SQLite schema, migrations, safe opening and lock-retrying transactions of the preference store.

The schema version lives in ``PRAGMA user_version``; ``PRAGMA application_id`` marks the file as a
dip-rl store. ``MIGRATIONS[v]`` upgrades a file from version ``v - 1`` to ``v``; opening an older
file applies the missing steps in one transaction, and a file from a newer dip-rl is refused.
Before any write, an existing file is opened read-only and checked (header, ``quick_check``,
version), so a corrupt or foreign file is reported and left untouched.
"""

from __future__ import annotations

import logging
import random
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

from dip_core.store.records import StoreError

logger = logging.getLogger(__name__)

APPLICATION_ID = 0x44495052  # "DIPR"
SQLITE_HEADER = b"SQLite format 3\x00"
BUSY_TIMEOUT_S = 2.0
"""sqlite's own busy handler waits this long before the store's retry loop takes over."""
RETRY_DEADLINE_S = 120.0
"""Total time a transaction retries on a locked database before a StoreError is raised."""

T = TypeVar("T")

_SCHEMA_V1 = """
CREATE TABLE meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE segments (
    id          INTEGER PRIMARY KEY,
    source      TEXT    NOT NULL CHECK (source IN ('demo', 'agent')),
    episode     TEXT    NOT NULL,
    start       INTEGER NOT NULL,
    length      INTEGER NOT NULL CHECK (length > 0),
    emb         BLOB    NOT NULL,   -- raw little-endian bytes
    emb_dtype   TEXT    NOT NULL,   -- numpy dtype string, e.g. '<f4'
    emb_shape   TEXT    NOT NULL,   -- comma-separated, e.g. '20,50'
    act         BLOB    NOT NULL,
    act_dtype   TEXT    NOT NULL,   -- '<i8'
    act_shape   TEXT    NOT NULL,   -- '20'
    task_return REAL,               -- EVALUATION ONLY: never read by the learner
    created_at  REAL    NOT NULL
);
CREATE TABLE clips (
    segment_id INTEGER PRIMARY KEY REFERENCES segments(id),
    codec      TEXT    NOT NULL CHECK (codec IN ('zlib')),
    dtype      TEXT    NOT NULL,    -- '|u1'
    shape      TEXT    NOT NULL,    -- 'L,H,W,3'
    data       BLOB    NOT NULL,    -- zlib of the raw frame bytes
    nbytes     INTEGER NOT NULL     -- len(data): what the clip cap counts
);
CREATE TABLE pairs (
    id         INTEGER PRIMARY KEY,
    left_id    INTEGER NOT NULL REFERENCES segments(id),
    right_id   INTEGER NOT NULL REFERENCES segments(id),
    kind       TEXT    NOT NULL CHECK (kind IN ('auto', 'query', 'added')),
    demo_side  TEXT    CHECK (demo_side IN ('left', 'right')),
    priority   REAL    NOT NULL DEFAULT 0.0,
    created_at REAL    NOT NULL
);
CREATE INDEX pairs_by_priority ON pairs (priority DESC, id);
CREATE INDEX pairs_by_left ON pairs (left_id);
CREATE INDEX pairs_by_right ON pairs (right_id);
-- Append-only: rows are never updated or deleted. An undo is a row of kind 'undo'.
CREATE TABLE labels (
    id          INTEGER PRIMARY KEY,
    pair_id     INTEGER NOT NULL REFERENCES pairs(id),
    kind        TEXT    NOT NULL CHECK (kind IN ('label', 'undo')),
    choice      TEXT    CHECK (choice IN ('left', 'right', 'equal', 'skip')),
    source      TEXT    NOT NULL CHECK (source IN ('auto', 'human', 'teacher')),
    labeler     TEXT    NOT NULL,
    shown_at    REAL,
    answered_at REAL    NOT NULL,
    supersedes  INTEGER REFERENCES labels(id),
    undoes      INTEGER REFERENCES labels(id),
    CHECK ((kind = 'label' AND choice IS NOT NULL AND undoes IS NULL)
        OR (kind = 'undo' AND choice IS NULL AND undoes IS NOT NULL))
);
CREATE INDEX labels_by_pair ON labels (pair_id, source);
CREATE INDEX labels_by_labeler ON labels (labeler, id);
CREATE UNIQUE INDEX labels_by_undoes ON labels (undoes) WHERE undoes IS NOT NULL;
CREATE TABLE leases (
    pair_id    INTEGER PRIMARY KEY REFERENCES pairs(id),  -- one holder per pair
    labeler    TEXT    NOT NULL UNIQUE,                   -- one pair per labeler
    leased_at  REAL    NOT NULL,
    expires_at REAL    NOT NULL
);
-- Live (not undone) label rows.
CREATE VIEW live_labels AS
    SELECT l.* FROM labels AS l
    WHERE l.kind = 'label'
      AND NOT EXISTS (SELECT 1 FROM labels AS u WHERE u.undoes = l.id);
-- Effective label per pair: newest live non-skip label, human > teacher > auto (for ad-hoc
-- SQL; the code builds the same query in store_reads.effective_labels_sql).
CREATE VIEW effective_labels AS
    SELECT * FROM (
        SELECT live_labels.*, ROW_NUMBER() OVER (
            PARTITION BY pair_id
            ORDER BY CASE source WHEN 'human' THEN 0 WHEN 'teacher' THEN 1 ELSE 2 END, id DESC
        ) AS rank
        FROM live_labels WHERE choice != 'skip'
    ) WHERE rank = 1;
"""


def _migrate_to_v1(conn: sqlite3.Connection) -> None:
    """Create the first schema in an empty file."""
    for statement in _SCHEMA_V1.split(";\n"):
        if statement.strip():
            conn.execute(statement)


def _migrate_to_v2(conn: sqlite3.Connection) -> None:
    """Invites: remote labellers' personal links, kept as SHA-256 digests of their tokens."""
    conn.execute(
        "CREATE TABLE invites ("
        " name         TEXT PRIMARY KEY,"
        " token_sha256 TEXT NOT NULL UNIQUE,"
        " created_at   REAL NOT NULL,"
        " revoked_at   REAL)"
    )


def _migrate_to_v3(conn: sqlite3.Connection) -> None:
    """Nothing changes in a SQLite file. Version 3 is the PostgreSQL store's: there the
    references of pairs and labels are checked per statement instead of per row
    (:mod:`dip_core.store.pg`); SQLite's foreign keys are cheap and stay."""


MIGRATIONS: dict[int, Callable[[sqlite3.Connection], None]] = {
    1: _migrate_to_v1,
    2: _migrate_to_v2,
    3: _migrate_to_v3,
}
"""``MIGRATIONS[v]`` upgrades a store from schema ``v - 1`` to ``v``. Append, never edit."""


def schema_version() -> int:
    """The schema version this code writes."""
    return max(MIGRATIONS)


def is_locked_error(exc: BaseException) -> bool:
    """Whether ``exc`` is sqlite's transient "database is locked/busy" error."""
    text = str(exc).lower()
    return isinstance(exc, sqlite3.OperationalError) and ("locked" in text or "busy" in text)


def retry_locked(fn: Callable[[], T], path: Path) -> T:
    """Call ``fn`` until it does not fail with "database is locked", backing off exponentially."""
    delay, deadline = 0.002, time.monotonic() + RETRY_DEADLINE_S
    while True:
        try:
            return fn()
        except sqlite3.OperationalError as exc:
            if not is_locked_error(exc):
                raise
            if time.monotonic() > deadline:
                raise StoreError(
                    f"{path}: the store stayed locked for {RETRY_DEADLINE_S:.0f} s; another "
                    "process holds a write transaction open. Stop it, or retry later."
                ) from exc
            time.sleep(delay * (0.5 + random.random()))
            delay = min(delay * 2.0, 0.25)


def run_with_retry(conn: sqlite3.Connection, begin: str, fn: Callable[[], T], path: Path) -> T:
    """Run ``fn`` inside ``begin`` ... COMMIT, retrying with backoff while the file is locked.

    ``fn`` must only touch the database (it may run more than once). Returns after the commit.
    """

    def transaction() -> T:
        conn.execute(begin)
        try:
            result = fn()
            conn.execute("COMMIT")
            return result
        except BaseException:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise

    return retry_locked(transaction, path)


def connect(path: Path, *, read_only: bool = False) -> sqlite3.Connection:
    """Open a connection in manual-transaction mode with the store's pragmas."""
    uri = f"{path.resolve().as_uri()}?mode={'ro' if read_only else 'rwc'}"
    conn = sqlite3.connect(
        uri, uri=True, timeout=BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False
    )
    conn.execute("PRAGMA foreign_keys = ON")
    return conn


def _inspect(path: Path) -> int:
    """Check an existing file read-only; return its schema version (0: empty database)."""
    with path.open("rb") as fh:
        header = fh.read(len(SQLITE_HEADER))
    if header != SQLITE_HEADER:
        raise StoreError(
            f"{path}: not a SQLite preference store (bad header {header[:16]!r}): the file is "
            "corrupt or something else. Restore it from a backup or an export "
            "(`dip-rl import`), or choose another path."
        )
    conn = connect(path, read_only=True)

    def facts() -> tuple[list[str], int, int, int]:
        return (
            [row[0] for row in conn.execute("PRAGMA quick_check")],
            conn.execute("PRAGMA user_version").fetchone()[0],
            conn.execute("PRAGMA application_id").fetchone()[0],
            conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0],
        )

    try:
        problems, version, app_id, tables = retry_locked(facts, path)
    except sqlite3.DatabaseError as exc:
        raise StoreError(
            f"{path}: the store file is corrupt or truncated ({exc}). Restore it from a backup "
            "or an export (`dip-rl import`); the file was left unchanged."
        ) from exc
    finally:
        conn.close()
    if problems != ["ok"]:
        raise StoreError(
            f"{path}: integrity check failed ({'; '.join(problems[:3])}). Restore the store "
            "from a backup or an export; the file was left unchanged."
        )
    if tables and app_id != APPLICATION_ID:
        raise StoreError(
            f"{path}: a SQLite file but not a dip-rl preference store (application_id "
            f"{app_id:#x}); choose another path."
        )
    if version > schema_version():
        raise StoreError(
            f"{path}: schema version {version} was written by a newer dip-rl (this one reads up "
            f"to {schema_version()}); upgrade dip-rl to open it. The file was left unchanged."
        )
    return int(version)


def _inspect_leaving_no_trace(path: Path) -> int:
    """:func:`_inspect`, removing the ``-wal``/``-shm`` files SQLite made if the file is refused."""
    sidecars = [Path(f"{path}{suffix}") for suffix in ("-wal", "-shm")]
    existed = [p.exists() for p in sidecars]
    try:
        return _inspect(path)
    except StoreError:
        for sidecar, was_there in zip(sidecars, existed, strict=True):
            if not was_there:
                sidecar.unlink(missing_ok=True)
        raise


def open_database(path: Path, *, create: bool = True) -> sqlite3.Connection:
    """Open (creating or migrating as needed) the store at ``path``; return a connection.

    A new store is made only where no file exists and only with ``create``; an existing empty
    (0-byte) file is refused, never taken for a new store.
    """
    if path.is_dir():
        raise StoreError(f"{path}: is a folder, not a preference store file; pass the .sqlite file")
    if path.exists():
        if path.stat().st_size == 0:
            raise StoreError(
                f"{path}: the file is empty (0 bytes), not a preference store. Restore it from a "
                "backup or an export (`dip-rl import`), or delete it to let a training run start "
                "a new store; the file was left unchanged."
            )
        version = _inspect_leaving_no_trace(path)
    elif not create:
        raise StoreError(
            f"{path}: no preference store here; pass the file a training run writes "
            "(runs/<run>/store.sqlite) or one made by `dip-rl import`"
        )
    elif not path.parent.is_dir():
        raise StoreError(f"{path}: folder {path.parent} does not exist; create it first")
    else:
        version = 0
    conn = connect(path)
    try:
        retry_locked(lambda: conn.execute("PRAGMA journal_mode = WAL"), path)
        conn.execute("PRAGMA synchronous = FULL")
        if version < schema_version():
            run_with_retry(conn, "BEGIN IMMEDIATE", lambda: _migrate(conn, path), path)
    except BaseException:
        conn.close()
        raise
    return conn


def _migrate(conn: sqlite3.Connection, path: Path) -> None:
    # Re-read inside the write lock: another process may have migrated meanwhile.
    version = conn.execute("PRAGMA user_version").fetchone()[0]
    target = schema_version()
    for step in range(version + 1, target + 1):
        if version > 0:
            logger.info("%s: migrating preference store to schema %d", path, step)
        MIGRATIONS[step](conn)
    if version < target:
        conn.execute(f"PRAGMA user_version = {int(target)}")
        conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        conn.execute(
            "INSERT OR REPLACE INTO meta (key, value) VALUES ('schema_migrated_at', ?)",
            (repr(time.time()),),
        )


class SqliteTransactions:
    """The store's write, read and snapshot transactions on a SQLite connection (the
    PostgreSQL counterpart is :class:`dip_core.store.pg.PgConnection`)."""

    def __init__(self, conn: sqlite3.Connection, path: Path) -> None:
        self._conn = conn
        self._path = path

    def write(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` in one ``BEGIN IMMEDIATE`` transaction; return after the commit."""
        return run_with_retry(self._conn, "BEGIN IMMEDIATE", fn, self._path)

    def read(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` in one read transaction."""
        return run_with_retry(self._conn, "BEGIN", fn, self._path)

    def begin_snapshot(self) -> None:
        self._conn.execute("BEGIN")
        self._conn.execute("SELECT count(*) FROM meta").fetchone()  # start the read now

    def end_snapshot(self) -> None:
        self._conn.execute("COMMIT")

    def integrity_problems(self) -> list[str]:
        """What sqlite's integrity and foreign-key checks report."""
        problems = [r[0] for r in self._conn.execute("PRAGMA integrity_check")]
        problems = [p for p in problems if p != "ok"]
        for table, rowid, parent, _ in self._conn.execute("PRAGMA foreign_key_check"):
            problems.append(f"{table} row {rowid} refers to a missing {parent} row")
        return problems
