"""Export a preference store to a dataset folder, and import such a folder into a new store.

Layout of an export folder (``FMT`` is ``jsonl`` or ``parquet``; nothing is pickled, every
``.npy`` loads with ``np.load(path, allow_pickle=False)``)::

    README.md                  dataset card: layout, counts, label semantics
    info.json                  {"format": "dip-rl-preferences", "format_version", "pairs_file", ...}
    pairs.FMT                  one row per pair (fields below)
    segments/segments.FMT      one row per segment: segment_id, source, episode, start, length,
                               offset (first row in the arrays), task_return, clip (file or null)
    segments/embeddings.npy    (sum of L, D) float32: segment s is rows offset:offset+length
    segments/actions.npy       (sum of L,) int64, same rows
    clips/segment_XXXXXXXX.npy (L, H, W, 3) uint8 frames, for segments whose clip was stored

A pair row holds its effective label in TRL's chosen/rejected form: ``chosen`` and ``rejected``
are segment references (segment_id, source, episode, start, length); ``label`` is ``left``,
``right``, ``equal`` or null (no effective label: unanswered or skip only). ``chosen`` is the
right segment when ``label`` is ``right`` and the left one otherwise (``equal`` and null keep
left/right order). Then ``label_source``, ``labeler``, ``label_id``, ``shown_at``, ``answered_at``
(of the effective label), ``auto_label``, ``pair_id``, ``kind``, ``demo_side``, ``priority``,
``created_at`` and ``history``: every label row of the pair, oldest first (label_id, kind,
choice, source, labeler, shown_at, answered_at, supersedes, undoes, undone).

Import validates every row (pydantic) and array before it creates the new store, and writes the
store under a temporary name that is renamed into place only once complete. The store on either
side may be a SQLite file or a ``postgresql://`` URL, so export then import moves a store between
backends; import into PostgreSQL needs an empty database (no tables), and drops what it made if
it fails.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import pydantic

from dip_core.store import DEFAULT_CLIP_CAP_BYTES, PreferenceStore
from dip_core.store import pg as store_pg
from dip_core.store import urls as store_urls
from dip_core.store.records import (
    LabelRecord,
    PairRecord,
    Segment,
    SegmentIn,
    StoreError,
    StoreStats,
)
from dip_core.store.rows import (
    EXPORT_FORMAT,
    EXPORT_FORMAT_VERSION,
    ExportInfo,
    ExportPair,
    ExportSegment,
    check_pair_row,
    read_rows,
    validate_rows,
    write_rows,
)

ExportFormat = Literal["jsonl", "parquet"]
INFO_FILE = "info.json"
CARD_FILE = "README.md"
PAIRS_FILE = "pairs.{fmt}"
SEGMENTS_FILE = "segments/segments.{fmt}"
EMBEDDINGS_FILE = "segments/embeddings.npy"
ACTIONS_FILE = "segments/actions.npy"
CLIP_FILE = "clips/segment_{segment_id:08d}.npy"


@dataclasses.dataclass(frozen=True)
class ExportSummary:
    """Summary numbers of an export or import."""

    path: Path | str
    """The export folder (export) or the new store (import: a file, or a URL)."""
    segments: int
    """Number of segments."""
    pairs: int
    """Number of pairs."""
    clips: int
    """Number of clips."""
    labels_by_source: dict[str, int]
    """Label rows (excluding undo rows) per source."""
    effective_by_source: dict[str, int]
    """Pairs per source of their effective label."""
    agreement: float | None
    """Share of pairs with a human and an auto label where they agree."""
    agreement_pairs: int
    """Pairs that ``agreement`` is computed on."""

    @classmethod
    def of(cls, path: Path | str, stats: StoreStats) -> ExportSummary:
        return cls(
            path=path,
            segments=stats.segments,
            pairs=stats.pairs,
            clips=stats.clips,
            labels_by_source=stats.labels_by_source,
            effective_by_source=stats.effective_by_source,
            agreement=stats.agreement,
            agreement_pairs=stats.agreement_pairs,
        )

    def lines(self) -> list[str]:
        """Human-readable summary lines (what the CLI prints)."""
        agreement = "n/a" if self.agreement is None else f"{self.agreement:.1%}"
        return [
            f"{self.path}: {self.pairs} pairs, {self.segments} segments, {self.clips} clips",
            f"labels by source: {json.dumps(self.labels_by_source, sort_keys=True)}",
            f"effective labels by source: {json.dumps(self.effective_by_source, sort_keys=True)}",
            f"human-vs-auto agreement: {agreement} over {self.agreement_pairs} pairs",
        ]


# ----------------------------------------------------------------------------- export


def export_store(
    store_path: str | Path, out_dir: str | Path, fmt: ExportFormat = "jsonl"
) -> ExportSummary:
    """Write the store at ``store_path`` to a new (or empty) folder ``out_dir``."""
    if fmt not in ("jsonl", "parquet"):
        raise StoreError(f"export: fmt must be 'jsonl' or 'parquet', got {fmt!r}")
    out = Path(out_dir)
    _check_folder_path(out, "export folder")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise StoreError(f"{out}: export folder exists and is not empty; choose a new folder")
    if isinstance(store_path, str):
        store_path = store_urls.parse_location(store_path)
    if isinstance(store_path, Path) and not store_path.exists():
        raise StoreError(f"{store_path}: no such store file")
    source = (
        store_urls.display(store_path) if isinstance(store_path, str) else str(store_path.resolve())
    )
    with PreferenceStore.open(store_path, create=False) as store, store.snapshot():
        pairs = store.pairs()
        histories = store.histories()
        segments = [store.segment(i, with_clip=True) for i in store.segment_ids()]
        stats = store.stats()
        task = store.task()
    seg_rows = _segment_rows(segments)
    pair_rows = [_pair_row(p, histories.get(p.id, []), seg_rows) for p in pairs]
    _write_arrays(out, segments, seg_rows)
    write_rows(out / SEGMENTS_FILE.format(fmt=fmt), [r.model_dump() for r in seg_rows.values()])
    write_rows(out / PAIRS_FILE.format(fmt=fmt), [r.model_dump() for r in pair_rows])
    info = ExportInfo(
        format=EXPORT_FORMAT,
        format_version=EXPORT_FORMAT_VERSION,
        pairs_file=PAIRS_FILE.format(fmt=fmt),
        segments_file=SEGMENTS_FILE.format(fmt=fmt),
        exported_at=time.time(),
        source_store=source,
        counts={"pairs": stats.pairs, "segments": stats.segments, "clips": stats.clips},
        task=task,
    )
    (out / INFO_FILE).write_text(info.model_dump_json(indent=2) + "\n")
    summary = ExportSummary.of(out, stats)
    (out / CARD_FILE).write_text(_dataset_card(summary, fmt, pair_rows))
    return summary


def _check_folder_path(path: Path, what: str) -> None:
    """Refuse ``path`` when a file stands where one of its folders would be (``notes.txt/out``):
    the folders could not be made."""
    for above in path.parents:
        if above.exists():
            if not above.is_dir():
                raise StoreError(
                    f"{path}: {above} is a file, not a folder, so the {what} cannot be made"
                    " there; choose a path whose parent folders are folders"
                )
            return


def _segment_rows(segments: Sequence[Segment]) -> dict[int, ExportSegment]:
    rows: dict[int, ExportSegment] = {}
    offset = 0
    for seg in segments:
        clip = CLIP_FILE.format(segment_id=seg.id) if seg.clip is not None else None
        rows[seg.id] = ExportSegment(
            segment_id=seg.id,
            source=seg.source,
            episode=seg.episode,
            start=seg.start,
            length=seg.length,
            offset=offset,
            task_return=seg.task_return,
            clip=clip,
        )
        offset += seg.length
    return rows


def _write_arrays(out: Path, segments: Sequence[Segment], rows: dict[int, ExportSegment]) -> None:
    dims = {seg.embeddings.shape[1] for seg in segments}
    if len(dims) > 1:
        raise StoreError(f"export: segments have embedding sizes {sorted(dims)}; expected one")
    dim = dims.pop() if dims else 0
    (out / EMBEDDINGS_FILE).parent.mkdir(parents=True, exist_ok=True)
    emb = np.concatenate([s.embeddings for s in segments]) if segments else np.zeros((0, dim))
    act = np.concatenate([s.actions for s in segments]) if segments else np.zeros(0)
    np.save(out / EMBEDDINGS_FILE, emb.astype("<f4"), allow_pickle=False)
    np.save(out / ACTIONS_FILE, act.astype("<i8"), allow_pickle=False)
    for seg in segments:
        if seg.clip is not None:
            path = out / rows[seg.id].clip
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, seg.clip, allow_pickle=False)


def _pair_row(
    pair: PairRecord, history: Sequence[LabelRecord], segs: dict[int, ExportSegment]
) -> ExportPair:
    eff = pair.effective
    label = eff.choice if eff is not None else None
    chosen, rejected = (
        (pair.right_id, pair.left_id) if label == "right" else (pair.left_id, pair.right_id)
    )
    return ExportPair.model_validate(
        {
            "pair_id": pair.id,
            "kind": pair.kind,
            "demo_side": pair.demo_side,
            "priority": pair.priority,
            "created_at": pair.created_at,
            "chosen": segs[chosen].ref(),
            "rejected": segs[rejected].ref(),
            "label": label,
            "label_source": eff.source if eff else None,
            "labeler": eff.labeler if eff else None,
            "label_id": eff.id if eff else None,
            "shown_at": eff.shown_at if eff else None,
            "answered_at": eff.answered_at if eff else None,
            "auto_label": pair.auto_choice,
            "history": [_history_row(r) for r in history],
        }
    )


def _history_row(r: LabelRecord) -> dict:
    row = dataclasses.asdict(r)
    row["label_id"] = row.pop("id")
    row.pop("pair_id")
    return row


def _dataset_card(summary: ExportSummary, fmt: str, rows: Sequence[ExportPair]) -> str:
    labels = {}
    for r in rows:
        labels[str(r.label)] = labels.get(str(r.label), 0) + 1
    return f"""# dip-rl preference dataset

