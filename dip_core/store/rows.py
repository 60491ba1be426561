"""Row models and row files (JSONL or Parquet) of a preference-store export.

Rows are validated with pydantic (strict types; unknown keys are ignored) before anything is
written, and every error names the file, the row and pair or segment id, and the field.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar

import pydantic

from dip_core.store.records import LABEL_PRECEDENCE, StoreError, demo_side_of
from dip_core.task import TaskSpec

EXPORT_FORMAT = "dip-rl-preferences"
EXPORT_FORMAT_VERSION = 1
_RANK = {source: rank for rank, source in enumerate(LABEL_PRECEDENCE)}
M = TypeVar("M", bound=pydantic.BaseModel)


class _Row(pydantic.BaseModel):
    model_config = pydantic.ConfigDict(strict=True, extra="ignore", frozen=True)


class ExportInfo(_Row):
    """``info.json`` of an export folder."""

    format: str
    format_version: int
    pairs_file: str
    segments_file: str
    exported_at: float
    source_store: str
    counts: dict[str, int]
    task: TaskSpec | None = None
    """The task the pairs come from (env, action names, metric, the question people saw);
    ``None`` for a store no run wrote a task into."""


class SegmentRef(_Row):
    """A segment reference inside a pair row (``chosen`` / ``rejected``)."""

    segment_id: int
    source: Literal["demo", "agent"]
    episode: str
    start: int
    length: int


class ExportSegment(_Row):
    """One row of ``segments/segments.FMT``."""

    segment_id: int
    source: Literal["demo", "agent"]
    episode: str
    start: int
    length: int = pydantic.Field(gt=0)
    offset: int = pydantic.Field(ge=0)
    task_return: float | None
    clip: str | None

    def ref(self) -> dict[str, Any]:
        """The reference a pair row stores for this segment."""
        return self.model_dump(include=set(SegmentRef.model_fields))


class HistoryRow(_Row):
    """One label row in a pair's ``history``."""

    label_id: int
    kind: Literal["label", "undo"]
    choice: Literal["left", "right", "equal", "skip"] | None
    source: Literal["auto", "human", "teacher"]
    labeler: str
    shown_at: float | None
    answered_at: float
    supersedes: int | None
    undoes: int | None
    undone: bool = False

    @pydantic.model_validator(mode="after")
    def _kind_fields(self) -> HistoryRow:
        if (self.kind == "label") != (self.choice is not None and self.undoes is None):
            raise ValueError(
                "a 'label' row needs a choice and no undoes; an 'undo' row the reverse"
            )
        return self


class ExportPair(_Row):
    """One row of ``pairs.FMT``: a pair with its effective label as chosen/rejected."""

    pair_id: int
    kind: Literal["auto", "query", "added"]
    demo_side: Literal["left", "right"] | None
    priority: float
    created_at: float
    chosen: SegmentRef
    rejected: SegmentRef
    label: Literal["left", "right", "equal"] | None
    label_source: Literal["auto", "human", "teacher"] | None
    labeler: str | None
    label_id: int | None
    shown_at: float | None
    answered_at: float | None
    auto_label: Literal["left", "right"] | None
    history: list[HistoryRow]


# ----------------------------------------------------------------------------- row files


def _pyarrow():
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError as exc:
        raise StoreError(
            "the parquet format needs pyarrow: pip install 'dip-rl[parquet]' (or use jsonl)"
        ) from exc
    return pyarrow


def _arrow_schema(pa, rows: Sequence[dict[str, Any]]):
    ref_types = {"source": pa.string(), "episode": pa.string()}
    ref = pa.struct([(k, ref_types.get(k, pa.int64())) for k in SegmentRef.model_fields])
    hist = pa.struct(
        [
            *[(k, pa.int64()) for k in ("label_id",)],
            *[(k, pa.string()) for k in ("kind", "choice", "source", "labeler")],
            *[(k, pa.float64()) for k in ("shown_at", "answered_at")],
            *[(k, pa.int64()) for k in ("supersedes", "undoes")],
            ("undone", pa.bool_()),
        ]
    )
    types = {
        "chosen": ref,
        "rejected": ref,
        "history": pa.list_(hist),
        "priority": pa.float64(),
        "created_at": pa.float64(),
        "shown_at": pa.float64(),
        "answered_at": pa.float64(),
        "task_return": pa.float64(),
    }
    ints = {"pair_id", "segment_id", "label_id", "start", "length", "offset"}
    names = list(rows[0]) if rows else []
    return pa.schema([(n, types.get(n, pa.int64() if n in ints else pa.string())) for n in names])


