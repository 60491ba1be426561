"""Record types of the preference store (see :mod:`dip_core.store`).

Every record is a frozen dataclass; array fields give their shape and dtype in the docstring and
are checked once, in ``__post_init__``, where data enters the store.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal, get_args

import numpy as np

SegmentSource = Literal["demo", "agent"]
PairKind = Literal["auto", "query", "added"]
Choice = Literal["left", "right", "equal", "skip"]
LabelSource = Literal["auto", "human", "teacher"]
LabelKind = Literal["label", "undo"]
Side = Literal["left", "right"]

SEGMENT_SOURCES: tuple[str, ...] = get_args(SegmentSource)
PAIR_KINDS: tuple[str, ...] = get_args(PairKind)
CHOICES: tuple[str, ...] = get_args(Choice)
LABEL_SOURCES: tuple[str, ...] = get_args(LabelSource)
SIDES: tuple[str, ...] = get_args(Side)

#: Label sources by precedence for the effective label: a human label beats a teacher label,
#: which beats the auto label (newest first within a source).
LABEL_PRECEDENCE: tuple[str, ...] = ("human", "teacher", "auto")
#: Probability that the LEFT segment is preferred, per effective choice.
TARGET_OF_CHOICE: dict[str, float] = {"left": 1.0, "right": 0.0, "equal": 0.5}


class StoreError(ValueError):
    """Bad input at the store's boundary: the message names the file, record, field and fix."""


def check_choice(value: object, allowed: tuple[str, ...], *, what: str, where: str) -> str:
    """Return ``value`` if it is one of ``allowed``, else raise a :class:`StoreError`."""
    if not isinstance(value, str) or value not in allowed:
        raise StoreError(f"{where}: {what} must be one of {list(allowed)}, got {value!r}")
    return value


def _as_array(value: object, dtype: np.dtype, kind: str, *, field: str, where: str) -> np.ndarray:
    array = np.asarray(value)
    if array.dtype.kind not in kind:
        raise StoreError(
            f"{where}: field {field!r} must hold {np.dtype(dtype).name} values, got dtype "
            f"{array.dtype}; convert it with .astype(np.{np.dtype(dtype).name})"
        )
    return np.ascontiguousarray(array, dtype=dtype)


_INTEGERS = (int, np.integer)
_F32, _I64 = np.dtype(np.float32), np.dtype(np.int64)


@dataclasses.dataclass(frozen=True)
class SegmentIn:
    """A segment to add to the store (``L`` steps of one episode)."""

    source: SegmentSource
    """``"demo"`` or ``"agent"``."""
    episode: str
    """Episode id, unique within the run (e.g. ``"demo-0007"`` or ``"env3-ep120"``)."""
    start: int
    """Index of the segment's first step within its episode."""
    embeddings: np.ndarray
    """Encoder embeddings, shape (L, D), float32 (other float dtypes are cast)."""
    actions: np.ndarray
    """Actions taken, shape (L,), int64 (other integer dtypes are cast)."""
    task_return: float | None = None
    """Sum of the env's task reward over the segment. EVALUATION ONLY: used by the simulated
    teacher and by diagnostics; the learner never reads it (``preference_data`` omits it)."""
    clip: np.ndarray | None = None
    """Frames shown to people, shape (L, H, W, 3), uint8; kept in the bounded clip store."""

    def __post_init__(self) -> None:
        # The trainer builds hundreds of these a round: the message is only made on an error.
        def where() -> str:
            return f"segment (episode {self.episode!r}, start {self.start})"

        if self.source not in SEGMENT_SOURCES:
            check_choice(self.source, SEGMENT_SOURCES, what="source", where=where())
        if not isinstance(self.episode, str) or not self.episode:
            raise StoreError(f"{where()}: field 'episode' must be a non-empty str")
        if isinstance(self.start, bool) or not isinstance(self.start, _INTEGERS):
            raise StoreError(f"{where()}: field 'start' must be an int, got {self.start!r}")
        emb = self.embeddings
        if not (isinstance(emb, np.ndarray) and emb.dtype == _F32 and emb.flags.c_contiguous):
            emb = _as_array(emb, np.float32, "f", field="embeddings", where=where())
        act = self.actions
        if not (isinstance(act, np.ndarray) and act.dtype == _I64 and act.flags.c_contiguous):
            act = _as_array(act, np.int64, "iu", field="actions", where=where())
        if emb.ndim != 2 or emb.shape[0] == 0:
            raise StoreError(f"{where()}: embeddings must have shape (L, D), got {emb.shape}")
        if act.shape != (emb.shape[0],):
            raise StoreError(
                f"{where()}: actions must have shape ({emb.shape[0]},) to match the embeddings, "
                f"got {act.shape}"
            )
        object.__setattr__(self, "start", int(self.start))
        object.__setattr__(self, "embeddings", emb)
        object.__setattr__(self, "actions", act)
        if self.task_return is not None:
            object.__setattr__(self, "task_return", float(self.task_return))
        if self.clip is not None:
            clip = np.asarray(self.clip)
            if clip.dtype != np.uint8 or clip.ndim != 4 or clip.shape[::3] != (emb.shape[0], 3):
                raise StoreError(
                    f"{where()}: clip must be uint8 of shape ({emb.shape[0]}, H, W, 3), got "
                    f"{clip.dtype} {clip.shape}"
                )
            object.__setattr__(self, "clip", np.ascontiguousarray(clip))

    @property
    def length(self) -> int:
        """Number of steps ``L``."""
        return int(self.embeddings.shape[0])