Exported {time.strftime("%Y-%m-%d %H:%M:%S")} by `dip-rl export` (format version
{EXPORT_FORMAT_VERSION}). Load it back into a store with `dip-rl import {summary.path} NEW.db`.

## Counts
- pairs: {summary.pairs} (effective label: {json.dumps(labels, sort_keys=True)})
- segments: {summary.segments}; clips: {summary.clips}
- label rows by source: {json.dumps(summary.labels_by_source, sort_keys=True)}
- effective labels by source: {json.dumps(summary.effective_by_source, sort_keys=True)}
- human-vs-auto agreement: {"n/a" if summary.agreement is None else f"{summary.agreement:.1%}"}
  over {summary.agreement_pairs} pairs

## Layout (nothing pickled; `np.load(path, allow_pickle=False)` reads every array)
- `pairs.{fmt}`: one row per pair, TRL-style `chosen` / `rejected` segment references
  (`segment_id`, `source`, `episode`, `start`, `length`), `label` (`left`, `right`, `equal`, or
  null when the pair has no effective label: unanswered or skipped only), `label_source`,
  `labeler`, `label_id`, `shown_at`, `answered_at` (unix seconds), `auto_label`, `pair_id`, `kind`
  (`auto` demo-vs-agent, `query` agent-vs-agent, `added` by a person), `demo_side`, `priority`,
  `created_at`, and `history` (every label row, oldest first; undo rows have kind `undo`).
