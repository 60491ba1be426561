"""Preference store tests: labels, undo, queue, leases, clips, bad files, crash, concurrency.

Tests that take ``store`` or ``new_store`` run twice: on SQLite and on PostgreSQL (conftest)."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

import dip_core.store.schema as store_schema
from dip_core.store import PreferenceStore, SegmentIn, StoreError

REPO = Path(__file__).resolve().parents[1]


def seg(
    rng: np.random.Generator,
    source: str = "agent",
    *,
    length: int = 6,
    dim: int = 4,
    clip: bool = False,
    episode: str = "ep",
) -> SegmentIn:
    frames = rng.integers(0, 256, (length, 8, 8, 3), dtype=np.uint8) if clip else None
    return SegmentIn(
        source=source,
        episode=episode,
        start=int(rng.integers(0, 100)),
        embeddings=rng.standard_normal((length, dim)),
        actions=rng.integers(0, 6, length),
        task_return=float(rng.integers(0, 3)),
        clip=frames,
    )


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture
def store(new_store):
    with PreferenceStore.open(new_store()) as st:
        yield st


def query_pair(store: PreferenceStore, rng: np.random.Generator, kind: str = "query") -> int:
    a, b = store.add_segments([seg(rng), seg(rng)])
    return store.add_pairs([(a, b)], kind)[0]


def label(
    store: PreferenceStore, pair_id: int, choice: str, who: str = "alice", source: str = "human"
) -> int:
    return store.submit_label(
        pair_id, choice, source=source, labeler_id=who, shown_at=time.time(), require_lease=False
    )


def effective(store: PreferenceStore, pair_id: int) -> tuple[str | None, str | None]:
    eff = store.pair(pair_id).effective
    return (None, None) if eff is None else (eff.choice, eff.source)


# ----------------------------------------------------------------------------- records


def test_segment_round_trip_casts_dtypes(store, rng):
    original = seg(rng, "demo", clip=True)
    (seg_id,) = store.add_segments([original])
    got = store.segment(seg_id, with_clip=True)
    assert got.embeddings.dtype == np.float32 and got.actions.dtype == np.int64
    np.testing.assert_array_equal(got.embeddings, original.embeddings)
    np.testing.assert_array_equal(got.actions, original.actions)
    np.testing.assert_array_equal(got.clip, original.clip)
    np.testing.assert_array_equal(store.clip(seg_id), original.clip)
    assert (got.source, got.episode, got.start, got.length) == ("demo", "ep", original.start, 6)
    assert got.task_return == original.task_return
    assert store.segment(seg_id).clip is None


def test_segments_read_many_in_the_order_asked(store, rng):
    ids = store.add_segments([seg(rng, "demo"), seg(rng), seg(rng, "demo")])
    asked = [ids[2], ids[0], ids[2]]
    got = store.segments(asked)
    assert [s.id for s in got] == asked
    for s in got:
        one = store.segment(s.id)
        np.testing.assert_array_equal(s.embeddings, one.embeddings)
        np.testing.assert_array_equal(s.actions, one.actions)
        assert (s.source, s.episode, s.start, s.task_return) == (
            one.source, one.episode, one.start, one.task_return)  # fmt: skip
    assert store.segments([]) == []
    with pytest.raises(StoreError, match=rf"no segments with ids \[{ids[2] + 7}\]"):
        store.segments([ids[0], ids[2] + 7])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"source": "expert"}, "source must be one of"),
        ({"actions": np.zeros(5, np.int64)}, r"actions must have shape \(6,\)"),
        ({"embeddings": np.zeros(6, np.float32)}, r"shape \(L, D\)"),
        ({"actions": np.zeros(6, np.float32)}, "field 'actions' must hold int64"),
        ({"clip": np.zeros((6, 8, 8, 3), np.float32)}, "clip must be uint8"),
        ({"clip": np.zeros((5, 8, 8, 3), np.uint8)}, r"clip must be uint8 of shape \(6, H, W, 3\)"),
        ({"episode": ""}, "non-empty str"),
    ],
)
def test_segment_in_rejects_bad_fields(kwargs, match):
    fields = {
        "source": "agent",
        "episode": "e",
        "start": 0,
        "embeddings": np.zeros((6, 4), np.float32),
        "actions": np.zeros(6, np.int64),
    }
    with pytest.raises(StoreError, match=match):
        SegmentIn(**{**fields, **kwargs})


def test_auto_pairs_alternate_demo_side_and_get_auto_labels(store, rng):
    ids = store.add_auto_pairs([seg(rng, "demo") for _ in range(4)], [seg(rng) for _ in range(4)])
    pairs = store.pairs(ids)
    assert [p.demo_side for p in pairs] == ["left", "right", "left", "right"]
    assert [p.auto_choice for p in pairs] == ["left", "right", "left", "right"]
    for p in pairs:
        demo = p.left_id if p.demo_side == "left" else p.right_id
        assert store.segment(demo).source == "demo"
        assert p.effective.source == "auto" and p.effective.choice == p.demo_side
    data = store.preference_data()
    np.testing.assert_array_equal(data.target, [1.0, 0.0, 1.0, 0.0])
    assert list(data.label_source) == ["auto"] * 4
    ids = store.add_auto_pairs([seg(rng, "demo")], [seg(rng)], demo_side=["right"])
    assert store.pair(ids[0]).demo_side == "right"


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda st, a, d: st.add_pairs([(a, d)], "auto", auto_choice="left"), "prefers its demo"),
        (lambda st, a, d: st.add_pairs([(a, 999)], "query"), "no segment with id 999"),
        (lambda st, a, d: st.add_pairs([(a, a)], "query"), "two different segments"),
        (lambda st, a, d: st.add_pairs([(a, d)], "query", auto_choice="left"), "not allowed"),
        (lambda st, a, d: st.add_pairs([(d, a)], "auto"), "auto_choice is required"),
        (lambda st, a, d: st.add_pairs([(d, a)], "demo"), "kind must be one of"),
        (lambda st, a, d: st.add_auto_pairs([seg(np.random.default_rng())], []), "1 demo segments"),
        (lambda st, a, d: st.set_priorities([42], [1.0]), r"no pairs with ids \[42\]"),
    ],
)
def test_add_pairs_rejects_bad_input(store, rng, call, match):
    agent, demo = store.add_segments([seg(rng), seg(rng, "demo")])
    with pytest.raises(StoreError, match=match):
        call(store, agent, demo)
    assert store.stats().pairs == 0


# ----------------------------------------------------------------------------- labels


def test_effective_label_precedence_human_over_teacher_over_auto(store, rng):
    (pid,) = store.add_auto_pairs([seg(rng, "demo")], [seg(rng)], demo_side=["left"])
    assert effective(store, pid) == ("left", "auto")
    label(store, pid, "right", "oracle", "teacher")
    assert effective(store, pid) == ("right", "teacher")
    label(store, pid, "equal", "alice")
    assert effective(store, pid) == ("equal", "human")
    label(store, pid, "left", "oracle", "teacher")  # newer, but a teacher never beats a human
    assert effective(store, pid) == ("equal", "human")
    label(store, pid, "skip", "bob")  # a skip never becomes effective
    assert effective(store, pid) == ("equal", "human")
    assert store.undo_last("bob") is not None  # undo bob's skip
    assert store.undo_last("alice") is not None
    assert effective(store, pid) == ("left", "teacher")
    store.undo_last("oracle")
    assert effective(store, pid) == ("right", "teacher")
    store.undo_last("oracle")
    assert effective(store, pid) == ("left", "auto")
    assert store.undo_last("oracle") is None


def test_history_is_append_only_with_supersedes_and_undo(store, rng, raw):
    (pid,) = store.add_auto_pairs([seg(rng, "demo")], [seg(rng)])
    auto_id = store.history(pid)[0].id
    first = label(store, pid, "right")
    second = label(store, pid, "equal")
    undo = store.undo_last("alice")
    hist = store.history(pid)
    assert [h.id for h in hist] == [auto_id, first, second, undo]
    assert [h.kind for h in hist] == ["label", "label", "label", "undo"]
    assert [h.supersedes for h in hist] == [None, auto_id, first, None]
    assert [h.undone for h in hist] == [False, False, True, False]
    assert hist[3].undoes == second and hist[3].choice is None
    assert effective(store, pid) == ("right", "human")
    # undo rows are appended, nothing is updated or deleted
    assert raw(store.path, "SELECT count(*) FROM labels") == [(4,)]


def test_submit_label_rejects_unknown_values_and_writes_nothing(store, rng):
    pid = query_pair(store, rng)
    store.next_query("alice")
    for kwargs, match in [
        ({"choice": "maybe"}, r"label for pair \d+: field 'choice' must be one of"),
        ({"choice": "left", "source": "auto"}, "field 'source' must be one of"),
        ({"choice": "left", "labeler_id": ""}, "labeler_id must be a non-empty str"),
        ({"choice": "left", "shown_at": float("nan")}, "field 'shown_at'"),
    ]:
        args = {"source": "human", "labeler_id": "alice", "shown_at": 1.0, **kwargs}
        with pytest.raises(StoreError, match=match):
            store.submit_label(pid, args.pop("choice"), **args)
    assert store.history(pid) == []


def test_preference_data_targets_weights_and_exclusions(store, rng):
    auto = store.add_auto_pairs([seg(rng, "demo") for _ in range(2)], [seg(rng) for _ in range(2)])
    q_equal, q_skip, q_none = (query_pair(store, rng) for _ in range(3))
    label(store, auto[0], "right")
    label(store, q_equal, "equal", "oracle", "teacher")
    label(store, q_skip, "skip")
    data = store.preference_data(human_weight=3.0)
    assert list(data.pair_ids) == [auto[0], auto[1], q_equal]
    np.testing.assert_array_equal(data.target, [0.0, 0.0, 0.5])
    np.testing.assert_array_equal(data.weight, [3.0, 1.0, 3.0])  # human and teacher labels
    assert list(data.label_source) == ["human", "auto", "teacher"]
    assert data.left_emb.shape == (3, 6, 4) and data.left_emb.dtype == np.float32
    assert data.right_act.shape == (3, 6) and data.right_act.dtype == np.int64
    p0 = store.pair(auto[0])
    np.testing.assert_array_equal(data.left_emb[0], store.segment(p0.left_id).embeddings)
    np.testing.assert_array_equal(data.right_act[0], store.segment(p0.right_id).actions)
    assert list(store.preference_data(pair_ids=[q_equal, q_none]).pair_ids) == [q_equal]
    a, b = store.add_segments([seg(rng, length=9), seg(rng, length=9)])
    store.add_pairs([(a, b)], "added")
    label(store, store.stats().pairs, "left")
    with pytest.raises(StoreError, match=r"one segment shape.*\(9,4\)"):
        store.preference_data()


# ----------------------------------------------------------------------------- queue


def test_queue_serves_queries_first_then_auto_by_priority(store, rng):
    auto = store.add_auto_pairs([seg(rng, "demo") for _ in range(3)], [seg(rng) for _ in range(3)])
    store.set_priorities(auto, [0.1, 0.9, 0.5])
    q_low = query_pair(store, rng)
    q_high = query_pair(store, rng, "added")
    store.set_priorities([q_high], [2.0])
    served = []
    while (q := store.next_query("alice")) is not None:
        served.append((q.pair_id, q.tier))
        store.submit_label(q.pair_id, "left", source="human", labeler_id="alice", shown_at=1.0)
    assert served == [
        (q_high, "pending"),
        (q_low, "pending"),
        (auto[1], "review"),
        (auto[2], "review"),
        (auto[0], "review"),
    ]
    assert store.next_query("bob") is None  # every pair has a human label now


def test_priorities_of_many_pairs_set_at_once_as_one_by_one(store, rng):
    # enough pairs for PostgreSQL's one-statement update; a repeated id keeps its last value
    auto = store.add_auto_pairs(
        [seg(rng, "demo") for _ in range(30)], [seg(rng) for _ in range(30)]
    )
    values = [float(i) / 10 for i in range(25)]
    store.set_priorities(auto[:25] + [auto[3]], values + [99.0])
    expected = dict(zip(auto[:25], values, strict=True)) | {auto[3]: 99.0}
    got = {p.id: p.priority for p in store.pairs(auto)}
    assert got == expected | dict.fromkeys(auto[25:], 0.0)
    assert store.next_query("alice").pair_id == auto[3]


def test_skipped_pair_goes_to_the_next_labeler_not_back(store, rng):
    pid = query_pair(store, rng)
    q = store.next_query("alice")
    store.submit_label(q.pair_id, "skip", source="human", labeler_id="alice", shown_at=1.0)
    assert store.next_query("alice") is None
    assert store.next_query("bob").pair_id == pid


def test_lease_is_exclusive_renewable_releasable_and_expires(store, rng):
    p1, p2 = query_pair(store, rng), query_pair(store, rng)
    qa = store.next_query("alice")
    qb = store.next_query("bob")
    assert {qa.pair_id, qb.pair_id} == {p1, p2}
    assert store.next_query("carol") is None
    again = store.next_query("alice")
    assert again.pair_id == qa.pair_id and again.lease_expires >= qa.lease_expires
    store.release("alice")
    assert store.next_query("carol").pair_id == qa.pair_id
    store.release("carol")
    short = store.next_query("dave", lease_seconds=0.05)
    time.sleep(0.1)
    assert store.next_query("erin").pair_id == short.pair_id  # expired: taken over


def test_label_for_a_pair_not_leased_to_the_labeler_is_refused(store, rng):
    p1, p2 = query_pair(store, rng), query_pair(store, rng)
    qa = store.next_query("alice")
    other = p2 if qa.pair_id == p1 else p1
    kwargs = {"source": "human", "labeler_id": "alice", "shown_at": 1.0}
    with pytest.raises(StoreError, match="refused, the pair is leased to nobody"):
        store.submit_label(other, "left", **kwargs)
    store.next_query("bob")  # bob holds `other`
    with pytest.raises(StoreError, match="leased to another labeler"):
        store.submit_label(other, "left", **kwargs, require_lease=False)
    with pytest.raises(StoreError, match="no pair with id 99"):
        store.submit_label(99, "left", **kwargs)
    assert store.history(other) == []
    label_id = store.submit_label(qa.pair_id, "left", **kwargs)
    with pytest.raises(StoreError, match="leased to nobody"):  # a double click
        store.submit_label(qa.pair_id, "right", **kwargs)
    assert [h.id for h in store.history(qa.pair_id)] == [label_id]


def test_undo_leases_the_pair_back_for_relabelling(store, rng):
    pid, _ = query_pair(store, rng), query_pair(store, rng)
    q = store.next_query("alice")
    store.submit_label(q.pair_id, "left", source="human", labeler_id="alice", shown_at=1.0)
    store.next_query("alice")  # moves on to the other pair
    store.undo_last("alice")
    assert store.next_query("alice").pair_id == pid
    assert store.next_query("bob").pair_id != pid
    store.submit_label(pid, "right", source="human", labeler_id="alice", shown_at=2.0)
    assert effective(store, pid) == ("right", "human")


def test_undoing_a_skip_does_not_hand_back_a_pair_another_person_answered(store, rng):
    pid = query_pair(store, rng)
    q = store.next_query("alice")
    store.submit_label(q.pair_id, "skip", source="human", labeler_id="alice", shown_at=1.0)
    assert store.next_query("bob").pair_id == pid  # alice's skip leaves the pair to others
    store.submit_label(pid, "left", source="human", labeler_id="bob", shown_at=2.0)
    assert store.undo_last("alice") is not None
    assert store.next_query("alice") is None  # bob answered it: not alice's to answer again
    with pytest.raises(StoreError, match="leased to nobody"):
        store.submit_label(pid, "right", source="human", labeler_id="alice", shown_at=3.0)
    assert effective(store, pid) == ("left", "human")


def test_rewind_removes_unlabelled_trainer_pairs_after_the_marks_and_never_reuses_ids(store, rng):
    kept_before = store.add_auto_pairs([seg(rng, "demo")], [seg(rng)])
    marks = store.marks()
    auto = store.add_auto_pairs([seg(rng, "demo", clip=True) for _ in range(3)],
                                [seg(rng, clip=True) for _ in range(3)])  # fmt: skip
    leased, labelled, queried = (query_pair(store, rng) for _ in range(3))
    label(store, labelled, "left", "alice")
    label(store, auto[1], "skip", "bob")  # a person saw it: kept too
    assert store.next_query("carol").pair_id == leased  # the oldest unanswered query
    removed, kept = store.rewind(marks)
    assert (removed, kept) == (3, 3)
    assert {p.id for p in store.pairs()} == {*kept_before, auto[1], labelled, leased}
    assert queried not in {p.id for p in store.pairs()}
    used = {i for p in store.pairs() for i in (p.left_id, p.right_id)}
    assert set(store.segment_ids()) == used  # orphaned segments (and clips) went with them
    assert store.integrity_check() == "ok"
    (new,) = store.add_auto_pairs([seg(rng, "demo")], [seg(rng)])
    assert new > max(auto + [queried, labelled, leased])  # removed ids are not handed out again
    assert min(store.segment_ids()[-2:]) > max(used)
    assert store.rewind(store.marks()) == (0, 0)
    assert (store.bump_counter("x"), store.bump_counter("x"), store.bump_counter("y")) == (1, 2, 1)


def test_people_are_served_only_pairs_with_both_clips(store, rng):
    (no_clips,) = store.add_auto_pairs([seg(rng, "demo")], [seg(rng)], priority=5.0)
    (one_clip,) = store.add_auto_pairs([seg(rng, "demo", clip=True)], [seg(rng)], priority=4.0)
    (both,) = store.add_auto_pairs([seg(rng, "demo", clip=True)], [seg(rng, clip=True)])
    q = store.next_query("alice", with_clips=True)
    assert q.pair_id == both and q.left.clip is not None and q.right.clip is not None
    store.submit_label(both, "left", source="human", labeler_id="alice", shown_at=1.0)
    assert store.next_query("alice", with_clips=True) is None  # never a pair it cannot show
    assert store.next_query("oracle").pair_id == no_clips  # a teacher needs no clips
    assert one_clip in {p.id for p in store.pairs()}


def test_threads_can_share_one_store_object(store, rng):
    pids = [query_pair(store, rng) for _ in range(40)]
    answered: dict[str, list[int]] = {}

    def work(who: str) -> None:
        mine = answered.setdefault(who, [])
        while (q := store.next_query(who)) is not None:
            store.submit_label(q.pair_id, "left", source="human", labeler_id=who, shown_at=1.0)
            mine.append(q.pair_id)

    threads = [threading.Thread(target=work, args=(f"tab{i}",)) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    done = [pid for mine in answered.values() for pid in mine]
    assert sorted(done) == pids  # every pair answered exactly once
    assert store.stats().labels_by_source == {"human": 40}


def test_query_carries_segments_clips_and_position(store, rng):
    (pid,) = store.add_auto_pairs(
        [seg(rng, "demo", clip=True)], [seg(rng, clip=True)], demo_side=["right"]
    )
    q = store.next_query("alice", lease_seconds=30)
    assert (q.pair_id, q.kind, q.auto_choice, q.demo_side) == (pid, "auto", "right", "right")
    assert q.right.source == "demo" and q.left.clip.shape == (6, 8, 8, 3)
    assert 29 < q.lease_expires - q.leased_at <= 30


# ----------------------------------------------------------------------------- clips, stats


def test_clip_cap_evicts_oldest_but_keeps_labelled_and_leased(new_store, rng):
    one = len(zlib.compress(seg(rng, clip=True).clip.tobytes(), 3))  # random frames: ~constant
    path = new_store("c")
    with PreferenceStore.open(path, clip_cap_bytes=int(6.5 * one)) as st:
        ids = st.add_segments([seg(rng, clip=True) for _ in range(4)])
        labelled = st.add_pairs([(ids[0], ids[1])], "query")[0]
        st.add_pairs([(ids[2], ids[3])], "query")
        label(st, labelled, "left", "bob")  # a human label protects ids[0], ids[1]
        assert st.next_query("alice") is not None  # the lease protects ids[2], ids[3]
        new = st.add_segments([seg(rng, clip=True) for _ in range(3)])
        kept = [i for i in ids + new if st.clip(i) is not None]
        assert kept == ids + new[1:]  # 7 clips over a 6.5 cap: the oldest evictable one went
        assert st.stats().clip_bytes <= 6.5 * one
        st.undo_last("bob")  # an undone human label still protects its clips
    with PreferenceStore.open(path, clip_cap_bytes=one) as st:
        newest = st.add_segments([seg(rng, clip=True)])
        assert [i for i in ids + new + newest if st.clip(i) is not None] == ids
        assert st.segment(newest[0]).length == 6  # the segment itself stays


def test_stats_counts_and_agreement(store, rng):
    auto = store.add_auto_pairs([seg(rng, "demo") for _ in range(3)], [seg(rng) for _ in range(3)])
    query_pair(store, rng)
    label(store, auto[0], store.pair(auto[0]).auto_choice)  # agrees
    label(store, auto[1], "equal")  # disagrees
    label(store, auto[2], "skip")  # not counted
    stats = store.stats()
    assert (stats.pairs, stats.segments) == (4, 8)
    assert stats.pairs_by_kind == {"auto": 3, "query": 1}
    assert stats.labels_by_source == {"auto": 3, "human": 3}
    assert stats.effective_by_source == {"auto": 1, "human": 2}
    assert stats.unlabelled_pairs == 1
    assert (stats.agreement, stats.agreement_pairs) == (0.5, 2)
    assert stats.last_update is not None and store.integrity_check() == "ok"


def test_pairs_waiting_for_people_count_auto_labelled_ones_and_need_clips(store, rng):
    """What a labeller reads as waiting: pairs with clips nobody has answered, auto-labelled
    demo-vs-agent pairs included (the queue serves them for review); a skip leaves one waiting."""
    demos = [seg(rng, "demo", clip=True) for _ in range(3)]
    auto = store.add_auto_pairs(demos, [seg(rng, clip=True) for _ in range(3)])
    store.add_auto_pairs([seg(rng, "demo")], [seg(rng)])  # no clips: never shown to a person
    a, b, c, d = store.add_segments([seg(rng, clip=True) for _ in range(4)])
    queries = store.add_pairs([(a, b), (c, d)], "query")
    assert store.stats().waiting_for_people == {"auto": 3, "query": 2}
    label(store, auto[0], "left")
    label(store, queries[0], "right", source="teacher")
    label(store, auto[1], "skip", who="bob")
    undone = label(store, queries[1], "equal", who="carol")
    assert store.stats().waiting_for_people == {"auto": 2}
    assert undone and store.undo_last("carol") is not None  # an undone answer answers nothing
    assert store.stats().waiting_for_people == {"auto": 2, "query": 1}


# ----------------------------------------------------------------------------- bad files


def _sidecars_removed(path: Path) -> None:
    for suffix in ("-wal", "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


def _make_store(path: Path, rng, n: int = 60) -> None:
    with PreferenceStore.open(path) as st:
        st.add_auto_pairs([seg(rng, "demo") for _ in range(n)], [seg(rng) for _ in range(n)])


def _truncate(path: Path) -> None:
    with path.open("r+b") as fh:
        fh.truncate(path.stat().st_size // 2)


def _newer(path: Path) -> None:
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA user_version = 99")
    conn.close()


def _garbage(path: Path) -> None:
    path.write_bytes(os.urandom(8192))


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (_truncate, r"corrupt or truncated .*left unchanged"),
        (_newer, r"schema version 99 was written by a newer dip-rl .*upgrade"),
        (_garbage, r"not a SQLite preference store .*bad header"),
    ],
)
def test_open_refuses_bad_files_and_leaves_them_unchanged(tmp_path, rng, damage, match):
    path = tmp_path / "run.db"
    _make_store(path, rng)
    damage(path)
    _sidecars_removed(path)
    before = path.read_bytes()
    with pytest.raises(StoreError, match=match) as info:
        PreferenceStore.open(path)
    assert str(path) in str(info.value)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.db"]  # no -wal/-shm left behind


@pytest.mark.parametrize("create", [True, False])
def test_an_empty_file_is_refused_not_taken_for_a_new_store(tmp_path, create):
    path = tmp_path / "empty.sqlite"
    path.touch()
    with pytest.raises(StoreError, match=r"empty \(0 bytes\), not a preference store"):
        PreferenceStore.open(path, create=create)
    assert path.stat().st_size == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.sqlite"]


def test_only_creators_may_start_a_store(tmp_path):
    with pytest.raises(StoreError, match="no preference store here"):
        PreferenceStore.open(tmp_path / "none.sqlite", create=False)
    assert not any(tmp_path.iterdir())
    with pytest.raises(StoreError, match="is a folder"):
        PreferenceStore.open(tmp_path)
    PreferenceStore.open(tmp_path / "new.sqlite").close()  # the default creates
    PreferenceStore.open(tmp_path / "new.sqlite", create=False).close()


def test_open_refuses_a_foreign_sqlite_file(tmp_path):
    path = tmp_path / "other.db"
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE t (x)")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match="not a dip-rl preference store"):
        PreferenceStore.open(path)


def test_older_schema_is_migrated_and_a_failed_migration_changes_nothing(
    tmp_path, rng, monkeypatch
):
    path = tmp_path / "old.db"
    _make_store(path, rng, n=3)

    def add_note_column(conn: sqlite3.Connection) -> None:
        conn.execute("ALTER TABLE pairs ADD COLUMN note TEXT")

    def broken(conn: sqlite3.Connection) -> None:
        conn.execute("ALTER TABLE pairs ADD COLUMN other TEXT")
        raise RuntimeError("migration bug")

    now = store_schema.schema_version()  # the file's version; the code pretends one newer
    monkeypatch.setitem(store_schema.MIGRATIONS, now + 1, broken)
    with pytest.raises(RuntimeError, match="migration bug"):
        PreferenceStore.open(path)
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == now
    assert "other" not in [r[1] for r in conn.execute("PRAGMA table_info(pairs)")]
    conn.close()
    monkeypatch.setitem(store_schema.MIGRATIONS, now + 1, add_note_column)
    with PreferenceStore.open(path) as st:
        assert st.stats().pairs == 3 and st.integrity_check() == "ok"
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == now + 1
    assert "note" in [r[1] for r in conn.execute("PRAGMA table_info(pairs)")]
    conn.close()


# ----------------------------------------------------------------------------- processes

_CRASH_CHILD = """
import sys, time
import numpy as np
from dip_core.store import PreferenceStore, SegmentIn
rng = np.random.default_rng(1)
def seg(source):
    return SegmentIn(source, "e", 0, rng.standard_normal((20, 50)), rng.integers(0, 6, 20))
