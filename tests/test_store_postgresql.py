"""What only the PostgreSQL store has: URLs, databases that are missing, foreign or newer,
migrations in PostgreSQL's types, the SQL dialect, and many labeller processes at once.

The rules every backend shares are tested on both in test_store.py, test_store_export.py and
test_store_properties.py.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np
import psycopg
import pytest
from conftest import new_database, raw_sql
from hypothesis import example, given, settings
from hypothesis import strategies as st
from test_store import (
    _CRASH_CHILD,
    _LABELER,
    _check_shared_store,
    _child_env,
    run_writer_and_labelers,
    seg,
)

import dip_core.store.pg as store_pg
import dip_core.store.schema as store_schema
import dip_core.store.urls as store_urls
from dip_core.cli.store import store_location
from dip_core.store import PreferenceStore, StoreError
from dip_core.store.export import export_store, import_export
from dip_core.store.pgcluster import free_port

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def db(pg_cluster):
    """A new empty database's URL, dropped after the test."""
    url = new_database(pg_cluster, "pg")
    yield url
    pg_cluster.drop_database(url.rsplit("/", 1)[1])


def _tables(url: str) -> list[tuple]:
    return raw_sql(
        url,
        "SELECT table_name FROM information_schema.tables WHERE table_schema = 'public'"
        " ORDER BY table_name",
    )


def test_both_backends_write_the_same_schema_versions():
    assert sorted(store_pg.MIGRATIONS) == sorted(store_schema.MIGRATIONS)
    assert store_pg.schema_version() == store_schema.schema_version()


@pytest.mark.parametrize(
    ("sql", "want"),
    [
        ("SELECT id FROM t WHERE a = ? AND b = ?", "SELECT id FROM t WHERE a = %s AND b = %s"),
        ("SELECT 1 WHERE x = :me AND y != :me", "SELECT 1 WHERE x = %(me)s AND y != %(me)s"),
        (
            "INSERT OR REPLACE INTO meta (key, value) VALUES ('last_update', ?)",
            "INSERT INTO meta (key, value) VALUES ('last_update', %s)"
            " ON CONFLICT (key) DO UPDATE SET value = EXCLUDED.value",
        ),
        (
            "INSERT OR IGNORE INTO leases (pair_id, labeler) VALUES (?, ?)",
            "INSERT INTO leases (pair_id, labeler) VALUES (%s, %s) ON CONFLICT DO NOTHING",
        ),
        (
            "SELECT id FROM pairs WHERE id IN (SELECT value FROM json_each(?))",
            "SELECT id FROM pairs WHERE id IN (SELECT CAST(value AS BIGINT) FROM"
            " json_array_elements_text(CAST(%s AS json)) AS value)",
        ),
        ("SELECT CAST(value AS INTEGER) FROM meta", "SELECT CAST(value AS BIGINT) FROM meta"),
    ],
)
def test_the_dialect_translates_the_stores_sql(sql, want):
    assert store_pg.translate(sql) == want


def test_store_arguments_take_paths_and_postgresql_urls_only():
    assert store_location("runs/a/store.sqlite") == Path("runs/a/store.sqlite")
    url = "postgresql://ann:secret@db.example:5432/prefs"
    assert store_location(url) == url
    assert store_urls.display(url) == "postgresql://ann:***@db.example:5432/prefs"
    with pytest.raises(argparse.ArgumentTypeError, match="a SQLite file path or a postgresql://"):
        store_location("mysql://db.example/prefs")
    with pytest.raises(StoreError, match="not a 'sqlite' URL"):
        PreferenceStore.open("sqlite://x.db")


