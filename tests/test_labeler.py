"""Unit tests of the labeler's parts that need no browser: clips, metrics, names, status, views."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading

import numpy as np
import pytest

from dip_core.store import PersonCounts, PreferenceStore, SegmentIn
from labeler.clips import GAP_PX, PLACEHOLDER, PairFrames, action_name
from labeler.context import SessionContext
from labeler.metrics import MetricsTail
from labeler.names import check_name
from labeler.status import researcher_markdown, status_markdown
from labeler.viewlog import ViewLog, ViewRecord, views_path

NAMES = ("noop", "left", "right", "up", "down", "do")
"""Action names as a store's task record gives them (the labeler imports no env code)."""


def test_pair_frames_compose_both_clips_at_the_same_step() -> None:
    left = np.zeros((3, 64, 64, 3), np.uint8)
    right = np.zeros((3, 64, 64, 3), np.uint8)
    left[1] = 10
    right[1] = 20
    pair = PairFrames.build(left, right, [0, 1, 5], [2, 3, 4], NAMES)
    frame = pair.composed(1)
    assert frame.shape == (64, 128 + GAP_PX, 3)
    assert (frame[:, :64] == 10).all() and (frame[:, 64 + GAP_PX :] == 20).all()
    assert (frame[:, 64 : 64 + GAP_PX] == 255).all()
    assert pair.actions(1) == ("left", "up")
    assert pair.actions(99) == ("do", "down"), "indices past the end clamp to the last step"
    assert pair.png_uri(1).startswith("data:image/png;base64,")
    assert pair.png_uri(1) is pair.png_uri(1), "URIs are cached per step"


def test_pair_frames_pad_shorter_clip_and_placeholder_for_missing() -> None:
    left = np.full((2, 64, 64, 3), 7, np.uint8)
    pair = PairFrames.build(left, None, [0, 1], [5, 5, 5, 5], NAMES)
    assert len(pair) == 4
    assert (pair.composed(3)[:, :64] == 7).all(), "a short clip holds its last frame"
    assert (pair.composed(0)[:, 64 + GAP_PX :] == PLACEHOLDER).all()
    assert pair.actions(3) == ("", "do"), "no action is shown past a segment's end"


def test_pair_frames_upscale_smaller_clip_to_match() -> None:
    small = np.zeros((1, 64, 64, 3), np.uint8)
    big = np.zeros((1, 128, 128, 3), np.uint8)
    assert PairFrames.build(small, big, [0], [0]).composed(0).shape == (128, 256 + GAP_PX, 3)


@pytest.mark.parametrize(("action", "name"), [(0, "noop"), (5, "do"), (9, "a9"), (-1, "a-1")])
def test_action_name(action: int, name: str) -> None:
    assert action_name(action, NAMES) == name


@pytest.mark.parametrize("name", ["alice", "tab-3", "B.o_b@lab", "x" * 40])
def test_check_name_accepts(name: str) -> None:
    assert check_name(name) == name


@pytest.mark.parametrize(
    "name", ["", "auto", "x" * 41, "has space", "<script>", "-lead", "é", None, 3]
)
def test_check_name_rejects(name: object) -> None:
    with pytest.raises(ValueError, match="labeler name has 1-40 characters"):
        check_name(name)


def test_metrics_tail_reads_new_lines_only_and_handles_partial_and_bad_lines(tmp_path) -> None:
    path = tmp_path / "metrics.jsonl"
    tail = MetricsTail(path)
    assert tail.poll().acc_human is None, "a missing file is not an error"
    lines = [
        {"step": 10, "episode/logs": 2},
        {
            "step": 20,
            "reward/acc_human": 0.75,
            "reward/retrained_at": 1000.0,
            "reward/answers_trained": 12,
        },
        "not json",
        {"step": 30, "episode/logs": [1, 3.5, "x", float("nan")]},
    ]
    text = "\n".join(x if isinstance(x, str) else json.dumps(x) for x in lines)
    path.write_text(text + '\n{"step": 40, "reward/acc')  # last line half-written
    status = tail.poll()
    assert (status.step, status.acc_human, status.retrained_at) == (30, 0.75, 1000.0)
    assert status.answers_trained == 12
    assert status.episode_returns == (2.0, 1.0, 3.5)
    with path.open("a") as f:
        f.write('_human": 0.5}\n')
    assert tail.poll().acc_human == 0.5 and tail.poll().step == 40
    path.write_text(json.dumps({"step": 1}) + "\n")  # truncated/replaced: start over
    status = tail.poll()
    assert status.step == 1 and status.acc_human is None and status.episode_returns == ()


def _tiny_store(path) -> tuple[PreferenceStore, int]:
    store = PreferenceStore.open(path)
    segs = [
        SegmentIn(source=s, episode=f"e{i}", start=0, embeddings=np.zeros((2, 3)), actions=[0, 1])
        for i, s in enumerate(["demo", "agent"])
    ]
    (pair_id,) = store.add_auto_pairs(segs[:1], segs[1:])
    return store, pair_id


