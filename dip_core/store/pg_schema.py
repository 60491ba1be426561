"""The PostgreSQL store's tables and their migrations: the same schema versions as SQLite's
(:mod:`dip_core.store.schema`), written in PostgreSQL's types, with the reference checks that
run once per statement rather than once per row."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the connection runs these migrations: importing it here would be a cycle
    from dip_core.store.pg import PgConnection

_SCHEMA_V1 = """
CREATE TABLE meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE segments (
    id          BIGINT PRIMARY KEY,
    source      TEXT   NOT NULL CHECK (source IN ('demo', 'agent')),
    episode     TEXT   NOT NULL,
    start       BIGINT NOT NULL,
    length      BIGINT NOT NULL CHECK (length > 0),
    emb         BYTEA  NOT NULL,
    emb_dtype   TEXT   NOT NULL,
    emb_shape   TEXT   NOT NULL,
    act         BYTEA  NOT NULL,
    act_dtype   TEXT   NOT NULL,
    act_shape   TEXT   NOT NULL,
    task_return DOUBLE PRECISION,
    created_at  DOUBLE PRECISION NOT NULL
);
ALTER TABLE segments ALTER COLUMN emb SET STORAGE EXTERNAL;
ALTER TABLE segments ALTER COLUMN act SET STORAGE EXTERNAL;
ALTER TABLE segments SET (toast_tuple_target = 8160);
CREATE TABLE clips (
    segment_id BIGINT PRIMARY KEY REFERENCES segments(id),
    codec      TEXT   NOT NULL CHECK (codec IN ('zlib')),
    dtype      TEXT   NOT NULL,
    shape      TEXT   NOT NULL,
    data       BYTEA  NOT NULL,
    nbytes     BIGINT NOT NULL
);
ALTER TABLE clips ALTER COLUMN data SET STORAGE EXTERNAL;
CREATE TABLE pairs (
    id         BIGINT PRIMARY KEY,
    left_id    BIGINT NOT NULL REFERENCES segments(id),
    right_id   BIGINT NOT NULL REFERENCES segments(id),
    kind       TEXT   NOT NULL CHECK (kind IN ('auto', 'query', 'added')),
    demo_side  TEXT   CHECK (demo_side IN ('left', 'right')),
    priority   DOUBLE PRECISION NOT NULL DEFAULT 0.0,
    created_at DOUBLE PRECISION NOT NULL
);
CREATE INDEX pairs_by_priority ON pairs (priority DESC, id);
CREATE INDEX pairs_by_kind ON pairs (kind, priority DESC, id);
CREATE INDEX pairs_by_left ON pairs (left_id);
CREATE INDEX pairs_by_right ON pairs (right_id);
CREATE TABLE labels (
    id          BIGINT PRIMARY KEY,
    pair_id     BIGINT NOT NULL REFERENCES pairs(id),
    kind        TEXT   NOT NULL CHECK (kind IN ('label', 'undo')),
    choice      TEXT   CHECK (choice IN ('left', 'right', 'equal', 'skip')),
    source      TEXT   NOT NULL CHECK (source IN ('auto', 'human', 'teacher')),
    labeler     TEXT   NOT NULL,
    shown_at    DOUBLE PRECISION,
    answered_at DOUBLE PRECISION NOT NULL,
    supersedes  BIGINT REFERENCES labels(id),
    undoes      BIGINT REFERENCES labels(id),
    CHECK ((kind = 'label' AND choice IS NOT NULL AND undoes IS NULL)
        OR (kind = 'undo' AND choice IS NULL AND undoes IS NOT NULL))
);
CREATE INDEX labels_by_pair ON labels (pair_id, source);
CREATE INDEX labels_by_labeler ON labels (labeler, id);
CREATE UNIQUE INDEX labels_by_undoes ON labels (undoes) WHERE undoes IS NOT NULL;
CREATE TABLE leases (
    pair_id    BIGINT PRIMARY KEY REFERENCES pairs(id),
    labeler    TEXT   NOT NULL UNIQUE,
    leased_at  DOUBLE PRECISION NOT NULL,
    expires_at DOUBLE PRECISION NOT NULL
);
CREATE VIEW live_labels AS
    SELECT l.* FROM labels AS l
    WHERE l.kind = 'label'
      AND NOT EXISTS (SELECT 1 FROM labels AS u WHERE u.undoes = l.id);
CREATE VIEW effective_labels AS
    SELECT * FROM (
        SELECT live_labels.*, ROW_NUMBER() OVER (
            PARTITION BY pair_id
            ORDER BY CASE source WHEN 'human' THEN 0 WHEN 'teacher' THEN 1 ELSE 2 END, id DESC
        ) AS rank
        FROM live_labels WHERE choice != 'skip'
    ) AS ranked WHERE rank = 1;
