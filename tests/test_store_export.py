"""Tests of store export/import: round trip (jsonl, parquet), layout, bad exports, the CLI.

Tests that take ``store_path`` or ``new_store`` run on SQLite and on PostgreSQL (conftest)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dip_core.cli import store as store_cli
from dip_core.store import PreferenceStore, SegmentIn, StoreError
from dip_core.store.export import export_store, import_export


def _seg(rng: np.random.Generator, source: str, clip: bool = False) -> SegmentIn:
    frames = rng.integers(0, 256, (5, 6, 7, 3), dtype=np.uint8) if clip else None
    return SegmentIn(
        source,
        f"{source}-{rng.integers(1000)}",
        int(rng.integers(50)),
        rng.standard_normal((5, 3)),
        rng.integers(0, 6, 5),
        1.5,
        frames,
    )


def _label(store: PreferenceStore, pair_id: int, choice: str, who: str = "alice") -> int:
    source = "teacher" if who == "oracle" else "human"
    return store.submit_label(
        pair_id,
        choice,
        source=source,
        labeler_id=who,
        shown_at=time.time() - 1,
        require_lease=False,
    )


def fill_store(path: Path | str) -> None:
    """A store with every kind of pair and label: overrides, equal, skip-only, undo, teacher."""
    rng = np.random.default_rng(3)
    with PreferenceStore.open(path) as st:
        auto = st.add_auto_pairs(
            [_seg(rng, "demo", True) for _ in range(4)],
            [_seg(rng, "agent", i < 2) for i in range(4)],
        )
        a, b, c, d, e, f = st.add_segments([_seg(rng, "agent") for _ in range(6)])
        q_equal, q_skip = st.add_pairs([(a, b), (c, d)], "query")
        (added,) = st.add_pairs([(e, f)], "added")
        st.set_priorities(auto, [0.5, 0.25, 0.0, 1.0])
        _label(st, auto[0], "right")  # override of the auto label (demo left)
        _label(st, auto[1], "right")  # agrees (demo right)
        _label(st, auto[2], "equal")
        st.undo_last("alice")  # auto[2] falls back to its auto label
        _label(st, q_equal, "equal", "bob")
        _label(st, q_skip, "skip", "bob")
        _label(st, added, "left", "oracle")
        assert st.next_query("carol") is not None  # a lease: not part of an export


@pytest.fixture
def store_path(new_store) -> Path | str:
    """:func:`fill_store` on this test's backend."""
    path = new_store()
    fill_store(path)
    return path


def _snapshot(path: Path | str) -> dict:
    with PreferenceStore.open(path) as st:
        segs = {i: st.segment(i, with_clip=True) for i in st.segment_ids()}
        return {
            "pairs": st.pairs(),
            "histories": st.histories(),
            "segments": segs,
            "data": st.preference_data(human_weight=2.0),
            "stats": st.stats(),
        }


def _assert_same_store(a: dict, b: dict) -> None:
    assert a["pairs"] == b["pairs"]
    assert a["histories"] == b["histories"]
    assert a["segments"].keys() == b["segments"].keys()
    for i, sa in a["segments"].items():
        sb = b["segments"][i]
        assert (sa.source, sa.episode, sa.start, sa.length, sa.task_return) == (
            sb.source,
            sb.episode,
            sb.start,
            sb.length,
            sb.task_return,
        )
        np.testing.assert_array_equal(sa.embeddings, sb.embeddings)
        np.testing.assert_array_equal(sa.actions, sb.actions)
        assert (sa.clip is None) == (sb.clip is None)
        if sa.clip is not None:
            np.testing.assert_array_equal(sa.clip, sb.clip)
    for field in ("left_emb", "right_act", "target", "weight", "pair_ids", "label_source"):
        np.testing.assert_array_equal(getattr(a["data"], field), getattr(b["data"], field))
    sa, sb = a["stats"], b["stats"]
    assert (sa.labels_by_source, sa.effective_by_source, sa.agreement, sa.clips) == (
        sb.labels_by_source,
        sb.effective_by_source,
        sb.agreement,
        sb.clips,
    )