def test_a_new_database_becomes_a_store_and_refuses_what_it_should(db, pg_cluster, rng):
    with pytest.raises(StoreError, match="no preference store in this database; a training run"):
        PreferenceStore.open(db, create=False)
    assert _tables(db) == []  # refused and left empty
    with PreferenceStore.open(db) as st:
        assert st.backend == "postgresql" and st.path == db
        st.add_auto_pairs([seg(rng, "demo")], [seg(rng)])
    with PreferenceStore.open(db, create=False) as st:
        assert st.stats().pairs == 1 and st.integrity_check() == "ok"
    missing = pg_cluster.url("no_such_db")
    with pytest.raises(StoreError, match=r"database 'no_such_db' does not exist; create it first"):
        PreferenceStore.open(missing)
    closed = f"postgresql://postgres@127.0.0.1:{pg_cluster.port + 1}/x"
    with pytest.raises(StoreError, match="cannot connect to the PostgreSQL server"):
        PreferenceStore.open(closed)


def test_a_foreign_database_and_a_newer_schema_are_refused_unchanged(db):
    store_pg.check_database(db)  # what `dip-rl train` asks before preparing: empty is fine
    assert _tables(db) == []
    with psycopg.connect(db, autocommit=True) as conn:
        conn.execute("CREATE TABLE orders (id INT)")
    for refused in (PreferenceStore.open, store_pg.check_database):
        with pytest.raises(StoreError, match=r"holds other tables \(orders\), not a dip-rl"):
            refused(db)
    assert _tables(db) == [("orders",)]
    with psycopg.connect(db, autocommit=True) as conn:
        conn.execute("DROP TABLE orders")
    PreferenceStore.open(db).close()
    with psycopg.connect(db, autocommit=True) as conn:
        conn.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    for refused in (PreferenceStore.open, store_pg.check_database):
        with pytest.raises(StoreError, match="schema version 99 was written by a newer dip-rl"):
            refused(db)
    assert raw_sql(db, "SELECT value FROM meta WHERE key = 'schema_version'") == [("99",)]


def test_a_schema_1_database_is_migrated_and_a_failed_migration_changes_nothing(
    db, rng, monkeypatch
):
    raw = store_pg.connect(db)
    conn = store_pg.PgConnection(raw, db)
    store_pg.MIGRATIONS[1](conn)
    for key, value in (("application_id", store_schema.APPLICATION_ID), ("schema_version", 1)):
        conn.execute("INSERT INTO meta (key, value) VALUES (?, ?)", (key, str(value)))
    raw.close()
    now = store_pg.schema_version()

    def broken(conn) -> None:
        conn.execute("ALTER TABLE pairs ADD COLUMN other TEXT")
        raise RuntimeError("migration bug")

    monkeypatch.setitem(store_pg.MIGRATIONS, now + 1, broken)
    with pytest.raises(RuntimeError, match="migration bug"):
        PreferenceStore.open(db)  # 1 -> 2 -> broken 3, in one transaction: nothing stays
    assert ("invites",) not in _tables(db)
    assert raw_sql(db, "SELECT value FROM meta WHERE key = 'schema_version'") == [("1",)]
    monkeypatch.setitem(
        store_pg.MIGRATIONS, now + 1, lambda c: c.execute("ALTER TABLE pairs ADD COLUMN note TEXT")
    )
    with PreferenceStore.open(db) as st:
        assert st.invitee(st.invite("carol")) == "carol"
    assert raw_sql(db, "SELECT value FROM meta WHERE key = 'schema_version'") == [(str(now + 1),)]
    columns = "SELECT column_name FROM information_schema.columns WHERE table_name = 'pairs'"
    assert ("note",) in raw_sql(db, columns)


def _refused(url: str, sql: str, match: str) -> None:
    """``sql`` fails with a foreign-key violation naming ``match``; nothing it did stays."""
    with psycopg.connect(url) as conn, pytest.raises(psycopg.errors.ForeignKeyViolation) as err:
        conn.execute(sql)
    assert match in str(err.value)


