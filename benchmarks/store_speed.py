"""Preference-store speed: auto-pair inserts, human-label commit latency, effective-label reads.

    python benchmarks/store_speed.py                      # defaults finish in well under a minute
    python benchmarks/store_speed.py --pairs 200000 --labels 2000 --with-writer

Prints a table, then (last stdout line) one JSON object with the figures. Targets: auto-pair
inserts >= 5,000 pairs/s (20x50 float32 embeddings per segment), label commit p95 <= 20 ms.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

import numpy as np

from dip_core.store import PreferenceStore, SegmentIn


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
    return {"preference_data_pairs": len(data), "preference_data_s": t1 - t0, "stats_s": t2 - t1}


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
    parser.add_argument("--dir", type=Path, default=None, help="folder for the store file")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        path = Path(tmp) / "bench.db"
        with PreferenceStore.open(path) as store:
            figures: dict[str, float] = {"pairs_arg": args.pairs, "batch": args.batch}
            figures |= bench_inserts(store, args)
            stop, writer = mp.get_context("spawn").Event(), None
            if args.with_writer:
                writer = mp.get_context("spawn").Process(
                    target=_writer, args=(str(path), stop, args.seg_len, args.dim)
                )
                writer.start()
                time.sleep(1.0)
            figures |= bench_labels(store, args)
            if writer is not None:
                stop.set()
                writer.join()
            figures |= bench_reads(store)
            figures["store_mb"] = path.stat().st_size / 2**20
    figures["with_writer"] = bool(args.with_writer)
    for key, value in figures.items():
        print(
            f"{key:28s} {value:12.3f}" if isinstance(value, float) else f"{key:28s} {value!s:>12}"
        )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
