"""Property-based tests of the store over random label histories (Hypothesis).

A history is a list of operations on a few pairs: people and a teacher label (left, right,
equal, skip) and undo their newest label. The store must give every pair the effective label a
plain Python model of the rule gives, and export -> import -> export must reproduce the export.
Both run on SQLite and on PostgreSQL, and export -> import also moves stores between the two.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import re
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import STORE_BACKENDS, new_database
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dip_core.store import PreferenceStore, SegmentIn
from dip_core.store.export import export_store, import_export

PEOPLE = {"alice": "human", "bob": "human", "oracle": "teacher"}
PRECEDENCE = {"human": 0, "teacher": 1, "auto": 2}
N_AUTO, N_QUERY = 2, 2

operation = st.tuples(
    st.sampled_from(sorted(PEOPLE)),
    st.integers(0, N_AUTO + N_QUERY - 1),
    st.sampled_from(["left", "right", "equal", "skip", "undo"]),
)
histories = st.lists(operation, max_size=25)


@dataclasses.dataclass
class Row:
    id: int
    pair: int
    source: str
    labeler: str
    choice: str
    undone: bool = False


def _segment(rng: np.random.Generator, source: str) -> SegmentIn:
    return SegmentIn(
        source, "ep", int(rng.integers(0, 50)), rng.standard_normal((4, 3)).astype(np.float32),
        rng.integers(0, 6, 4), task_return=float(rng.integers(0, 2)),
        clip=rng.integers(0, 255, (4, 8, 8, 3), dtype=np.uint8) if source == "agent" else None,
    )  # fmt: skip


@contextlib.contextmanager
def _locations(backends: tuple[str, ...], cluster) -> Iterator[list[Path | str]]:
    """One new store location per backend (a file in a temporary folder, or a new database)."""
    made: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        out: list[Path | str] = []
        for i, backend in enumerate(backends):
            if backend == "sqlite":
                out.append(Path(tmp) / f"store{i}.sqlite")
            else:
                out.append(new_database(cluster, f"prop{i}"))
                made.append(out[-1].rsplit("/", 1)[1])
        try:
            yield out
        finally:
            for database in made:
                cluster.drop_database(database)


def _build(
    path: Path | str, ops: list[tuple[str, int, str]], sides: list[str]
) -> tuple[list, list]:
    """Apply ``ops`` to a new store; return its pair ids and the model's label rows."""
    rng = np.random.default_rng(0)
    rows: list[Row] = []
    with PreferenceStore.open(path) as store:
        auto = store.add_auto_pairs(
            [_segment(rng, "demo") for _ in range(N_AUTO)],
            [_segment(rng, "agent") for _ in range(N_AUTO)],
            demo_side=sides,
        )
        for pid, side in zip(auto, sides, strict=True):
            (label,) = [h for h in store.history(pid)]
            rows.append(Row(label.id, pid, "auto", "auto", side))
        seg_ids = store.add_segments([_segment(rng, "agent") for _ in range(2 * N_QUERY)])
        queries = store.add_pairs(list(zip(seg_ids[0::2], seg_ids[1::2], strict=True)), "query")
        pairs = auto + queries
        for who, index, action in ops:
            if action == "undo":
                undone = store.undo_last(who)
                live = [r for r in rows if r.labeler == who and not r.undone]
                assert (undone is None) == (not live)
                if live:
                    max(live, key=lambda r: r.id).undone = True
                store.release(who)  # undo leases the pair back; the next ops skip the queue
                continue
            label_id = store.submit_label(
                pairs[index], action, source=PEOPLE[who], labeler_id=who,
                shown_at=time.time(), require_lease=False,
            )  # fmt: skip
            rows.append(Row(label_id, pairs[index], PEOPLE[who], who, action))
    return pairs, rows


def _expected(rows: list[Row], pair: int) -> tuple[str, str] | None:
    live = [r for r in rows if r.pair == pair and not r.undone and r.choice != "skip"]
    if not live:
        return None
    best = min(live, key=lambda r: (PRECEDENCE[r.source], -r.id))
    return best.choice, best.source


@pytest.mark.parametrize("backend", STORE_BACKENDS)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=histories, sides=st.lists(st.sampled_from(["left", "right"]), min_size=2, max_size=2))
def test_effective_label_follows_the_rule(pg_cluster, backend, ops, sides):
    with _locations((backend,), pg_cluster) as (path,):
        pairs, rows = _build(path, ops, sides)
        with PreferenceStore.open(path, create=False) as store:
            data = store.preference_data()
            got = dict(zip(data.pair_ids.tolist(), data.label_source.tolist(), strict=True))
            for pid in pairs:
                want = _expected(rows, pid)
                eff = store.pair(pid).effective
                assert (None if eff is None else (eff.choice, eff.source)) == want
                assert got.get(pid) == (None if want is None else want[1])
                if want is not None:  # the reward trainer's target: P(left preferred)
                    target = data.target[data.pair_ids.tolist().index(pid)]
                    assert target == {"left": 1.0, "right": 0.0, "equal": 0.5}[want[0]]
                hist = store.history(pid)
                assert [h.id for h in hist] == sorted(h.id for h in hist)  # append-only order
                assert {h.id for h in hist if h.undone} == {
                    r.id for r in rows if r.pair == pid and r.undone
                }
            stats = store.stats()
            wants = [_expected(rows, p) for p in pairs]
            assert stats.unlabelled_pairs == sum(w is None for w in wants)
            assert stats.effective_by_source == dict(
                collections.Counter(w[1] for w in wants if w is not None)
            )


def _export_files(folder: Path) -> dict[str, bytes]:
    files = {}
    for f in sorted(folder.rglob("*")):
        if f.is_file():
            data = f.read_bytes()
            if f.name == "README.md":  # names its own folder and the export time
                data = data.replace(folder.name.encode(), b"EXPORT")
                data = re.sub(rb"Exported [0-9-]+ [0-9:]+", b"Exported TIME", data)
            if f.name == "info.json":  # its export time and source path differ by design
                info = json.loads(data)
                info.pop("exported_at"), info.pop("source_store")
                data = json.dumps(info, sort_keys=True).encode()
            files[str(f.relative_to(folder))] = data
    return files


@pytest.mark.parametrize(
    "backends",
    [("sqlite", "sqlite"), ("sqlite", "postgresql"), ("postgresql", "sqlite")],
    ids=lambda b: "-to-".join(b),
)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=histories, sides=st.lists(st.sampled_from(["left", "right"]), min_size=2, max_size=2))
def test_export_import_export_is_identity(pg_cluster, backends, ops, sides):
    with tempfile.TemporaryDirectory() as tmp, _locations(backends, pg_cluster) as (src, dst):
        tmp = Path(tmp)
        _build(src, ops, sides)
        export_store(src, tmp / "export_a")
        import_export(tmp / "export_a", dst)
        export_store(dst, tmp / "export_b")
        assert _export_files(tmp / "export_a") == _export_files(tmp / "export_b")
        with PreferenceStore.open(src) as a, PreferenceStore.open(dst) as b:
            assert a.histories() == b.histories() and a.pairs() == b.pairs()
            da, db = a.preference_data(), b.preference_data()
            assert np.array_equal(da.pair_ids, db.pair_ids)
            assert np.array_equal(da.target, db.target)