store = PreferenceStore.open(sys.argv[1])
while True:
    ids = store.add_auto_pairs([seg("demo") for _ in range(50)], [seg("agent") for _ in range(50)])
    print("P", ids[0], ids[-1], flush=True)
    for _ in range(5):
        q = store.next_query("crash")
        i = store.submit_label(q.pair_id, "right", source="human", labeler_id="crash",
                               shown_at=time.time())
        print("L", i, q.pair_id, flush=True)
"""


def _child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


def test_acknowledged_labels_survive_sigkill(tmp_path, new_store):
    path = new_store("crash")
    script = tmp_path / "child.py"
    script.write_text(_CRASH_CHILD)
    child = subprocess.Popen(
        [sys.executable, str(script), str(path)],
        stdout=subprocess.PIPE,
        text=True,
        env=_child_env(),
    )
    acked: list[list[str]] = []
    deadline = time.monotonic() + 300  # a safety net only: the loop waits for 60 acks
    while sum(a[0] == "L" for a in acked) < 60 and time.monotonic() < deadline:
        line = child.stdout.readline()
        if not line:
            break
        acked.append(line.split())
    child.send_signal(signal.SIGKILL)
    rest, _ = child.communicate(timeout=10)
    acked += [line.split() for line in rest.splitlines() if line.strip()]
    assert child.returncode == -signal.SIGKILL
    labels = {int(a[1]): int(a[2]) for a in acked if a[0] == "L"}
    last_pair = max(int(a[2]) for a in acked if a[0] == "P")
    assert len(labels) >= 60
    with PreferenceStore.open(path) as st:
        assert st.integrity_check() == "ok"
        for label_id, pair_id in labels.items():
            hist = {h.id: h for h in st.history(pair_id)}
            assert hist[label_id].labeler == "crash" and hist[label_id].choice == "right"
        assert st.stats().pairs >= last_pair
    if isinstance(path, Path):
        conn = sqlite3.connect(path)
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        conn.close()


_WRITER = """
import json, os, sys, time
import numpy as np
from dip_core.store import PreferenceStore, SegmentIn
rng = np.random.default_rng(2)
def seg(source):
    return SegmentIn(source, "e", 0, rng.standard_normal((20, 50)), rng.integers(0, 6, 20))
