"""The PostgreSQL backend of the preference store: SQL dialect, connection, schema and migrations.

The store's SQL is written once, for SQLite; :func:`translate` turns each statement into
PostgreSQL (cached per statement text):

- ``?`` placeholders become ``%s`` and ``:name`` ones ``%(name)s``;
- ``INSERT OR REPLACE INTO t (k, a, b) VALUES (...)`` becomes an upsert on the first column
  (``ON CONFLICT (k) DO UPDATE SET a = EXCLUDED.a, b = EXCLUDED.b``): every table the store
  upserts into (``meta``, ``invites``) has its key first;
- ``INSERT OR IGNORE`` becomes ``ON CONFLICT DO NOTHING``;
- a JSON list of ids, ``SELECT value FROM json_each(?)``, is read with
  ``json_array_elements_text``; ``CAST(... AS INTEGER)`` becomes ``BIGINT``.

Transactions: SQLite serialises writers with ``BEGIN IMMEDIATE``; here every write transaction
takes one transaction-scoped advisory lock per database (``pg_advisory_xact_lock``) first, so
writers still run one at a time and the store's read-then-write steps (next ids that are never
reused, a label's ``supersedes``, the queue's rule of who may lease a pair) behave exactly as on
SQLite. Write transactions are a few milliseconds; reads take no lock (``REPEATABLE READ READ
ONLY``, one snapshot per read). A commit returns after the server committed it
(``synchronous_commit`` on), so an acknowledged label survives a killed client.

The schema version and the store's mark live in ``meta`` (``schema_version``,
``application_id``), the counterparts of SQLite's ``PRAGMA user_version`` and
``application_id``; ``MIGRATIONS[v]`` here mirrors :data:`dip_core.store.schema.MIGRATIONS`.

psycopg (3) is imported only when a ``postgresql://`` URL is opened: ``pip install
'dip-rl[postgresql]'``.
"""

from __future__ import annotations

import functools
import logging
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar
from urllib.parse import quote, unquote, urlsplit

from dip_core.store.records import StoreError
from dip_core.store.schema import APPLICATION_ID, RETRY_DEADLINE_S

logger = logging.getLogger(__name__)
T = TypeVar("T")

URL_SCHEMES = ("postgresql", "postgres")
INSTALL_HINT = "pip install 'dip-rl[postgresql]'"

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


# ----------------------------------------------------------------------------- locations


def is_url(location: object) -> bool:
    """Whether ``location`` names a PostgreSQL database (``postgresql://...``)."""
    return isinstance(location, str) and location.split("://", 1)[0] in URL_SCHEMES


def parse_location(text: str) -> str | Path:
    """A ``--store`` value: a ``postgresql://`` URL (kept as text) or a SQLite file path."""
    if "://" in text and not is_url(text):
        raise StoreError(
            f"{display(text)}: --store takes a SQLite file path or a postgresql:// URL "
            "(postgresql://USER:PASSWORD@HOST:PORT/DATABASE), not a "
            f"{text.split('://', 1)[0]!r} URL"
        )
    if is_url(text):
        check_url(text)
        return text
    return Path(text)


def check_url(url: str) -> None:
    """Refuse a ``postgresql://`` URL that names no database (the server would pick one named
    after the user, which is seldom what was meant) or whose password would be cut short."""
    if database_name(url) == "" and "dbname=" not in url.partition("?")[2]:
        raise StoreError(
            f"{display(url)}: the URL names no database; add one after the host, as in"
            " postgresql://USER:PASSWORD@HOST:PORT/DATABASE (create it first with createdb"
            " DATABASE)"
        )
    reserved = reserved_in_password(url)
    if reserved is not None:
        raise StoreError(
            f"{display(url)}: the password holds {reserved!r}, which ends a URL's password;"
            f" write it percent-encoded ({reserved!r} is {quote(reserved, safe='')})"
        )