@pytest.mark.parametrize("start", ["new", "schema 2"])
def test_pairs_and_labels_name_only_rows_that_exist_as_with_foreign_keys(db, rng, start):
    """The per-statement checks that replaced the row-level foreign keys of pairs and labels
    (schema 3) refuse what those keys refused, on a new store and on one migrated from 2."""
    if start == "schema 2":
        raw = store_pg.connect(db)
        conn = store_pg.PgConnection(raw, db)
        for step in (1, 2):
            store_pg.MIGRATIONS[step](conn)
        for key, value in (("application_id", store_schema.APPLICATION_ID), ("schema_version", 2)):
            conn.execute("INSERT INTO meta (key, value) VALUES (?, ?)", (key, str(value)))
        raw.close()
    with PreferenceStore.open(db) as st:
        (pair,) = st.add_auto_pairs([seg(rng, "demo")], [seg(rng)])
        spare = st.add_segments([seg(rng)])[0]
        left, right = st.pair(pair).left_id, st.pair(pair).right_id
    fkeys = "SELECT conrelid::regclass::text, conname FROM pg_constraint WHERE contype = 'f'"
    assert sorted(raw_sql(db, fkeys)) == [
        ("clips", "clips_segment_id_fkey"), ("labels", "labels_supersedes_fkey"),
        ("labels", "labels_undoes_fkey"), ("leases", "leases_pair_id_fkey"),
    ]  # fmt: skip
    insert = "INSERT INTO pairs (id, left_id, right_id, kind, created_at) VALUES"
    _refused(db, f"{insert} (90, {left}, 999, 'query', 0)", '"pairs" names a row of "segments"')
    _refused(db, f"{insert} (90, 998, {right}, 'query', 0)", '"pairs" names a row of "segments"')
    _refused(db, f"UPDATE pairs SET right_id = 999 WHERE id = {pair}", "UPDATE on table")
    _refused(db, f"DELETE FROM segments WHERE id = {left}", 'leaves rows of "pairs"')
    _refused(db, f"UPDATE segments SET id = 997 WHERE id = {right}", 'leaves rows of "pairs"')
    _refused(db, "TRUNCATE segments, clips", 'leaves rows of "pairs"')
    label = "INSERT INTO labels (id, pair_id, kind, choice, source, labeler, answered_at) VALUES"
    _refused(db, f"{label} (90, 999, 'label', 'left', 'human', 'x', 0)", '"labels" names a row')
    _refused(db, f"DELETE FROM pairs WHERE id = {pair}", 'leaves rows of "labels"')
    with psycopg.connect(db) as conn:  # what the keys allowed still goes through
        conn.execute(f"UPDATE pairs SET priority = 2.5 WHERE id = {pair}")
        conn.execute(
            f"{insert} (90, {spare}, {left}, 'query', 0), (91, {right}, {spare}, 'query', 0)"
        )
        conn.execute(f"{label} (90, 90, 'label', 'left', 'human', 'x', 0)")
        conn.execute("DELETE FROM pairs WHERE id = 91")
        conn.execute(f"DELETE FROM segments WHERE id NOT IN ({left}, {right}, {spare})")
    with PreferenceStore.open(db) as st:
        assert [p.id for p in st.pairs()] == [pair, 90]
        assert st.pair(pair).priority == 2.5
        assert st.stats().pairs == 2
        assert raw_sql(db, "SELECT value FROM meta WHERE key = 'schema_version'") == [("3",)]


def test_without_the_server_binaries_the_cluster_says_how_to_install_them(tmp_path, monkeypatch):
    from dip_core.store import pgcluster

    monkeypatch.setattr(pgcluster, "BIN_GLOB", str(tmp_path / "none" / "*" / "bin"))
    monkeypatch.setenv("DIP_RL_PG_BIN", str(tmp_path))
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(pgcluster.ClusterError, match=r"initdb, pg_ctl\) not found") as info:
        pgcluster.start_cluster()
    assert "bash .ci/install_postgresql.sh" in str(info.value)
    assert not list(tmp_path.iterdir())  # nothing made