store = PreferenceStore.open(sys.argv[1])
stop, cap = sys.argv[2], time.monotonic() + 600  # adds pairs until the test makes the stop file
pairs = []
while not os.path.exists(stop) and time.monotonic() < cap:
    demos, agents = [seg("demo") for _ in range(20)], [seg("agent") for _ in range(20)]
    pairs += store.add_auto_pairs(demos, agents)
    q = store.add_pairs([(store.pair(pairs[-1]).right_id, store.pair(pairs[-2]).left_id)], "query")
    pairs += q
print(json.dumps({"pairs": pairs}))
"""

_LABELER = """
import json, sys, time
import numpy as np
from dip_core.store import PreferenceStore
me, rng = sys.argv[3], np.random.default_rng(abs(hash(sys.argv[3])) % 1000)
store = PreferenceStore.open(sys.argv[1])
# the budget: "N" acknowledged labels, or "Ts" seconds; never past 10 minutes
budget, cap = sys.argv[2], time.monotonic() + 600
end = time.monotonic() + float(budget[:-1]) if budget.endswith("s") else None
events = []
def going():
    if time.monotonic() >= cap:
        return False
    if end is not None:
        return time.monotonic() < end
    return sum("label" in ev for ev in events) < int(budget)
while going():
    q = store.next_query(me, lease_seconds=60)
    if q is None:
        time.sleep(0.01)
        continue
    if rng.random() < 0.1:
        u = store.undo_last(me)
        events.append({"undo": u})
        continue
    choice = str(rng.choice(["left", "right", "equal", "skip"]))
    answered = time.time()
    i = store.submit_label(q.pair_id, choice, source="human", labeler_id=me,
                           shown_at=q.leased_at, answered_at=answered)
    events.append({"label": i, "pair": q.pair_id, "choice": choice,
                   "leased_at": q.leased_at, "answered_at": answered})