def _password_span(url: str) -> tuple[int, int] | None:
    """Where the password of ``scheme://user:password@host...`` lies in ``url`` (None: it has
    none). Read generously, so that a password written with characters a URL reserves (``@``,
    ``/``, ``?``, ``#``, unencoded) is still all of it: it runs from the first ``:`` after the
    user to the first ``@`` that a host follows (text up to the next ``/``, ``?``, ``#`` or the
    end that holds no ``@``), so an ``@`` in the query does not end or extend it."""
    scheme = url.find("://")
    if scheme < 0:
        return None
    start = scheme + 3
    colon = url.find(":", start)
    if colon < 0 or any(c in url[start:colon] for c in "@/?#"):
        return None  # no colon in the user part: no password (a ':' later is host:port)
    slash = url.find("/", colon)
    first_at = url.find("@", colon)
    if first_at < 0 or (slash >= 0 and url[colon + 1 : slash].isdigit() and first_at > slash):
        return None  # host:port/..., an '@' only in the path or query
    at = first_at
    while at >= 0:
        host = re.split(r"[/?#]", url[at + 1 :], maxsplit=1)[0]
        if "@" not in host:
            return colon + 1, at
        at = url.find("@", at + 1)
    return None  # unreachable: the last '@' is always followed by a host


def display(url: str) -> str:
    """The URL with its password written ``***``: how every message shows a store URL (any
    scheme: a ``mysql://`` URL given by mistake is masked too)."""
    span = _password_span(url)
    if span is None or span[0] == span[1]:
        return url
    return f"{url[: span[0]]}***{url[span[1] :]}"


def scrub(text: str, url: str) -> str:
    """``text`` (e.g. a driver's error message about ``url``) with ``url`` shown by
    :func:`display` and its password, as written or percent-decoded, replaced by ``***``."""
    text = text.replace(url, display(url))
    span = _password_span(url)
    if span is None or span[0] == span[1]:
        return text
    password = url[span[0] : span[1]]
    for secret in sorted({password, unquote(password, errors="replace")}, key=len, reverse=True):
        if secret:
            text = text.replace(secret, "***")
    return text


def reserved_in_password(url: str) -> str | None:
    """A character of the password that the server's URL parser would cut it at (``@`` or
    ``/`` unencoded), or None: libpq would then take part of the password for the host or
    port, and could echo that part in its error."""
    span = _password_span(url)
    password = url[span[0] : span[1]] if span is not None else ""
    return next((c for c in "@/" if c in password), None)


def database_name(url: str) -> str:
    """The database a URL names ("" if none: the path after the host is empty)."""
    span = _password_span(url)
    if span is not None:  # read the rest without the password, which may hold '/' or '?'
        url = url[: span[0]] + url[span[1] :]
    return unquote(urlsplit(url).path.lstrip("/"))


# ----------------------------------------------------------------------------- dialect

_PLAIN_INSERT = re.compile(r"INSERT INTO (\w+) \(([\w, ]+)\) VALUES \(\?(?:, \?)*\)")
COPY_MIN_ROWS = 20
"""Bulk inserts of at least this many rows go through COPY (and bulk updates, one statement)."""
_PLAIN_UPDATE = re.compile(r"UPDATE (\w+) SET (\w+) = \? WHERE (\w+) = \?")
_UPSERT = re.compile(r"INSERT OR REPLACE INTO (\w+) \(([^)]*)\) VALUES \(([^)]*)\)")
_NAMED = re.compile(r"(?<![:\w]):([A-Za-z_]\w*)")


def _upsert(match: re.Match) -> str:
    table, cols, values = match.groups()
    names = [c.strip() for c in cols.split(",")]
    sets = ", ".join(f"{c} = EXCLUDED.{c}" for c in names[1:])
    return (
        f"INSERT INTO {table} ({cols}) VALUES ({values})"
        f" ON CONFLICT ({names[0]}) DO UPDATE SET {sets}"
    )