def test_without_psycopg_a_url_names_the_fix(db, monkeypatch):
    monkeypatch.setitem(sys.modules, "psycopg", None)  # what an install without it sees
    with pytest.raises(StoreError, match=r"needs psycopg 3.*pip install 'dip-rl\[postgresql\]'"):
        PreferenceStore.open(db)


def test_importing_dip_core_needs_no_psycopg():
    code = (
        "import sys; sys.modules['psycopg'] = None\n"
        "import dip_core.store, dip_core.store.export, dip_core.cli.store, labeler.server\n"
        "print('ok')"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=_child_env()
    )
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr


def test_sqlite_to_postgresql_and_back_exports_identically(tmp_path, db, pg_cluster):
    from test_store_export import fill_store

    sqlite_path = tmp_path / "run.db"
    fill_store(sqlite_path)
    export_store(sqlite_path, tmp_path / "a")
    import_export(tmp_path / "a", db)
    export_store(db, tmp_path / "b")
    back = tmp_path / "back.db"
    import_export(tmp_path / "b", back)
    export_store(back, tmp_path / "c")
    for name in ("pairs.jsonl", "segments/segments.jsonl", "segments/embeddings.npy"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
        assert (tmp_path / "b" / name).read_bytes() == (tmp_path / "c" / name).read_bytes()
    clips = sorted(p.name for p in (tmp_path / "a" / "clips").iterdir())
    assert clips and clips == sorted(p.name for p in (tmp_path / "b" / "clips").iterdir())
    info = json.loads((tmp_path / "b" / "info.json").read_text())
    assert info["source_store"] == db
    with pytest.raises(StoreError, match=r"already holds tables \(public.clips owned by postgres,"):
        import_export(tmp_path / "a", db)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dip_core.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=_child_env(),
    )


def test_invite_and_label_commands_take_a_url(db):
    done = _cli("label", "--store", db)  # an empty database: label never creates a store
    assert done.returncode == 2 and "no preference store in this database" in done.stderr
    assert _tables(db) == []
    PreferenceStore.open(db).close()
    done = _cli("invite", "carol", "--store", db, "--url", "http://labhost:8080")
    assert done.returncode == 0, done.stderr
    token = done.stdout.split("?invite=")[1].strip()
    with PreferenceStore.open(db) as st:
        assert st.invitee(token) == "carol"
    listed = _cli("invite", "--list", "--store", db)
    assert listed.returncode == 0 and "carol" in listed.stdout and "active" in listed.stdout
    done = _cli("invite", "--revoke", "nobody", "--store", db.replace("postgres@", "postgres:pw@"))
    assert done.returncode == 2 and "'nobody' has no active invite" in done.stderr
    assert "pw@" not in done.stderr and ":***@" in done.stderr  # no password in messages
    bad = _cli("label", "--store", "mysql://labhost/prefs")
    assert bad.returncode == 2 and "a SQLite file path or a postgresql:// URL" in bad.stderr


# ----------------------------------------------------------------------------- processes


def test_a_writer_and_four_labellers_lose_and_double_nothing(tmp_path, db):
    """10 labels each here; ``DIP_RL_TEAM_SECONDS=60`` runs a full minute of answers by hand."""
    PreferenceStore.open(db).close()
    labelers = ["ann", "ben", "cat", "dan"]
    seconds = os.environ.get("DIP_RL_TEAM_SECONDS")
    out = run_writer_and_labelers(tmp_path, db, labelers, f"{seconds}s" if seconds else "10")
    _check_shared_store(db, out, labelers)
    counts = {who: sum("label" in ev for ev in out[who]) for who in labelers}
    assert seconds or set(counts.values()) == {10}, counts
    print(f"\n4 labellers: {counts} labels, {len(out['writer']['pairs'])} pairs")


