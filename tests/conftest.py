"""Shared test settings: one torch thread (the CI machine has two cores); store backends."""

from __future__ import annotations

import itertools
import os
import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - torch is a core dependency
    pass


# ----------------------------------------------------------------------------- store backends
# Every store test runs against SQLite and against a real PostgreSQL server: one throwaway local
# cluster per test session (dip_core.store.pgcluster), one new database per test, dropped after.

STORE_BACKENDS = ("sqlite", "postgresql")
_databases = itertools.count()


@pytest.fixture(scope="session")
def pg_cluster():
    """The session's PostgreSQL cluster; a missing server fails the tests, naming the fix."""
    from dip_core.store.pgcluster import ClusterError, start_cluster

    try:
        import psycopg  # noqa: F401
    except ImportError:
        pytest.fail(
            "the PostgreSQL store tests need psycopg 3: pip install -e '.[dev]'", pytrace=False
        )
    try:
        cluster = start_cluster(durable=False)
    except ClusterError as exc:
        pytest.fail(f"the PostgreSQL store tests need a PostgreSQL server: {exc}", pytrace=False)
    yield cluster
    cluster.stop()


def new_database(cluster, name: str) -> str:
    """A new empty database on ``cluster`` (unique in the session); its URL."""
    return cluster.create_database(f"t{next(_databases)}_{name}".lower())


@pytest.fixture(params=STORE_BACKENDS)
def backend(request) -> str:
    return request.param


@pytest.fixture
def new_store(request, backend: str, tmp_path: Path) -> Iterator[Callable[..., Path | str]]:
    """``new_store(name)``: where a new store may be made, on this test's backend (a file path
    in ``tmp_path``, or the URL of a new empty database, dropped after the test)."""
    cluster = request.getfixturevalue("pg_cluster") if backend == "postgresql" else None
    made: list[str] = []

    def make(name: str = "run") -> Path | str:
        if cluster is None:
            return tmp_path / f"{name}.db"
        url = new_database(cluster, name)
        made.append(url.rsplit("/", 1)[1])
        return url

    yield make
    for database in made:
        cluster.drop_database(database)


def raw_sql(location: Path | str, sql: str) -> list[tuple]:
    """Rows of ``sql`` read straight from the database (not through the store)."""
    if isinstance(location, Path):
        conn = sqlite3.connect(location)
        try:
            return conn.execute(sql).fetchall()
        finally:
            conn.close()
    import psycopg

    with psycopg.connect(location) as conn:
        return conn.execute(sql).fetchall()


@pytest.fixture
def raw() -> Callable[[Path | str, str], list[tuple]]:
    """:func:`raw_sql` for tests."""
    return raw_sql


# ----------------------------------------------------------------------------- scheduling
# scripts/test.sh runs the suite on two workers (pytest-xdist, --dist loadscope: a module's tests
# share one worker, so a module fixture such as a Ray instance or a trained encoder is made
# once; --no-loadscope-reorder: modules go to the workers in collection order). The longest
# modules go first, so neither worker is left with a long one at the end (measured on two
# workers: trainer ~365 s, browser ~200 s, sweep ~110 s, MiniGrid ~90 s, the rest ~310 s;
# WoodPickaxe ~160 s measured on one worker).
LONGEST_MODULES = (
    "test_trainer.py",
    "test_labeler_browser.py",
    "test_sweep.py",
    "test_minigrid_pipeline.py",
    "test_woodpickaxe.py",
    "test_autoencoder.py",
    "test_ae_cli.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    def rank(item: pytest.Item) -> int:
        name = item.path.name
        return LONGEST_MODULES.index(name) if name in LONGEST_MODULES else len(LONGEST_MODULES)

    items.sort(key=rank)  # stable: tests keep their order within a module
