"""Preference-store speed on SQLite and PostgreSQL: auto-pair inserts, human-label commit
latency, effective-label reads.

    python benchmarks/store_speed.py                      # defaults finish in about a minute
    python benchmarks/store_speed.py --pairs 200000 --labels 2000 --with-writer
    python benchmarks/store_speed.py --pg-url postgresql://USER:PASSWORD@HOST/EMPTY_DATABASE

Each backend runs the same steps on a new store. Without ``--pg-url`` the PostgreSQL figures come
from a throwaway local cluster this script starts (default settings: fsync on; needs the server
binaries, see dip_core.store.pgcluster); with it, the database must be empty. Prints a table of
both backends side by side, then (last stdout line) one JSON object: the run's settings and
``backends.sqlite.*`` / ``backends.postgresql.*`` with the same keys. Targets on either backend:
auto-pair inserts >= 5,000 pairs/s (20x50 float32 embeddings per segment), label commit p95 <=
20 ms.
``stats_s`` is one :meth:`PreferenceStore.stats` (what a labeller's status panel shows) and
``change_token_ms`` the read a panel's refresh makes instead while the store has not changed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from dip_core.store import PreferenceStore, SegmentIn
from dip_core.store.pg import database_is_empty, display, drop_store
from dip_core.store.pgcluster import start_cluster

BACKENDS = ("sqlite", "postgresql")


def make_segments(rng: np.random.Generator, n: int, source: str, length: int, dim: int):
    emb = rng.standard_normal((n, length, dim), dtype=np.float32)
    act = rng.integers(0, 6, (n, length))
    return [SegmentIn(source, f"{source}-{i}", 0, emb[i], act[i]) for i in range(n)]


def bench_inserts(store: PreferenceStore, args: argparse.Namespace) -> dict[str, float]:
    """Insert ``args.pairs`` auto pairs in batches of ``args.batch``.

    The timed part is what the trainer pays: building the ``SegmentIn`` records from arrays it
    already holds, and ``add_auto_pairs`` (one committed transaction per batch). Drawing the
    random arrays is not timed.
    """
    rng = np.random.default_rng(0)
    done, elapsed = 0, 0.0
    shape = (args.seg_len, args.dim)
    while done < args.pairs:
        n = min(args.batch, args.pairs - done)
        emb = rng.standard_normal((2, n, *shape), dtype=np.float32)
        act = rng.integers(0, 6, (2, n, args.seg_len))
        t0 = time.perf_counter()
        demo = [SegmentIn("demo", f"demo-{done + i}", 0, emb[0, i], act[0, i]) for i in range(n)]
        agent = [SegmentIn("agent", f"env-{done + i}", 0, emb[1, i], act[1, i]) for i in range(n)]
        store.add_auto_pairs(demo, agent)
        elapsed += time.perf_counter() - t0
        done += n
    return {"insert_pairs": done, "insert_s": elapsed, "insert_pairs_per_s": done / elapsed}


def _writer(path: str, stop: mp.Event, seg_len: int, dim: int) -> None:
    rng = np.random.default_rng(1)
    with PreferenceStore.open(path) as store:
        while not stop.is_set():
            demo = make_segments(rng, 100, "demo", seg_len, dim)
            store.add_auto_pairs(demo, make_segments(rng, 100, "agent", seg_len, dim))


def bench_labels(store: PreferenceStore, args: argparse.Namespace) -> dict[str, float]:
    """Lease and label ``args.labels`` pairs one at a time, timing each call."""
    rng = np.random.default_rng(2)
    query_ms, commit_ms = [], []
    for _ in range(args.labels):
        t0 = time.perf_counter()
        q = store.next_query("bench")
        t1 = time.perf_counter()
        choice = str(rng.choice(["left", "right", "equal"]))
        store.submit_label(q.pair_id, choice, source="human", labeler_id="bench", shown_at=t1)
        t2 = time.perf_counter()
        query_ms.append((t1 - t0) * 1e3)
        commit_ms.append((t2 - t1) * 1e3)
    out = {}
    for name, values in (("label_commit", commit_ms), ("next_query", query_ms)):
        out[f"{name}_p50_ms"] = float(np.percentile(values, 50))
        out[f"{name}_p95_ms"] = float(np.percentile(values, 95))
        out[f"{name}_max_ms"] = float(np.max(values))
    return out


def bench_reads(store: PreferenceStore) -> dict[str, float]:
    t0 = time.perf_counter()
    data = store.preference_data()
    t1 = time.perf_counter()
    store.stats()
    t2 = time.perf_counter()
    tokens = []
    for _ in range(20):  # what a labeller tab's status refresh pays while nothing changed
        t = time.perf_counter()
        store.change_token()
        tokens.append(time.perf_counter() - t)
    return {
        "preference_data_pairs": len(data),
        "preference_data_s": t1 - t0,
        "stats_s": t2 - t1,
        "change_token_ms": 1e3 * float(np.median(tokens)),
    }


@contextlib.contextmanager
def store_location(backend: str, args: argparse.Namespace) -> Iterator[str]:
    """A new store's location on ``backend``, removed afterwards."""
    if backend == "sqlite":
        with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
            yield str(Path(tmp) / "bench.db")
    elif args.pg_url is not None:
        try:
            yield args.pg_url
        finally:
            drop_store(args.pg_url)
    else:
        with start_cluster(durable=True) as cluster:
            yield cluster.create_database("bench")