def check_segments(segs: Sequence[SegmentIn], where: str) -> list[SegmentIn]:
    segs = list(segs)
    for i, seg in enumerate(segs):
        if not isinstance(seg, SegmentIn):
            raise StoreError(f"{where}: item {i} is a {type(seg).__name__}, expected SegmentIn")
    return segs


def check_pair(
    index: int, left: int, right: int, sources: dict[int, str], auto_choice: str | None
) -> None:
    where = f"pair {index} ({left}, {right})"
    for seg_id in (left, right):
        if seg_id not in sources:
            raise StoreError(f"{where}: no segment with id {seg_id}; add it with add_segments")
    if left == right:
        raise StoreError(f"{where}: a pair needs two different segments")
    if auto_choice is not None:
        chosen, other = (left, right) if auto_choice == "left" else (right, left)
        if sources[chosen] != "demo" or sources[other] != "agent":
            raise StoreError(
                f"{where}: an auto pair prefers its demo segment, but auto_choice={auto_choice!r} "
                f"points at a {sources[chosen]!r} segment facing a {sources[other]!r} one; "
                "use kind 'query' for agent-vs-agent pairs"
            )


def demo_side_of(left_source: str, right_source: str) -> str | None:
    if left_source == right_source:
        return None
    return "left" if left_source == "demo" else "right"


@dataclasses.dataclass(frozen=True)
class Segment:
    """A stored segment."""

    id: int
    """Segment id in the store."""
    source: SegmentSource
    """``"demo"`` or ``"agent"``."""
    episode: str
    """Episode id."""
    start: int
    """Index of the first step within the episode."""
    length: int
    """Number of steps ``L``."""
    embeddings: np.ndarray
    """Shape (L, D), float32, read-only."""
    actions: np.ndarray
    """Shape (L,), int64, read-only."""
    task_return: float | None
    """EVALUATION ONLY (simulated teacher, diagnostics); never read by the learner."""
    clip: np.ndarray | None = None
    """Frames, shape (L, H, W, 3), uint8; ``None`` if not requested, not stored, or evicted."""