def write_rows(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Write rows to ``path`` (``.jsonl`` or ``.parquet``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".parquet":
        pa = _pyarrow()
        table = pa.Table.from_pylist(list(rows), schema=_arrow_schema(pa, rows))
        pa.parquet.write_table(table, path)
        return
    with path.open("w") as fh:
        for row in rows:
            fh.write(json.dumps(row, separators=(",", ":")) + "\n")


def read_rows(path: Path) -> list[Any]:
    """Read the raw rows of a ``.jsonl`` or ``.parquet`` file."""
    if not path.is_file():
        raise StoreError(f"{path}: missing; the export folder is incomplete, export again")
    if path.suffix == ".parquet":
        pa = _pyarrow()
        try:
            return pa.parquet.read_table(path).to_pylist()
        except pa.ArrowException as exc:
            raise StoreError(f"{path}: not a readable parquet file ({exc}); export again") from exc
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise StoreError(f"{path} row {number}: not valid JSON ({exc}); fix that line") from exc
    return rows


def validate_rows(path: Path, rows: Sequence[Any], model: type[M]) -> list[M]:
    """Validate raw rows with ``model``; the error names file, row, record id and field."""
    out = []
    for number, raw in enumerate(rows, start=1):
        try:
            out.append(model.model_validate(raw))
        except pydantic.ValidationError as exc:
            err = exc.errors()[0]
            field = ".".join(str(p) for p in err["loc"]) or "(row)"
            record = _record_name(raw)
            got = "missing" if err["type"] == "missing" else f"got {err.get('input')!r}"
            raise StoreError(
                f"{path} row {number}{record}: field {field!r}: {err['msg']} ({got}). Fix the "
                "field in that row, or export the store again"
            ) from exc
    return out


def _record_name(raw: Any) -> str:
    if isinstance(raw, dict):
        for key in ("pair_id", "segment_id"):
            if key in raw:
                return f" ({key} {raw[key]!r})"
    return ""


# ----------------------------------------------------------------------------- consistency


def effective_from_history(history: Sequence[HistoryRow]) -> HistoryRow | None:
    """The effective label of a history: newest live non-skip, human > teacher > auto."""
    undone = {h.undoes for h in history if h.kind == "undo"}
    live = [
        h for h in history if h.kind == "label" and h.label_id not in undone and h.choice != "skip"
    ]
    return min(live, key=lambda h: (_RANK[h.source], -h.label_id), default=None)


def check_pair_row(
    path: Path, number: int, row: ExportPair, segs: dict[int, ExportSegment]
) -> tuple[int, int]:
    """Check a pair row against the segments and its own history; return (left, right) ids."""
    where = f"{path} row {number + 1} (pair_id {row.pair_id})"
    for field, ref in (("chosen", row.chosen), ("rejected", row.rejected)):
        seg = segs.get(ref.segment_id)
        if seg is None or seg.ref() != ref.model_dump():
            raise StoreError(
                f"{where}: field {field!r}: segment {ref.segment_id} is missing from the segment "
                "table or differs from it; export the store again"
            )
    ids = [h.label_id for h in row.history]
    for h in row.history:
        for field, target in (("supersedes", h.supersedes), ("undoes", h.undoes)):
            if target is not None and (target not in ids or target >= h.label_id):
                raise StoreError(
                    f"{where}: field 'history.{field}' of label {h.label_id} names label "
                    f"{target}, which is not an earlier label of this pair; export again"
                )
    effective = effective_from_history(row.history)
    expected = (None, None) if effective is None else (effective.choice, effective.label_id)
    if (row.label, row.label_id) != expected:
        raise StoreError(
            f"{where}: field 'label' is {row.label!r} (label_id {row.label_id}) but the history "
            f"gives {expected[0]!r} (label_id {expected[1]}); fix the row or export again"
        )
    left, right = (row.rejected, row.chosen) if row.label == "right" else (row.chosen, row.rejected)
    _check_sides(where, row, segs[left.segment_id].source, segs[right.segment_id].source)
    return left.segment_id, right.segment_id


def _check_sides(where: str, row: ExportPair, left_source: str, right_source: str) -> None:
    """The row's demo side and auto label must agree with its segments' sources."""
    fix = "chosen/rejected may be swapped; fix the row or export again"
    if row.chosen.segment_id == row.rejected.segment_id:
        raise StoreError(f"{where}: fields 'chosen' and 'rejected' name the same segment; {fix}")
    sides = demo_side_of(left_source, right_source)
    if row.demo_side != sides:
        raise StoreError(
            f"{where}: field 'demo_side' is {row.demo_side!r} but the pair's left segment is "
            f"{left_source!r} and its right {right_source!r} (demo side {sides!r}); {fix}"
        )
    auto = [h for h in row.history if h.source == "auto" and h.kind == "label"]
    if row.kind == "auto":
        if row.auto_label is None or row.auto_label != row.demo_side:
            raise StoreError(
                f"{where}: field 'auto_label' is {row.auto_label!r}, but an auto pair's auto label "
                f"prefers its demo side {row.demo_side!r}; {fix}"
            )
        if [h.choice for h in auto] != [row.auto_label]:
            raise StoreError(
                f"{where}: field 'history': an auto pair needs exactly one auto label choosing "
                f"{row.auto_label!r}, got {[h.choice for h in auto]}; fix the row or export again"
            )
    elif row.auto_label is not None or auto:
        raise StoreError(
            f"{where}: field 'auto_label': a {row.kind!r} pair has no auto label; fix the row or "
            "export again"
        )