def store_mb(location: str) -> float:
    """The store file's size, or the PostgreSQL database's (data files, not the WAL)."""
    if "://" not in location:
        return Path(location).stat().st_size / 2**20
    import psycopg

    with psycopg.connect(location) as conn:
        row = conn.execute("SELECT pg_database_size(current_database())").fetchone()
    return int(row[0]) / 2**20


def run_backend(backend: str, args: argparse.Namespace) -> dict[str, float]:
    """Inserts, then labels (with a writer process if asked), then reads, on a new store."""
    with store_location(backend, args) as location, PreferenceStore.open(location) as store:
        figures: dict[str, float] = {"store": display(location) if "://" in location else "file"}
        figures |= bench_inserts(store, args)
        stop, writer = mp.get_context("spawn").Event(), None
        if args.with_writer:
            writer = mp.get_context("spawn").Process(
                target=_writer, args=(location, stop, args.seg_len, args.dim)
            )
            writer.start()
            time.sleep(1.0)
        figures |= bench_labels(store, args)
        if writer is not None:
            stop.set()
            writer.join()
        figures |= bench_reads(store)
        figures["store_mb"] = store_mb(location)
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=20_000, help="auto pairs to insert")
    parser.add_argument("--batch", type=int, default=500, help="auto pairs per transaction")
    parser.add_argument("--labels", type=int, default=300, help="human labels to commit")
    parser.add_argument("--seg-len", type=int, default=20, help="steps per segment (L)")
    parser.add_argument("--dim", type=int, default=50, help="embedding size (D)")
    parser.add_argument(
        "--with-writer",
        action="store_true",
        help="time labels while another process inserts auto pairs",
    )
    parser.add_argument("--dir", type=Path, default=None, help="folder for the SQLite file")
    parser.add_argument(
        "--pg-url",
        default=None,
        help="an empty PostgreSQL database to measure (default: a throwaway local cluster)",
    )
    parser.add_argument(
        "--backends", default=",".join(BACKENDS), help="comma-separated, default both"
    )
    args = parser.parse_args()
    backends = [b for b in args.backends.split(",") if b]
    if not backends or any(b not in BACKENDS for b in backends):
        parser.error(f"--backends takes some of {BACKENDS}, got {args.backends!r}")
    if args.pg_url is not None and "postgresql" in backends and not database_is_empty(args.pg_url):
        parser.error(  # its tables are dropped at the end
            f"--pg-url {display(args.pg_url)}: the database is not empty; give the benchmark an"
            " empty one (createdb NAME): it drops the store's tables afterwards"
        )

    results = {backend: run_backend(backend, args) for backend in backends}
    print(f"{'':28s}" + "".join(f"{b:>14s}" for b in backends))
    for key in results[backends[0]]:
        cells = []
        for b in backends:
            value = results[b][key]
            cells.append(f"{value:14.3f}" if isinstance(value, float) else f"{value!s:>14}")
        print(f"{key:28s}" + "".join(cells))
    settings = {"pairs_arg": args.pairs, "batch": args.batch, "labels": args.labels}
    settings |= {"seg_len": args.seg_len, "dim": args.dim, "with_writer": bool(args.with_writer)}
    print(json.dumps(settings | {"backends": results}))


if __name__ == "__main__":
    main()