print(json.dumps(events))
"""


def run_writer_and_labelers(tmp_path: Path, store: Path | str, labelers, budget: str) -> dict:
    """A writer adding pairs and ``labelers`` answering them side by side, each in its own
    process, until each labeller has its ``budget`` (labels, or ``"Ts"`` seconds); then the
    writer is told to stop. Returns what each process printed."""
    for name, text in (("writer.py", _WRITER), ("labeler.py", _LABELER)):
        (tmp_path / name).write_text(text)
    stop = tmp_path / "stop-writer"

    def start(script: str, *args: str) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, str(tmp_path / script), str(store), *args],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=_child_env())  # fmt: skip

    writer = start("writer.py", str(stop))
    procs = {who: start("labeler.py", budget, who) for who in labelers}
    out = {}
    for who, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=660)
        assert proc.returncode == 0, f"{who} failed: {stderr}"
        assert "locked" not in stderr
        out[who] = json.loads(stdout)
    stop.touch()
    stdout, stderr = writer.communicate(timeout=660)
    assert writer.returncode == 0, f"writer failed: {stderr}"
    out["writer"] = json.loads(stdout)
    return out


def test_writer_and_two_labelers_share_one_store(tmp_path, new_store):
    path = new_store("shared")
    PreferenceStore.open(path).close()
    out = run_writer_and_labelers(tmp_path, path, ("ann", "ben"), budget="15")
    assert all(sum("label" in ev for ev in out[who]) == 15 for who in ("ann", "ben"))
    _check_shared_store(path, out)


def _check_shared_store(path: Path | str, out: dict, labelers=("ann", "ben")) -> None:
    with PreferenceStore.open(path) as st:
        assert st.integrity_check() == "ok"
        known = {p.id: p for p in st.pairs()}
        histories = st.histories()
    assert set(out["writer"]["pairs"]) <= set(known)
    rows = {h.id: h for hist in histories.values() for h in hist if h.source == "human"}
    acked, undos, spans = {}, 0, {}
    for who in labelers:
        for ev in out[who]:
            if "label" in ev:
                assert ev["label"] not in acked, "a label id was acknowledged twice"
                acked[ev["label"]] = (who, ev)
                spans.setdefault(ev["pair"], []).append((ev["leased_at"], ev["answered_at"], who))
            elif ev["undo"] is not None:
                undos += 1
                assert rows[ev["undo"]].kind == "undo" and rows[ev["undo"]].labeler == who
    assert acked, "the labelers answered nothing"
    for label_id, (who, ev) in acked.items():  # nothing lost, nothing extra
        row = rows[label_id]
        assert (row.pair_id, row.labeler, row.choice) == (ev["pair"], who, ev["choice"])
    assert sum(r.kind == "label" for r in rows.values()) == len(acked)
    assert sum(r.kind == "undo" for r in rows.values()) == undos
    for pair_id, pair_spans in spans.items():  # never leased to two labelers at once
        pair_spans.sort()
        for (_, end, who), (start, _, other) in zip(pair_spans, pair_spans[1:], strict=False):
            assert who == other or end <= start, f"pair {pair_id} leased to {who} and {other}"
    for pair_id, hist in histories.items():
        live_people = {
            h.labeler
            for h in hist
            if h.source == "human" and h.kind == "label" and not h.undone and h.choice != "skip"
        }
        assert len(live_people) <= 1, f"pair {pair_id} answered by {live_people}"


def test_invites_admit_their_person_until_replaced_or_revoked(new_store, raw) -> None:
    path = new_store()
    with PreferenceStore.open(path) as store:
        token = store.invite("carol")
        assert store.invitee(token) == "carol"
        assert store.invitee("not-a-token") is None and store.invitee(None) is None
        other = store.invite("dave")
        assert store.invitee(other) == "dave" and other != token
        again = store.invite("carol")  # a new link for carol: the old one stops working
        assert store.invitee(again) == "carol" and store.invitee(token) is None
        assert store.revoke("carol") and not store.revoke("carol") and not store.revoke("erin")
        assert store.invitee(again) is None and store.invitee(other) == "dave"
        records = {r.name: r for r in store.invites()}
        assert not records["carol"].active and records["dave"].active
        with pytest.raises(StoreError, match="name"):
            store.invite("auto")
    rows = raw(path, "SELECT * FROM invites")
    assert rows and not any(t in repr(rows) for t in (token, other, again))  # digests only


def test_a_schema_1_store_gains_invites_when_opened(tmp_path) -> None:
    import sqlite3

    from dip_core.store.schema import APPLICATION_ID, MIGRATIONS

    path = tmp_path / "old.db"
    conn = sqlite3.connect(path)
    MIGRATIONS[1](conn)
    conn.execute("PRAGMA user_version = 1")
    conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
    conn.commit()
    conn.close()
    with PreferenceStore.open(path) as store:
        assert store.invites() == []
        assert store.invitee(store.invite("carol")) == "carol"