- `chosen` is the right segment when `label` is `right`, else the left one: `equal` and null rows
  keep left/right order, so left/right can always be rebuilt.
- Effective label = newest live (not undone) non-skip label, by precedence human > teacher > auto.
- `segments/segments.{fmt}`: one row per segment with `offset` into the arrays below,
  `task_return` (EVALUATION ONLY: the learner never reads it) and `clip` (file or null).
- `segments/embeddings.npy` (sum of L, D) float32 and `segments/actions.npy` (sum of L,) int64:
  segment rows `offset : offset + length`.
- `clips/segment_XXXXXXXX.npy`: (L, H, W, 3) uint8 frames of the segments whose clip was kept.
- `info.json`: format name and version, file names, counts.
"""


# ----------------------------------------------------------------------------- import


def import_export(
    export_dir: str | Path,
    new_store_path: str | Path,
    *,
    clip_cap_bytes: int | None = None,
) -> ExportSummary:
    """Read an export folder into a new store file (same ids, segments, labels and history).

    Everything is validated before the store is created; on any error nothing is written.
    ``clip_cap_bytes`` defaults to the store's default cap, raised to fit every exported clip.
    """
    src = Path(export_dir)
    dest = store_urls.parse_location(new_store_path) if isinstance(new_store_path, str) else None
    if isinstance(dest, str):
        tables = store_pg.tables_in_database(dest)
        if tables:
            more = f" and {len(tables) - 5} more" if len(tables) > 5 else ""
            raise StoreError(
                f"{store_urls.display(dest)}: the database already holds tables"
                f" ({', '.join(tables[:5])}{more}); import only creates new stores: create an"
                " empty database (createdb NAME) and import into it"
            )
        store_pg.check_database(dest)  # may this user make a store here? (before any reading)
    else:
        dest = Path(new_store_path)
    if isinstance(dest, Path) and dest.exists():
        raise StoreError(f"{dest}: already exists; import only creates new stores, pick a new path")
    if isinstance(dest, Path):
        _check_folder_path(dest, "new store")
    if isinstance(dest, Path) and not dest.parent.is_dir():
        raise StoreError(f"{dest}: folder {dest.parent} does not exist; create it first")
    if not (src / INFO_FILE).is_file():
        raise StoreError(f"{src / INFO_FILE}: missing; {src} is not a dip-rl export folder")
    info = _read_info(src / INFO_FILE)
    seg_file = src / info.segments_file
    seg_rows = validate_rows(seg_file, read_rows(seg_file), ExportSegment)
    segments = _load_segments(src, seg_file, seg_rows)
    pair_file = src / info.pairs_file
    pair_rows = validate_rows(pair_file, read_rows(pair_file), ExportPair)
    pairs, labels = _records_from_rows(pair_file, pair_rows, {r.segment_id: r for r in seg_rows})
    if clip_cap_bytes is None:  # raw bytes bound the compressed size: nothing is evicted
        raw = sum(s.clip.nbytes for _, s in segments if s.clip is not None)
        clip_cap_bytes = max(DEFAULT_CLIP_CAP_BYTES, raw)
    if isinstance(dest, str):
        return _import_into_database(dest, segments, pairs, labels, info, clip_cap_bytes)
    tmp = dest.with_name(f".{dest.name}.importing-{os.getpid()}")
    try:
        with PreferenceStore.open(tmp, clip_cap_bytes=clip_cap_bytes) as store:
            store.restore(segments, pairs, labels)
            if info.task is not None:
                store.set_task(info.task)
            summary = ExportSummary.of(dest, store.stats())
        os.replace(tmp, dest)
    finally:
        for leftover in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm")):
            leftover.unlink(missing_ok=True)
    return summary


def _import_into_database(
    url: str,
    segments: list[tuple[int, SegmentIn]],
    pairs: list[PairRecord],
    labels: list[LabelRecord],
    info: ExportInfo,
    clip_cap_bytes: int,
) -> ExportSummary:
    """Restore validated records into the empty database ``url``; on failure drop the tables
    this made, leaving the database empty as found."""
    try:
        with PreferenceStore.open(url, clip_cap_bytes=clip_cap_bytes) as store:
            store.restore(segments, pairs, labels)
            if info.task is not None:
                store.set_task(info.task)
            return ExportSummary.of(store_urls.display(url), store.stats())
    except BaseException:
        store_pg.drop_store(url)
        raise


def _read_info(path: Path) -> ExportInfo:
    try:
        info = ExportInfo.model_validate_json(path.read_text())
    except pydantic.ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or "(file)"
        raise StoreError(
            f"{path}: field {field!r}: {err['msg']}; fix info.json or export the store again"
        ) from exc
    if info.format != EXPORT_FORMAT or info.format_version > EXPORT_FORMAT_VERSION:
        raise StoreError(
            f"{path}: field 'format_version': {info.format} v{info.format_version} is not "
            f"readable by this dip-rl (reads {EXPORT_FORMAT} up to v{EXPORT_FORMAT_VERSION}); "
            "upgrade dip-rl"
        )
    return info


def _load_array(path: Path, dtype: str, ndim: int) -> np.ndarray:
    if not path.is_file():
        raise StoreError(f"{path}: missing; export the store again")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise StoreError(f"{path}: not a readable .npy array ({exc}); export again") from exc
    if array.dtype != np.dtype(dtype) or array.ndim != ndim:
        raise StoreError(
            f"{path}: expected a {ndim}-d {np.dtype(dtype).name} array, got {array.ndim}-d "
            f"{array.dtype}; export the store again"
        )
    return array


def _load_segments(
    src: Path, where: Path, rows: Sequence[ExportSegment]
) -> list[tuple[int, SegmentIn]]:
    emb = _load_array(src / EMBEDDINGS_FILE, "<f4", 2)
    act = _load_array(src / ACTIONS_FILE, "<i8", 1)
    if emb.shape[0] != act.shape[0]:
        raise StoreError(
            f"{src / ACTIONS_FILE}: {act.shape[0]} rows but embeddings.npy has {emb.shape[0]}"
        )
    if len({r.segment_id for r in rows}) != len(rows):
        raise StoreError(f"{where}: field 'segment_id' repeats a value; ids must be unique")
    out: list[tuple[int, SegmentIn]] = []
    for i, r in enumerate(rows):
        if r.offset + r.length > emb.shape[0]:
            raise StoreError(
                f"{where} row {i} (segment_id {r.segment_id}): field 'offset': rows "
                f"{r.offset}:{r.offset + r.length} exceed the {emb.shape[0]} array rows"
            )
        clip = _load_array(src / r.clip, "|u1", 4) if r.clip is not None else None
        block = slice(r.offset, r.offset + r.length)
        try:
            seg = SegmentIn(
                r.source, r.episode, r.start, emb[block], act[block], r.task_return, clip
            )
        except StoreError as exc:
            raise StoreError(f"{where} row {i} (segment_id {r.segment_id}): {exc}") from exc
        out.append((r.segment_id, seg))
    return out


def _records_from_rows(
    path: Path, rows: Sequence[ExportPair], segs: dict[int, ExportSegment]
) -> tuple[list[PairRecord], list[LabelRecord]]:
    pairs: list[PairRecord] = []
    labels: list[LabelRecord] = []
    for i, row in enumerate(rows):
        left, right = check_pair_row(path, i, row, segs)
        pairs.append(
            PairRecord(
                *(row.pair_id, left, right, row.kind, row.demo_side, row.priority),
                *(row.created_at, row.auto_label, None),
            )
        )
        labels.extend(
            LabelRecord(
                *(h.label_id, row.pair_id, h.kind, h.choice, h.source, h.labeler, h.shown_at),
                *(h.answered_at, h.supersedes, h.undoes),
            )
            for h in row.history
        )
    for field, ids in (
        ("pair_id", [p.id for p in pairs]),
        ("history.label_id", [r.id for r in labels]),
    ):
        if len(set(ids)) != len(ids):
            raise StoreError(f"{path}: field {field!r} repeats a value; ids must be unique")
    return pairs, labels