@functools.lru_cache(maxsize=512)
def translate(sql: str) -> str:
    """The PostgreSQL form of one of the store's SQLite statements (see module docstring)."""
    out = sql.replace(
        "SELECT value FROM json_each(?)",
        "SELECT CAST(value AS BIGINT) FROM json_array_elements_text(CAST(? AS json)) AS value",
    )
    out = out.replace("AS INTEGER)", "AS BIGINT)")
    out = _UPSERT.sub(_upsert, out)
    if "INSERT OR IGNORE INTO" in out:
        out = out.replace("INSERT OR IGNORE INTO", "INSERT INTO") + " ON CONFLICT DO NOTHING"
    out = out.replace("%", "%%").replace("?", "%s")
    return _NAMED.sub(r"%(\1)s", out)


def _psycopg():
    try:
        import psycopg
    except ImportError as exc:
        raise StoreError(
            f"a postgresql:// store needs psycopg 3, which is not installed: {INSTALL_HINT}"
        ) from exc
    return psycopg


class PgConnection:
    """A psycopg connection speaking the store's SQLite-flavoured SQL (via :func:`translate`),
    with the store's write, read and snapshot transactions."""

    def __init__(self, raw: Any, where: str) -> None:
        self._raw = raw
        self._where = where
        self._errors = _psycopg().errors
        self._types: dict[str, dict[str, str]] = {}

    def execute(self, sql: str, params: Any = None):
        cursor = self._raw.cursor()
        if params:
            cursor.execute(translate(sql), params)
        else:  # sent as is: no placeholders, and a literal % stays one
            cursor.execute(translate(sql).replace("%%", "%"))
        return cursor

    def executemany(self, sql: str, rows: Any):
        """``executemany``; a plain ``INSERT INTO t (cols) VALUES (?, ...)`` of many rows is
        sent with ``COPY`` instead (binary: the same rows and constraints, several times faster),
        and a plain ``UPDATE t SET col = ? WHERE key = ?`` as one ``UPDATE`` (see
        :meth:`_update_many`)."""
        cursor = self._raw.cursor()
        rows = list(rows)
        plain = _PLAIN_INSERT.fullmatch(sql)
        update = _PLAIN_UPDATE.fullmatch(sql)
        if update is not None and len(rows) >= COPY_MIN_ROWS:
            self._update_many(cursor, *update.groups(), rows)
        elif plain is not None and len(rows) >= COPY_MIN_ROWS:
            table, columns = plain[1], [c.strip() for c in plain[2].split(",")]
            types = self._column_types(table)
            with cursor.copy(f"COPY {table} ({plain[2]}) FROM STDIN (FORMAT BINARY)") as copy:
                copy.set_types([types[c] for c in columns])
                for row in rows:
                    copy.write_row(row)
        elif rows:
            cursor.executemany(translate(sql), rows)
        return cursor

    def _update_many(self, cursor, table: str, column: str, key: str, rows: list) -> None:
        """``UPDATE table SET column = value WHERE key = k`` for every ``(value, k)`` of ``rows``
        in one statement: the rows travel as two arrays. One ``UPDATE`` per row cost ~0.1 ms
        each, and each fires the table's statement-level triggers. Where a key repeats, its last
        value wins, as it would row by row."""
        last = dict((k, v) for v, k in rows)
        types = self._column_types(table)
        cursor.execute(
            f"UPDATE {table} SET {column} = u.value"
            f" FROM unnest(%s::{types[column]}[], %s::{types[key]}[]) AS u(value, key)"
            f" WHERE {table}.{key} = u.key",
            (list(last.values()), list(last)),
        )

    def close(self) -> None:
        self._raw.close()

    def _column_types(self, table: str) -> dict[str, str]:
        """Column name -> PostgreSQL type name of one of the store's tables (read once)."""
        if table not in self._types:
            rows = self._raw.execute(
                "SELECT column_name, udt_name FROM information_schema.columns"
                " WHERE table_schema = current_schema() AND table_name = %s",
                (table,),
            ).fetchall()
            self._types[table] = dict(rows)
        return self._types[table]

    def _transaction(self, begin: str, fn: Callable[[], T], lock: bool) -> T:
        try:
            self._raw.execute(begin)
            try:
                if lock:
                    self._raw.execute("SELECT pg_advisory_xact_lock(%s)", (APPLICATION_ID,))
                result = fn()
                self._raw.execute("COMMIT")
                return result
            except BaseException:
                if not self._raw.closed:
                    self._raw.execute("ROLLBACK")
                raise
        except self._errors.InsufficientPrivilege as exc:
            try:  # rolled back: the connection still answers
                user, schema, _ = _who(self._raw)
            except _psycopg().Error:
                user, schema = self._raw.info.user, "public"
            raise StoreError(
                f"{self._where}: user {user} lacks a privilege the store needs"
                f" ({_first_line(exc)}); "
                + _grant_hint(
                    user, f"GRANT {', '.join(WRITE_PRIVILEGES)} ON ALL TABLES IN SCHEMA {schema}"
                )
            ) from None
        except self._errors.LockNotAvailable as exc:
            raise StoreError(
                f"{self._where}: the store stayed locked for {RETRY_DEADLINE_S:.0f} s; another "
                "process holds a write transaction open. Stop it, or retry later."
            ) from exc
        except _psycopg().OperationalError as exc:
            raise StoreError(
                f"{self._where}: lost the connection to the PostgreSQL server ({_first_line(exc)});"
                " check that the server runs and is reachable, then open the store again"
            ) from exc

    def write(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` in one write transaction (writers run one at a time); return after the
        commit."""
        return self._transaction("BEGIN", fn, lock=True)

    def read(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` in one read-only snapshot."""
        return self._transaction("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY", fn, False)

    def begin_snapshot(self) -> None:
        self._raw.execute("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY")
        self._raw.execute("SELECT count(*) FROM meta").fetchone()  # take the snapshot now

    def end_snapshot(self) -> None:
        self._raw.execute("COMMIT")

    def integrity_problems(self) -> list[str]:
        """Missing store tables and foreign keys PostgreSQL has not validated (the server
        itself keeps pages and constraints sound)."""
        have = set(_tables(self._raw))
        problems = [f"table {t!r} is missing" for t in STORE_TABLES if t not in have]
        rows = self._raw.execute(
            "SELECT conname FROM pg_constraint WHERE contype = 'f' AND NOT convalidated"
            " AND connamespace = current_schema()::regnamespace"
        ).fetchall()
        problems.extend(f"foreign key {r[0]!r} is not validated" for r in rows)
        return problems


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


_RELATIONS = (
    "SELECT n.nspname, c.relname, pg_get_userbyid(c.relowner) FROM pg_catalog.pg_class AS c"
    " JOIN pg_catalog.pg_namespace AS n ON n.oid = c.relnamespace"
    " WHERE c.relkind IN ('r', 'p', 'v', 'm', 'f') AND {where} ORDER BY n.nspname, c.relname"
)
"""Tables and views from the catalogue, whoever owns them: ``information_schema`` lists only
those the current user holds a privilege on, so another role's table would look like none."""
_USER_SCHEMAS = (
    "n.nspname NOT IN ('pg_catalog', 'information_schema') AND n.nspname NOT LIKE 'pg\\_%'"
)


def _tables(raw: Any) -> list[str]:
    """Tables and views of the current schema (any owner's), by name."""
    rows = raw.execute(_RELATIONS.format(where="n.nspname = current_schema()")).fetchall()
    return [r[1] for r in rows]


WRITE_PRIVILEGES = ("SELECT", "INSERT", "UPDATE", "DELETE")
"""What a store's writers (training, import, the labeler) do to its tables."""


def _grant_hint(user: str, grant: str) -> str:
    return (
        f"as the database's owner or a superuser run, in psql: {grant} TO {user}; or use a"
        f" database {user} owns (createdb --owner {user} NAME)"
    )


def _who(raw: Any) -> tuple[str, str, str]:
    """The current user, schema (None: no schema of the search_path exists) and database."""
    return raw.execute("SELECT current_user, current_schema(), current_database()").fetchone()


def _may(raw: Any, table: str, privilege: str) -> bool:
    return bool(
        raw.execute(
            "SELECT has_table_privilege(quote_ident(current_schema()) || '.' || quote_ident(%s),"
            " %s)",
            (table, privilege),
        ).fetchone()[0]
    )


def _check_privileges(raw: Any, where: str, version: int, *, write: bool) -> None:
    """Refuse, before anything is written, a store this user could not make or write: a new
    store (``version`` 0) needs CREATE on the schema (PostgreSQL 15 and later give it only to
    the database's owner), an existing one SELECT, INSERT, UPDATE and DELETE on its tables.
    ``write``: the caller will write (else nothing is checked beyond what reading needs)."""
    if not write:
        return
    user, schema, database = _who(raw)
    if schema is None:
        raise StoreError(
            f"{where}: user {user} has no schema to keep the store's tables in (no schema of"
            " its search_path exists); create one, or set search_path to one it may use"
        )
    if version == 0:
        (may_create,) = raw.execute(
            "SELECT has_schema_privilege(current_schema(), 'CREATE')"
        ).fetchone()
        if not may_create:
            raise StoreError(
                f"{where}: user {user} may not create tables in schema {schema} of database"
                f" {database}, so no preference store can be made there (PostgreSQL 15 and"
                " later let only the database's owner); "
                + _grant_hint(user, f"GRANT CREATE ON SCHEMA {schema}")
            )
        return
    have = set(_tables(raw))
    for table in (t for t in STORE_TABLES if t in have):
        missing = [p for p in WRITE_PRIVILEGES if not _may(raw, table, p)]
        if missing:
            raise StoreError(
                f"{where}: user {user} may not {', '.join(missing)} table {schema}.{table} of"
                " the preference store; "
                + _grant_hint(
                    user, f"GRANT {', '.join(WRITE_PRIVILEGES)} ON ALL TABLES IN SCHEMA {schema}"
                )
            )


def _inspect(raw: Any, where: str) -> int:
    """The store's schema version in this database (0: no tables at all)."""
    tables = _tables(raw)
    if not tables:
        return 0
    marks: dict[str, str] = {}
    if "meta" in tables:
        if not _may(raw, "meta", "SELECT"):
            user, schema, _ = _who(raw)
            raise StoreError(
                f"{where}: user {user} may not read table {schema}.meta, so whether this"
                " database holds a preference store cannot be told; "
                + _grant_hint(
                    user, f"GRANT {', '.join(WRITE_PRIVILEGES)} ON ALL TABLES IN SCHEMA {schema}"
                )
            )
        rows = raw.execute(
            "SELECT key, value FROM meta WHERE key IN ('application_id', 'schema_version')"
        ).fetchall()
        marks = dict(rows)
    if marks.get("application_id") != str(APPLICATION_ID):
        raise StoreError(
            f"{where}: the database holds other tables ({', '.join(tables[:5])}), not a dip-rl "
            "preference store; use an empty database (createdb NAME) or another URL"
        )
    version = int(marks.get("schema_version", "0"))
    if version > schema_version():
        raise StoreError(
            f"{where}: schema version {version} was written by a newer dip-rl (this one reads up "
            f"to {schema_version()}); upgrade dip-rl to open it. The database was left unchanged."
        )
    return version


def connect(url: str) -> Any:
    """A psycopg connection (autocommit: the store issues its own BEGIN/COMMIT)."""
    psycopg = _psycopg()
    where = display(url)
    check_url(url)
    try:
        raw = psycopg.connect(url, autocommit=True, connect_timeout=10)
    except psycopg.ProgrammingError as exc:
        raise StoreError(
            f"{where}: not a valid PostgreSQL URL ({scrub(_first_line(exc), url)}); write it as "
            "postgresql://USER:PASSWORD@HOST:PORT/DATABASE"
        ) from None
    except psycopg.OperationalError as exc:
        text = scrub(_first_line(exc), url)
        if "does not exist" in text and "database" in text:
            raise StoreError(
                f"{where}: database {database_name(url)!r} does not exist; create it first "
                f"(createdb {database_name(url)}, or CREATE DATABASE in psql)"
            ) from None
        raise StoreError(
            f"{where}: cannot connect to the PostgreSQL server ({text}); check the host, port, "
            "user and password in the URL, and that the server runs"
        ) from None
    raw.execute(f"SET lock_timeout = '{int(RETRY_DEADLINE_S)}s'")
    return raw


def open_database(url: str, *, create: bool = True) -> PgConnection:
    """Open (creating or migrating as needed) the store in the database ``url`` names.

    A new store is made only in a database with no tables and only with ``create``; a database
    holding other tables, or a store from a newer dip-rl, is refused and left unchanged.
    """
    where = display(url)
    raw = connect(url)
    conn = PgConnection(raw, where)
    try:
        version = _inspect(raw, where)
        _check_privileges(raw, where, version, write=create)
        if version == 0 and not create:
            raise StoreError(
                f"{where}: no preference store in this database; a training run creates one "
                "(dip-rl train --store URL), or load an export into it (dip-rl import DIR URL)"
            )
        if version < schema_version():
            conn.write(lambda: _migrate(conn, raw, where))
    except BaseException:
        raw.close()
        raise
    return conn


def check_database(url: str) -> None:
    """Raise :class:`StoreError` now if :func:`open_database` would refuse ``url`` (bad URL,
    server unreachable, no such database, other tables, a newer schema, a user who may not
    make or write the store). Writes nothing: an empty database stays empty."""
    raw = connect(url)
    try:
        where = display(url)
        _check_privileges(raw, where, _inspect(raw, where), write=True)
    finally:
        raw.close()


def _migrate(conn: PgConnection, raw: Any, where: str) -> None:
    version = _inspect(raw, where)  # inside the write lock: another process may have migrated
    target = schema_version()
    for step in range(version + 1, target + 1):
        if version > 0:
            logger.info("%s: migrating preference store to schema %d", where, step)
        MIGRATIONS[step](conn)
    if version < target:
        for key, value in (
            ("application_id", str(APPLICATION_ID)),
            ("schema_version", str(target)),
            ("schema_migrated_at", repr(time.time())),
        ):
            conn.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))


def drop_store(url: str) -> None:
    """Drop the store's tables from the database (what a failed import made, nothing else)."""
    raw = connect(url)
    try:
        raw.execute("DROP VIEW IF EXISTS effective_labels, live_labels")
        raw.execute(f"DROP TABLE IF EXISTS {', '.join(STORE_TABLES)} CASCADE")
    finally:
        raw.close()


def tables_in_database(url: str) -> list[str]:
    """Every table and view of the database's own schemas, whoever owns it, as
    ``schema.name owned by role``: none where ``dip-rl import`` may create a store."""
    raw = connect(url)
    try:
        rows = raw.execute(_RELATIONS.format(where=_USER_SCHEMAS)).fetchall()
        return [f"{schema}.{name} owned by {owner}" for schema, name, owner in rows]
    finally:
        raw.close()


def database_is_empty(url: str) -> bool:
    """Whether the database holds no tables (where ``dip-rl import`` may create a store)."""
    return not tables_in_database(url)