"""


def _migrate_to_v1(conn: PgConnection) -> None:
    for statement in _SCHEMA_V1.split(";\n"):
        if statement.strip():
            conn.execute(statement)


def _migrate_to_v2(conn: PgConnection) -> None:
    conn.execute(
        "CREATE TABLE invites ("
        " name         TEXT PRIMARY KEY,"
        " token_sha256 TEXT NOT NULL UNIQUE,"
        " created_at   DOUBLE PRECISION NOT NULL,"
        " revoked_at   DOUBLE PRECISION)"
    )


_NAMED_BY = {  # parent table -> (child table, column) pairs naming its ids: checked per statement
    "segments": (("pairs", "left_id"), ("pairs", "right_id")),
    "pairs": (("labels", "pair_id"),),
}


def _statement_check(
    name: str, table: str, test: str, what: str, events: tuple[str, ...], rows: str = ""
) -> list[str]:
    """A PL/pgSQL function that fails with the foreign-key SQLSTATE (23503) where ``test``
    holds, and the triggers running it after each statement of ``events`` on ``table``
    (``rows``: the transition table it reads, e.g. ``NEW TABLE AS dip_new``)."""
    function = (
        f"CREATE FUNCTION dip_{name}() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN IF {test}"
        f' THEN RAISE foreign_key_violation USING MESSAGE = format(\'%s on table "{table}"'
        f" {what}', TG_OP); END IF; RETURN NULL; END $$"
    )
    referencing = f" REFERENCING {rows}" if rows else ""
    return [function] + [
        f"CREATE TRIGGER {name}_{event.lower()} AFTER {event} ON {table}{referencing}"
        f" FOR EACH STATEMENT EXECUTE FUNCTION dip_{name}()"
        for event in events
    ]


def _reference_checks() -> list[str]:
    """Statement-level triggers that keep the references of ``_NAMED_BY`` as foreign keys do.

    After each INSERT or UPDATE of a child table, every new row must name an existing parent;
    after each DELETE, UPDATE or TRUNCATE of a parent, no child may name a parent id that is
    gone. Each reference is its own ``EXISTS`` with a plain anti-join inside, so it is planned
    as index probes of the statement's rows (an ``OR`` inside one query was planned as a hash of
    the whole parent table, read every time)."""
    out = []
    for parent, refs in _NAMED_BY.items():
        children = sorted({c for c, _ in refs})
        for child in children:
            cols = [col for c, col in refs if c == child]
            dangling = " OR ".join(
                "EXISTS (SELECT 1 FROM dip_new AS n WHERE NOT EXISTS"
                f" (SELECT 1 FROM {parent} AS p WHERE p.id = n.{col}))"
                for col in cols
            )
            what = f'names a row of "{parent}" that does not exist ({", ".join(cols)})'
            out += _statement_check(
                f"{child}_name_{parent}", child, dangling, what, ("INSERT", "UPDATE"),
                "NEW TABLE AS dip_new",
            )  # fmt: skip
        gone = " OR ".join(
            f"EXISTS (SELECT 1 FROM dip_old AS o JOIN {child} AS c ON c.{col} = o.id"
            f" WHERE NOT EXISTS (SELECT 1 FROM {parent} AS p WHERE p.id = o.id))"
            for child, col in refs
        )
        named = ", ".join(f'"{c}"' for c in children)
        what = f"leaves rows of {named} naming a row that is gone"
        out += _statement_check(
            f"{parent}_still_named",
            parent,
            gone,
            what,
            ("DELETE", "UPDATE"),
            "OLD TABLE AS dip_old",
        )
        emptied = " OR ".join(f"EXISTS (SELECT 1 FROM {c})" for c in children)
        out += _statement_check(f"{parent}_cleared", parent, emptied, what, ("TRUNCATE",))
    return out


def _migrate_to_v3(conn: PgConnection) -> None:
    """The references of pairs to segments and of labels to pairs are checked once per
    statement instead of once per row: their foreign keys become the triggers of
    :func:`_reference_checks`. A row-level foreign key runs a query and locks the named row for
    every pair and label inserted; an auto-pair insert of 20,000 pairs spent ~0.9 s of ~6 s on
    them (``benchmarks/store_speed.py``). Every other reference keeps its foreign key. Unlike a
    foreign key the checks take no row locks, so two writers could race a delete against an
    insert; the store's writers hold its advisory lock and never delete a named row."""
    for child, col in sorted({ref for refs in _NAMED_BY.values() for ref in refs}):
        conn.execute(f"ALTER TABLE {child} DROP CONSTRAINT {child}_{col}_fkey")
    for statement in _reference_checks():
        conn.execute(statement)


MIGRATIONS: dict[int, Callable[[PgConnection], None]] = {
    1: _migrate_to_v1,
    2: _migrate_to_v2,
    3: _migrate_to_v3,
}
"""PostgreSQL's ``MIGRATIONS[v]``: the same versions as SQLite's, in PostgreSQL's types."""
STORE_TABLES = ("meta", "segments", "clips", "pairs", "labels", "leases", "invites")


def schema_version() -> int:
    """The schema version this code writes."""
    return max(MIGRATIONS)