def _read_pairs(out: Path, fmt: str) -> list[dict]:
    if fmt == "parquet":
        import pyarrow.parquet as pq

        return pq.read_table(out / "pairs.parquet").to_pylist()
    return [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("fmt", ["jsonl", "parquet"])
def test_export_import_round_trip(store_path, new_store, tmp_path, fmt):
    out = tmp_path / f"export_{fmt}"
    summary = export_store(store_path, out, fmt=fmt)
    assert (summary.pairs, summary.segments, summary.clips) == (7, 14, 6)
    assert summary.labels_by_source == {"auto": 4, "human": 5, "teacher": 1}
    assert (summary.agreement, summary.agreement_pairs) == (0.5, 2)
    rows = {r["pair_id"]: r for r in _read_pairs(out, fmt)}
    assert [r["label"] for r in rows.values()] == [
        "right",
        "right",
        "left",
        "right",
        "equal",
        None,
        "left",
    ]
    assert [r["label_source"] for r in rows.values()] == [
        "human",
        "human",
        "auto",
        "auto",
        "human",
        None,
        "teacher",
    ]
    with PreferenceStore.open(store_path) as st:
        for r in rows.values():
            pair = st.pair(r["pair_id"])
            chosen = pair.right_id if r["label"] == "right" else pair.left_id
            assert r["chosen"]["segment_id"] == chosen
            assert r["rejected"]["segment_id"] == pair.left_id + pair.right_id - chosen
            assert len(r["history"]) == len(st.history(pair.id))
    assert rows[3]["history"][1]["undone"] and rows[3]["history"][2]["kind"] == "undo"
    assert rows[1]["labeler"] == "alice" and rows[1]["shown_at"] < rows[1]["answered_at"]
    for npy in out.rglob("*.npy"):
        np.load(npy, allow_pickle=False)
    assert np.load(out / "segments/embeddings.npy").shape == (14 * 5, 3)
    card = (out / "README.md").read_text()
    assert "pairs: 7" in card and "chosen" in card and "allow_pickle=False" in card
    assert json.loads((out / "info.json").read_text())["pairs_file"] == f"pairs.{fmt}"
    new = new_store("imported")
    back = import_export(out, new)
    assert (back.pairs, back.segments, back.clips) == (7, 14, 6)
    _assert_same_store(_snapshot(store_path), _snapshot(new))
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_export_refuses_non_empty_folder_and_unknown_format(store_path, tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x.txt").write_text("keep me")
    with pytest.raises(StoreError, match="not empty"):
        export_store(store_path, tmp_path / "full")
    with pytest.raises(StoreError, match="fmt must be 'jsonl' or 'parquet'"):
        export_store(store_path, tmp_path / "new", fmt="csv")
    assert (tmp_path / "full" / "x.txt").read_text() == "keep me"


def test_parquet_without_pyarrow_says_how_to_install(store_path, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    with pytest.raises(StoreError, match=r"needs pyarrow: pip install 'dip-rl\[parquet\]'"):
        export_store(store_path, tmp_path / "out", fmt="parquet")


def _edit_row(out: Path, number: int, edit) -> None:
    path = out / "pairs.jsonl"
    lines = path.read_text().splitlines()
    row = json.loads(lines[number - 1])
    edit(row)
    lines[number - 1] = json.dumps(row)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda r: r.pop("kind"), r"pairs.jsonl row 2 \(pair_id 2\): field 'kind': Field required"),
        (lambda r: r["chosen"].update(start="7"), r"row 2 \(pair_id 2\): field 'chosen.start'"),
        (lambda r: r.update(label="maybe"), r"row 2 \(pair_id 2\): field 'label'.*'maybe'"),
        (lambda r: r["history"][0].update(choice="up"), r"field 'history.0.choice'"),
        (lambda r: r.update(label="left"), r"field 'label' is 'left' .* history gives 'right'"),
        (lambda r: r["chosen"].update(segment_id=999), r"field 'chosen': segment 999 is missing"),
        (lambda r: r["history"][1].update(supersedes=77), r"'history.supersedes' of label \d+"),
        (lambda r: r.update(pair_id=1), r"pairs.jsonl: field 'pair_id' repeats a value"),
        (  # chosen and rejected swapped: the demo side would point at the agent segment
            lambda r: r.update(chosen=r["rejected"], rejected=r["chosen"]),
            r"row 2 \(pair_id 2\): field 'demo_side' is 'right' but the pair's left segment is "
            r"'demo' .*swapped",
        ),
        (lambda r: r.update(demo_side=None), r"field 'demo_side' is None"),
        (lambda r: r.update(auto_label="left"), r"field 'auto_label' is 'left', but an auto pair"),
        (lambda r: r["history"][0].update(choice="left"), r"field 'history': an auto pair needs"),
        (lambda r: r.update(kind="query"), r"field 'auto_label': a 'query' pair has no auto"),
    ],
)
def test_import_rejects_bad_rows_and_writes_nothing(
    store_path, new_store, tmp_path, raw, edit, match
):
    out = tmp_path / "export"
    export_store(store_path, out)
    _edit_row(out, 2, edit)
    new = new_store("new")
    with pytest.raises(StoreError, match=match) as info:
        import_export(out, new)
    assert "pairs.jsonl" in str(info.value) and (
        "export" in str(info.value) or "Fix" in str(info.value)
    )
    if isinstance(new, Path):
        assert sorted(p.name for p in tmp_path.iterdir()) == ["export", "run.db"]
    else:  # the new database is left as empty as it was
        tables = "SELECT table_name FROM information_schema.tables WHERE table_schema = 'public'"
        assert raw(new, tables) == []


