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
from typing import Any, TypeVar

from dip_core.store.pg_schema import MIGRATIONS, STORE_TABLES, schema_version
from dip_core.store.records import StoreError
from dip_core.store.schema import APPLICATION_ID, RETRY_DEADLINE_S
from dip_core.store.urls import check_url, database_name, display, scrub

logger = logging.getLogger(__name__)
T = TypeVar("T")

INSTALL_HINT = "pip install 'dip-rl[postgresql]'"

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