def test_labeler_counts_and_status_text(tmp_path) -> None:
    store, pair_id = _tiny_store(tmp_path / "s.sqlite")
    query = store.next_query("alice")
    assert query is not None and query.pair_id == pair_id
    store.submit_label(
        pair_id, "right", source="human", labeler_id="alice", shown_at=100.0, answered_at=103.0
    )
    assert store.person_counts("alice") == PersonCounts(1, 3.0, skips=0, team_labels=1, people=1)
    assert store.person_counts("bob") == PersonCounts(0, None, skips=0, team_labels=1, people=1)
    stats = store.stats()
    text = status_markdown("alice", store.person_counts("alice"), stats, None)
    assert "Your answers (alice):** 1, 3.0 s each" in text
    assert stats.waiting_for_people == {}, "answered, and no clips to show anyway"
    assert "**Pairs waiting for a person:** 0 (0 agent vs agent" in text
    assert "All people's answers:** 1 by 1 person" in text
    assert "0% of 1 reviewed demo-vs-agent pairs" in researcher_markdown(store.stats(), None), (
        "alice disagreed with the auto label"
    )
    assert "No training run attached" in text
    store.undo_last("alice")
    assert store.person_counts("alice").labels == 0, "undone labels do not count"
    assert store.person_counts("alice").team_labels == 0, "nor in the total"
    store.close()


def test_status_figures_are_read_again_only_once_the_store_changed(new_store) -> None:
    """Every tab refreshes its status panel each poll; the store's figures are shared and read
    again only after a write, whichever connection made it (the trainer's, another labeller's)."""
    location = new_store("figures")
    store, pair_id = _tiny_store(location)
    ctx = SessionContext(
        store=store,
        views=None,
        metrics=None,
        rng=np.random.default_rng(0),
        rng_lock=threading.Lock(),
    )
    first, counts = ctx.stats(), ctx.person_counts("alice")
    assert ctx.stats() is first and ctx.person_counts("alice") is counts, "nothing changed"
    with PreferenceStore.open(location) as other:  # another process's connection
        other.next_query("alice")
        other.submit_label(pair_id, "left", source="human", labeler_id="alice", shown_at=1.0)
    after = ctx.stats()
    assert after is not first and after.labels_by_source == {"auto": 1, "human": 1}
    assert ctx.person_counts("alice").labels == 1 and ctx.person_counts("bob").labels == 0
    assert ctx.stats() is after
    store.close()


def test_status_text_with_training(tmp_path) -> None:
    from labeler.metrics import TrainingStatus

    store, _ = _tiny_store(tmp_path / "s.sqlite")
    training = TrainingStatus(
        step=500, acc_human=0.8, human_pairs=15, retrained_at=1000.0, episode_returns=(1.0,)
    )
    text = status_markdown("bob", PersonCounts(0, None), store.stats(), training, now=1030.0)
    research = researcher_markdown(store.stats(), training)
    assert "agrees with people:** 80% of 15 answered pairs it trained on; no held-out" in research
    assert "(30 s ago)" in text and "Training step:** 500" in research
    assert "answers from people" not in text, "no count in the metrics: none shown"
    used = dataclasses.replace(training, answers_trained=15)
    shown = status_markdown("bob", PersonCounts(0, None), store.stats(), used, now=1030.0)
    assert "retrained at" in shown and "(30 s ago), on 15 answers from people" in shown
    assert "auto label on no pairs yet; no held-out agent segments yet" in research
    assert "last reward round" not in text
    assert "agrees" not in text and "Spearman" not in text + research  # a labeller's words
    for phase, note in (
        ("last_round_done", "has had its last reward round"),
        ("evaluating", "in its final evaluation"),
        ("finished", "The run has finished"),
    ):
        done = dataclasses.replace(training, phase=phase)
        shown = status_markdown("bob", PersonCounts(0, None), store.stats(), done, now=1030.0)
        assert note in shown.splitlines()[0] and "still stored" in shown
    store.close()


def test_status_shows_reward_diagnostics_from_metrics(tmp_path) -> None:
    metrics = tmp_path / "metrics.jsonl"
    row = {
        "step": 2500,
        "reward/acc_auto_holdout": 0.93,
        "reward/n_auto_holdout": 120,
        "reward/acc_human_holdout": 0.75,
        "reward/n_human_holdout": 4,
        "reward/acc_human": 0.78,
        "reward/human_pairs": 18,
        "reward/spearman": 0.31,
        "reward/n_segments": 300,
    }
    metrics.write_text(json.dumps(row) + "\n" + json.dumps({"step": 2600, "run/phase": "x"}) + "\n")
    training = MetricsTail(metrics).poll()
    assert training.phase == "training" and training.step == 2600  # an unknown phase is ignored
    store, _ = _tiny_store(tmp_path / "s.sqlite")
    text = researcher_markdown(store.stats(), training)
    assert "78% of 18 answered pairs it trained on; 75% of 4 held-out answers" in text
    assert (
        "auto label on 93% of 120 pairs; rank agreement with logs collected 0.31 over 300" in text
    )
    store.close()


def test_view_log_round_trip(tmp_path) -> None:
    log = ViewLog(views_path(tmp_path / "prefs.sqlite"))
    assert log.path.name == "prefs.sqlite.views.jsonl"
    record = ViewRecord(
        label_id=3,
        pair_id=2,
        labeler="alice",
        kind="auto",
        flipped=True,
        demo_shown="right",
        choice_shown="right",
        choice="left",
        auto_revealed=False,
        shown_at=1.0,
        answered_at=2.0,
    )
    log.append(record)
    with log.path.open("a") as f:
        f.write("garbage\n")
    assert log.read() == [record]


def test_label_cli_refuses_missing_store(tmp_path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "dip_core.cli", "label", "--store", str(tmp_path / "none.sqlite")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "no preference store here" in result.stderr
    assert not (tmp_path / "none.sqlite").exists()


def test_label_cli_refuses_an_empty_file(tmp_path) -> None:
    path = tmp_path / "empty.sqlite"
    path.touch()
    result = subprocess.run(
        [sys.executable, "-m", "dip_core.cli", "label", "--store", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "empty (0 bytes)" in result.stderr and str(path) in result.stderr
    assert path.stat().st_size == 0