def test_a_labeller_killed_mid_answer_loses_no_acknowledged_label(tmp_path, db):
    """SIGKILL while other labellers keep answering: every id the killed one printed is there."""
    (tmp_path / "child.py").write_text(_CRASH_CHILD)
    (tmp_path / "labeler.py").write_text(_LABELER)
    PreferenceStore.open(db).close()
    child = subprocess.Popen(
        [sys.executable, str(tmp_path / "child.py"), db],
        stdout=subprocess.PIPE,
        text=True,
        env=_child_env(),
    )
    other = subprocess.Popen(
        [sys.executable, str(tmp_path / "labeler.py"), db, "3s", "eve"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_child_env(),
    )
    acked: list[list[str]] = []
    deadline = time.monotonic() + 120
    while sum(a[0] == "L" for a in acked) < 40 and time.monotonic() < deadline:
        line = child.stdout.readline()
        if not line:
            break
        acked.append(line.split())
    os.kill(child.pid, signal.SIGKILL)
    rest, _ = child.communicate(timeout=10)
    acked += [line.split() for line in rest.splitlines() if line.strip()]
    stdout, stderr = other.communicate(timeout=60)
    assert child.returncode == -signal.SIGKILL and other.returncode == 0, stderr
    labels = {int(a[1]): int(a[2]) for a in acked if a[0] == "L"}
    assert len(labels) >= 40
    with PreferenceStore.open(db) as st:
        assert st.integrity_check() == "ok"
        for label_id, pair_id in labels.items():
            hist = {h.id: h for h in st.history(pair_id)}
            assert hist[label_id].labeler == "crash" and hist[label_id].choice == "right"
        eve = [ev for ev in json.loads(stdout) if "label" in ev]
        rows = {h.id: h for hist in st.histories().values() for h in hist}
        assert all(rows[ev["label"]].labeler == "eve" for ev in eve)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


# ----------------------------------------------------------------------------- secrets in messages


def _main(capsys, *argv: str) -> tuple[int, str]:
    """``dip-rl ARGV`` in this process: its exit code and everything it printed."""
    from dip_core.cli import main

    try:
        rc = main(list(argv))
    except SystemExit as exc:  # argparse refusing an argument
        rc = int(exc.code or 0)
    out = capsys.readouterr()
    return rc, out.out + out.err


def test_no_message_shows_a_password(tmp_path, pg_cluster, capsys):
    closed = free_port()
    urls = [
        "mysql://diprl:Diprlpw@db.example:3306/prefs",
        f"postgresql://diprl:Diprlpw@127.0.0.1:{closed}/prefs",
        f"postgresql://postgres:Diprlpw@127.0.0.1:{pg_cluster.port}/no_such_db",
        f"postgresql://diprl:Dip%rlpw@127.0.0.1:{closed}/prefs",  # a bad %-escape: libpq echoes it
        f"postgresql://diprl:Dip@rlpw@127.0.0.1:{closed}/prefs",  # libpq would take 'rlpw@..' for a host
        f"postgresql://diprl:Dip/rlpw@127.0.0.1:{closed}/prefs",
        f"postgresql://diprl:Diprlpw@127.0.0.1:{closed}",  # no database
    ]
    export = tmp_path / "export"
    export.mkdir()
    for url in urls:
        commands = [
            ("train", "--store", url, "--run-dir", str(tmp_path / "run")),
            ("export", url, str(tmp_path / "out")),
            ("import", str(export), url),
            ("label", "--store", url),
            ("report", url),
            ("invite", "ann", "--store", url),
        ]
        for argv in commands:
            rc, said = _main(capsys, *argv)
            assert rc == 2, (argv, said)
            for secret in ("Diprlpw", "Dip%rlpw", "rlpw", "Dip/", "Dip@", "Dip%"):
                assert secret not in said, (argv, said)
            assert ":***@" in said, (argv, said)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["export"]


def test_a_url_that_does_not_parse_is_refused_in_one_line(capsys):
    url = "postgresql://us[er:Secret9@h:5432/prefs"  # an unencoded '[' in the user name
    with pytest.raises(StoreError, match=r"not a URL that can be read .*'\[' is %5B") as exc:
        store_urls.parse_location(url)
    assert "Secret9" not in str(exc.value)
    rc, said = _main(capsys, "train", "--store", url)
    assert rc == 2 and "not a URL that can be read" in said and "Secret9" not in said, said


def test_a_url_without_a_database_name_says_so(pg_cluster, capsys):
    for url in (f"postgresql://postgres@127.0.0.1:{pg_cluster.port}", "postgresql://h:5432/"):
        with pytest.raises(StoreError, match=r"the URL names no database; add one after the host"):
            PreferenceStore.open(url)
        rc, said = _main(capsys, "train", "--store", url)
        assert rc == 2 and "names no database" in said and "(default)" not in said, said
    assert (
        store_urls.parse_location("postgresql:///prefs?host=/tmp")
        == "postgresql:///prefs?host=/tmp"
    )
    assert (
        store_urls.parse_location("postgresql://h/?dbname=prefs") == "postgresql://h/?dbname=prefs"
    )


_URL_WORD = st.text("abcdefghijklmnopqrstuvwxyz", min_size=1, max_size=8)


@settings(max_examples=300, deadline=None)
@given(
    scheme=st.sampled_from(["postgresql", "postgres", "mysql", "redis"]),
    user=_URL_WORD,
    password=st.text(
        "ABCDEFGHIJKLMNOPQRSTUVWXYZ!$%&+,;=@/?#:~-_.[]'\"\\^`|{}<>", min_size=1, max_size=12
    ).filter(lambda p: any(c.isupper() for c in p)),
    host=_URL_WORD,
    port=st.none() | st.integers(1, 65535),
    database=st.none() | _URL_WORD,
    query=st.none() | st.sampled_from(["?sslmode=disable", "?application_name=me@lab", "?x=a/b"]),
    encoded=st.booleans(),
)
@example("postgresql", "u", "A?B", "h", None, "db", "?application_name=me@lab", False)
@example("postgresql", "a", "@A?", "a", None, None, None, False)  # an empty first reading
@example("postgresql", "a", "@A/", "a", None, None, None, False)
@example("postgresql", "u", "P@SS", "h", 5432, "db", "?application_name=me@lab", False)
@example("postgresql", "u", "A/B", "h", 5432, None, "?x=a/b", False)
@example("postgresql", "a", ":@A[/", "a", None, None, None, False)  # urlsplit: "Invalid IPv6 URL"
@example("postgresql", "a", "A[", "a", None, "db", None, False)
def test_a_url_is_shown_without_its_password(
    scheme, user, password, host, port, database, query, encoded
):
    written = quote(password, safe="") if encoded else password
    rest = f"{host}{'' if port is None else f':{port}'}/{database or ''}{query or ''}"
    url = f"{scheme}://{user}:{written}@{rest}"
    shown = store_urls.display(url)
    assert written not in shown and password not in shown, shown
    assert shown.startswith(f"{scheme}://{user}:***@")
    if not any(c in written for c in "@/?#"):  # a well-formed URL: the rest is shown as it is
        assert shown == f"{scheme}://{user}:***@{rest}"
    message = f"could not connect to {url}: bad password {written!r} ({password})"
    assert written not in store_urls.scrub(message, url) and password not in store_urls.scrub(
        message, url
    )
    try:
        location = store_urls.parse_location(url)
    except StoreError as exc:  # the message shows the URL as display() does, no more of it
        assert str(exc).startswith(f"{shown}: "), str(exc)
    else:
        assert location == url and store_urls.is_url(url)


# ----------------------------------------------------------------------------- privileges

LIMITED = "dip_limited"
"""A role that may connect to any database but owns none (PostgreSQL 15 and later: it may not
create tables in their public schema)."""


@pytest.fixture
def limited(pg_cluster, db) -> str:
    """``db``'s URL as :data:`LIMITED` (made once per cluster)."""
    try:
        pg_cluster._sql(f"CREATE ROLE {LIMITED} LOGIN")
    except psycopg.errors.DuplicateObject:
        pass
    return db.replace("postgres@", f"{LIMITED}@")


def _export_folder(tmp_path: Path) -> Path:
    from test_store_export import fill_store

    fill_store(tmp_path / "src.db")
    export_store(tmp_path / "src.db", tmp_path / "export")
    return tmp_path / "export"


def _train_here(tmp_path: Path, url: str) -> subprocess.CompletedProcess:
    """``dip-rl train --store URL`` in an empty folder: no demos, frames or encoder, so getting
    past the store would record and pre-train for minutes."""
    run = tmp_path / "cwd"
    run.mkdir(exist_ok=True)
    return subprocess.run(
        [sys.executable, "-m", "dip_core.cli", "train", "--store", url, "--run-dir", "run"],
        cwd=run, capture_output=True, text=True, timeout=120, env=_child_env(),
    )  # fmt: skip


def test_a_user_who_may_not_create_tables_is_refused_before_anything_is_written(
    tmp_path, db, limited
):
    export = _export_folder(tmp_path)
    fix = f"GRANT CREATE ON SCHEMA public TO {LIMITED}"
    done = _cli("import", str(export), limited)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert f"user {LIMITED} may not create tables in schema public" in done.stderr
    assert fix in done.stderr and f"createdb --owner {LIMITED}" in done.stderr
    done = _train_here(tmp_path, limited)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert fix in done.stderr
    assert list((tmp_path / "cwd").iterdir()) == []  # no run folder, no demos, no encoder
    assert _tables(db) == []

    # A store made by its owner: without grants the user may not even read it; with SELECT
    # only, a run (which writes) is refused, and a write that gets through says what to grant.
    PreferenceStore.open(db).close()
    done = _train_here(tmp_path, limited)
    assert done.returncode == 2 and "may not read table public.meta" in done.stderr, done.stderr
    with psycopg.connect(db, autocommit=True) as conn:
        conn.execute(f"GRANT SELECT ON ALL TABLES IN SCHEMA public TO {LIMITED}")
    done = _train_here(tmp_path, limited)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "may not INSERT, UPDATE, DELETE table public." in done.stderr
    assert list((tmp_path / "cwd").iterdir()) == []
    with PreferenceStore.open(limited, create=False) as st:  # reading is enough to open it
        assert st.stats().pairs == 0
        with pytest.raises(StoreError, match=f"user {LIMITED} lacks a privilege the store needs"):
            st.add_segments([seg(np.random.default_rng(0))])


def test_import_refuses_a_database_holding_another_roles_or_schemas_table(tmp_path, db, limited):
    export = _export_folder(tmp_path)
    with psycopg.connect(db, autocommit=True) as conn:
        conn.execute("CREATE TABLE theirs (id INT)")  # owned by postgres: invisible to others'
        conn.execute(f"GRANT CREATE ON SCHEMA public TO {LIMITED}")  # information_schema
    for url in (limited, db):
        done = _cli("import", str(export), url)
        assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
        assert "already holds tables (public.theirs owned by postgres)" in done.stderr
    done = _train_here(tmp_path, limited)
    assert done.returncode == 2 and "holds other tables (theirs)" in done.stderr, done.stderr
    with psycopg.connect(db, autocommit=True) as conn:
        conn.execute("DROP TABLE theirs")
        conn.execute("CREATE SCHEMA app")
        conn.execute("CREATE TABLE app.users (id INT)")
    done = _cli("import", str(export), limited)
    assert done.returncode == 2 and "(app.users owned by postgres)" in done.stderr, done.stderr
    assert _tables(db) == []  # nothing made in public
    with psycopg.connect(db, autocommit=True) as conn:
        conn.execute("DROP SCHEMA app CASCADE")
    done = _cli("import", str(export), limited)  # empty now, and the user may create tables
    assert done.returncode == 0 and "7 pairs" in done.stdout, done.stderr