def test_import_rejects_bad_arrays_and_existing_store(tmp_path):
    store_path = tmp_path / "run.db"
    fill_store(store_path)
    out = tmp_path / "export"
    export_store(store_path, out)
    before = store_path.read_bytes()
    with pytest.raises(StoreError, match="already exists; import only creates new stores"):
        import_export(out, store_path)
    assert store_path.read_bytes() == before
    np.save(out / "segments/actions.npy", np.zeros(3, np.float32))
    with pytest.raises(StoreError, match=r"actions.npy: expected a 1-d int64 array"):
        import_export(out, tmp_path / "new.db")
    (out / "segments/embeddings.npy").write_bytes(b"not an array")
    with pytest.raises(StoreError, match=r"embeddings.npy: not a readable .npy"):
        import_export(out, tmp_path / "new.db")
    with pytest.raises(StoreError, match=r"new.db: folder .*nope does not exist") as info:
        import_export(out, tmp_path / "nope" / "new.db")
    assert "importing" not in str(info.value)  # names the user's path, not a temporary file
    (out / "info.json").write_text('{"format": "dip-rl-preferences"}')
    with pytest.raises(StoreError, match=r"info.json: field 'format_version'"):
        import_export(out, tmp_path / "new.db")
    assert not (tmp_path / "new.db").exists()


def test_cli_export_and_import_print_the_summary(store_path, new_store, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    store_cli.register(parser.add_subparsers(dest="command", required=True))
    out, new = tmp_path / "export", new_store("new")
    for argv in (
        ["export", str(store_path), "--format", "parquet", str(out)],
        ["import", str(out), str(new)],
    ):
        args = parser.parse_args(argv)
        assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert printed.count("7 pairs, 14 segments, 6 clips") == 2
    assert "human-vs-auto agreement: 50.0% over 2 pairs" in printed


def test_a_file_where_a_folder_should_be_is_one_line(store_path, tmp_path, capsys):
    from dip_core.cli import main

    notes = tmp_path / "notes.txt"
    notes.write_text("keep me")
    for argv, said in (
        (["export", str(store_path), str(notes / "sub")], "cannot be made there"),
        (["export", str(store_path), str(notes / "a" / "b")], "cannot be made there"),
        (["export", str(store_path), str(notes)], "exists and is not empty"),
        (["import", str(tmp_path), str(notes / "new.db")], "cannot be made there"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and said in err, err
        if "made there" in said:
            assert f"{notes} is a file, not a folder" in err, err
    assert notes.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "run.db") == ["notes.txt"]