@dataclasses.dataclass(frozen=True)
class LabelRecord:
    """One row of a pair's append-only label history."""

    id: int
    """Label id (increases with time of commit)."""
    pair_id: int
    """The pair it labels."""
    kind: LabelKind
    """``"label"`` (a choice) or ``"undo"`` (cancels label ``undoes``)."""
    choice: Choice | None
    """``"left" | "right" | "equal" | "skip"``; ``None`` for an undo row."""
    source: LabelSource
    """``"auto" | "human" | "teacher"``."""
    labeler: str
    """Labeler id (``"auto"`` for auto labels)."""
    shown_at: float | None
    """Unix seconds when the pair was shown (``None`` for auto labels)."""
    answered_at: float
    """Unix seconds when the choice was made (for undo rows: when undone)."""
    supersedes: int | None
    """Effective label of the pair when this label was written, if this one replaced it."""
    undoes: int | None
    """For an undo row: the label it cancels."""
    undone: bool = False
    """Whether a later undo row cancels this label (derived from the history)."""


@dataclasses.dataclass(frozen=True)
class PairRecord:
    """A stored pair with its auto and effective labels."""

    id: int
    """Pair id."""
    left_id: int
    """Left segment id."""
    right_id: int
    """Right segment id."""
    kind: PairKind
    """``"auto"`` (demo vs agent), ``"query"`` (agent vs agent) or ``"added"`` (by a person)."""
    demo_side: Side | None
    """Which side holds the demo segment (``None`` if neither or both): position-bias analysis."""
    priority: float
    """Review priority (higher first), set by the trainer."""
    created_at: float
    """Unix seconds."""
    auto_choice: Side | None
    """The auto label's choice, ``None`` for pairs without one."""
    effective: LabelRecord | None
    """The effective label (see :mod:`dip_core.store`), ``None`` if none (e.g. skip only)."""


@dataclasses.dataclass(frozen=True)
class Query:
    """A pair leased to one labeler, ready to show."""

    pair_id: int
    """Pair id: pass it back to ``submit_label``."""
    kind: PairKind
    """Pair kind."""
    left: Segment
    """Left segment, with ``clip`` frames if stored."""
    right: Segment
    """Right segment, with ``clip`` frames if stored."""
    auto_choice: Side | None
    """The auto label (hide it in the UI until asked); ``None`` for query/added pairs."""
    demo_side: Side | None
    """Which side is the demo segment (``None`` if neither)."""
    priority: float
    """The pair's review priority."""
    tier: Literal["pending", "review"]
    """``"pending"``: a query/added pair nobody answered; ``"review"``: an auto pair to check."""
    labeler_id: str
    """Who holds the lease."""
    leased_at: float
    """Unix seconds when the lease was taken (or renewed)."""
    lease_expires: float
    """Unix seconds; after this another labeler may take the pair."""


@dataclasses.dataclass(frozen=True)
class StoreStats:
    """Summary numbers of a store."""

    segments: int
    """Number of segments."""
    pairs: int
    """Number of pairs."""
    pairs_by_kind: dict[str, int]
    """Pairs per kind."""
    labels_by_source: dict[str, int]
    """Label rows (excluding undo rows) per source."""
    undos: int
    """Number of undo rows."""
    effective_by_source: dict[str, int]
    """Pairs per source of their effective label."""
    unlabelled_pairs: int
    """Pairs without an effective label (no label yet, or skip only)."""
    waiting_for_people: dict[str, int]
    """Pairs per kind that a person could be shown (both clips stored) and nobody has answered
    yet (no live human or teacher answer but skips): agent-vs-agent queries to answer,
    demo-vs-agent pairs to review. An auto label does not count as an answer."""
    agreement: float | None
    """Share of pairs with both a live human and an auto label where the two agree."""
    agreement_pairs: int
    """Number of pairs that ``agreement`` is computed on."""
    clips: int
    """Number of stored clips."""
    clip_bytes: int
    """Compressed bytes in the clip store."""
    last_update: float | None
    """Unix seconds of the last write."""


@dataclasses.dataclass(frozen=True)
class PersonCounts:
    """One person's live (not undone) answers, and everyone's, for a labeller's status panel."""

    labels: int
    """Live human labels by this labeler (skips included; undone ones not)."""
    seconds_per_label: float | None
    """Mean of ``answered_at - shown_at`` over them."""
    skips: int = 0
    """How many of ``labels`` are skips."""
    team_labels: int = 0
    """Live human labels by everyone (undone ones not counted)."""
    people: int = 0
    """Labelers with at least one live label."""
