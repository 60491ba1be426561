"""Reward diagnostics for each reward round, computed on held-out data only.

What they show (metric keys in :meth:`RewardDiagnostics.to_metrics`):

``reward/acc_auto_holdout``, ``reward/acc_human_holdout``
    Bradley-Terry accuracy of the learned segment returns on held-out pairs whose effective label
    is an auto label, and on those labelled by a person (``human`` or ``teacher``: both stand for
    a person). ``equal`` targets are left out; a predicted tie (equal returns) counts as half right.
``reward/spearman``
    Spearman rank correlation between learned and true task return over held-out agent segments.
    Ranks are average ranks: on TreeChop ~90% of segments hold no log, so most true returns tie,
    and ordinal ranks would make the score depend on the order segments happen to be listed in.
    With that many ties the correlation stays small even for a good model (docs/design.md: 0.2-0.4),
    so read it with ``reward/auc_has_log``.
``reward/auc_has_log``
    ROC AUC of the learned return for "the segment has a log" (true return > 0): the chance a
    random segment with a log outscores a random one without (ties count half).
``reward/agent_preferred``
    Share of held-out demo-vs-agent pairs where the model prefers the agent side. It rises when the
    agent catches up with the demos and the "demo is better" auto labels go stale. Its most useful
    input is the round's fresh auto pairs, scored before the refit (pass them with all rows held out).

Held out
    Pass the rows the reward model never trained on. :func:`holdout_by_origin` holds out whole
    demo episodes and whole ranges of ``REPLAY_BLOCK`` replay steps: every pair with a segment
    from a held-out episode or range is held out, so no training pair holds a held-out demo step
    (25 demos give only ~250 distinct 10-step windows: a split by pair id would score windows the
    model trained on). The split stays the same across rounds. :func:`holdout_mask` is the
    plain split by pair id (used for the fit's early stopping).

Metrics that have no data this round (e.g. no human labels yet) are left out of ``to_metrics``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Callable, Sequence

import numpy as np

from dip_core.reward.pairs import PreferenceData
from dip_core.run.metric_keys import diagnostic_key
from dip_core.store import PairRecord, PreferenceStore

SegmentReturns = Callable[[np.ndarray, np.ndarray], object]
"""Learned return per segment: ``(emb (n, L, D) float32, act (n, L) int64) -> (n,)`` array or CPU
tensor, e.g. ``RewardModel.segment_returns``."""

PERSON_SOURCES = ("human", "teacher")


@dataclasses.dataclass(frozen=True)
class HeldOutSegments:
    """Agent segments with their true task return (EVALUATION ONLY)."""

    embeddings: np.ndarray
    """Shape (M, L, D), float32."""
    actions: np.ndarray
    """Shape (M, L), int64."""
    task_return: np.ndarray
    """Shape (M,), float64: the env's task reward summed over each segment."""

    def __post_init__(self) -> None:
        m = self.task_return.shape[0]
        if self.embeddings.shape[:1] != (m,) or self.actions.shape[:1] != (m,):
            raise ValueError(
                f"HeldOutSegments: embeddings {self.embeddings.shape}, actions "
                f"{self.actions.shape} and task_return {self.task_return.shape} must share M"
            )


@dataclasses.dataclass(frozen=True)
class RewardDiagnostics:
    """Held-out reward diagnostics of one reward round (NaN where there was no data)."""

    acc_auto_holdout: float
    """Accuracy on held-out pairs with an auto effective label."""
    acc_human_holdout: float
    """Accuracy on held-out pairs with a human or teacher effective label."""
    spearman: float
    """Spearman correlation (average ranks) of learned vs true return, held-out agent segments."""
    auc_has_log: float
    """AUC of the learned return for "true return > 0" on the same segments."""
    agent_preferred: float
    """Share of held-out demo-vs-agent pairs where the agent segment has the higher return."""
    n_auto_holdout: int
    """Decided (non-equal) held-out auto pairs behind ``acc_auto_holdout``."""
    n_human_holdout: int
    """Decided held-out person pairs behind ``acc_human_holdout``."""
    n_segments: int
    """Held-out agent segments behind ``spearman`` and ``auc_has_log``."""

    def to_metrics(self) -> dict[str, float]:
        """Namespaced metrics (``reward/...``); undefined ones are left out."""
        values = {
            diagnostic_key(f.name): float(getattr(self, f.name)) for f in dataclasses.fields(self)
        }
        return {key: value for key, value in values.items() if not math.isnan(value)}


# ----------------------------------------------------------------------------- statistics


def average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks of ``x`` (n,), tied values sharing the mean of their ranks (float64)."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="stable")
    sorted_x = x[order]
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    counts = np.diff(np.r_[starts, x.size])
    mean_rank = starts + (counts + 1) / 2.0  # ranks starts+1 .. starts+counts
    ranks = np.empty(x.size, dtype=np.float64)
    ranks[order] = np.repeat(mean_rank, counts)
    return ranks


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman correlation with average ranks for ties; NaN if either side is constant."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"spearman: x and y must be 1-d of one length, got {x.shape}, {y.shape}")
    rx, ry = average_ranks(x), average_ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = math.sqrt(float(rx @ rx) * float(ry @ ry))
    return float(rx @ ry) / denom if denom > 0 else math.nan


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """P(score of a random positive > score of a random negative), ties half; NaN if one class."""
    scores, positive = np.asarray(scores, dtype=np.float64), np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    rank_sum = float(average_ranks(scores)[positive].sum())
    return (rank_sum - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg)  # Mann-Whitney U / (n+ n-)


def _accuracy(diff: np.ndarray, target: np.ndarray) -> tuple[float, int]:
    decided = target != 0.5
    if not decided.any():
        return math.nan, 0
    sign = np.sign(diff[decided])
    want = np.where(target[decided] > 0.5, 1.0, -1.0)
    score = np.where(sign == 0, 0.5, (sign == want).astype(np.float64))
    return float(score.mean()), int(decided.sum())


# ----------------------------------------------------------------------------- splits and inputs


def holdout_mask(pair_ids: np.ndarray, fraction: float = 0.1, *, salt: int = 0) -> np.ndarray:
    """Bool mask (N,): ``True`` for held-out pairs, a fixed hash of each pair id (and ``salt``).

    The same pair is held out in every round and every process, so no round trains on it.
    """
    if not 0 <= fraction <= 1:
        raise ValueError(f"holdout_mask: fraction must be in [0, 1], got {fraction}")
    ids = np.asarray(pair_ids, dtype=np.int64).astype(np.uint64) + np.uint64(salt % 2**32)
    with np.errstate(over="ignore"):
        mixed = ids * np.uint64(0x9E3779B97F4A7C15)
        mixed ^= mixed >> np.uint64(29)
        mixed *= np.uint64(0xBF58476D1CE4E5B9)
    unit = (mixed >> np.uint64(11)).astype(np.float64) / float(2**53)
    return unit < fraction


REPLAY_BLOCK = 2000
"""Replay steps per held-out unit of :func:`holdout_by_origin` (per env)."""


def _group_held(group: str, fraction: float, salt: int) -> bool:
    # A cryptographic digest, not CRC32: CRC32 is linear, so names that differ in one
    # character (replay-env0@3, replay-env1@3, ...) got nearly the same value and were held out
    # all together or not at all.
    digest = hashlib.blake2b(f"{salt}:{group}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") / 2**64 < fraction


def origin_groups(source: str, episode: str, start: int, length: int) -> list[str]:
    """The held-out units a segment touches: its demo episode, or the replay ranges of its steps."""
    if source == "demo":
        return [episode]
    first, last = start // REPLAY_BLOCK, (start + length - 1) // REPLAY_BLOCK
    return [f"{episode}@{b}" for b in range(first, last + 1)]


def holdout_by_origin(
    store: PreferenceStore,
    pair_ids: Sequence[int],
    fraction: float = 0.1,
    *,
    salt: int = 0,
    pairs: Sequence[PairRecord] | None = None,
) -> np.ndarray:
    """Bool mask over ``pair_ids``: ``True`` where a segment of the pair comes from a held-out
    demo episode or replay range (a fixed hash of its name: the same in every round).
    ``pairs``: the pairs' records, when the caller has read them already."""
    if not 0 <= fraction <= 1:
        raise ValueError(f"holdout_by_origin: fraction must be in [0, 1], got {fraction}")
    pairs = _records(store, pair_ids, pairs)
    origins = store.segment_origins([s for p in pairs for s in (p.left_id, p.right_id)])
    held_seg = {
        seg_id: any(_group_held(g, fraction, salt) for g in origin_groups(*origin))
        for seg_id, origin in origins.items()
    }
    held_pair = {p.id: held_seg[p.left_id] or held_seg[p.right_id] for p in pairs}
    return np.array([held_pair[int(i)] for i in pair_ids], bool)


def holdout_agent_segments(
    store: PreferenceStore,
    holdout_pair_ids: Sequence[int],
    train_pair_ids: Sequence[int] = (),
    *,
    pairs: Sequence[PairRecord] | None = None,
) -> HeldOutSegments:
    """Agent segments of the held-out pairs that no training pair uses, with their task return.

    Segments without a ``task_return`` are left out. EVALUATION ONLY: reads task rewards.
    ``pairs``: records of (at least) all those pairs, when the caller has read them already.
    """
    held = _records(store, holdout_pair_ids, pairs)
    trained = {s for p in _records(store, train_pair_ids, pairs) for s in (p.left_id, p.right_id)}
    seg_ids = sorted({s for p in held for s in (p.left_id, p.right_id)} - trained)
    origins = store.segment_origins(seg_ids)  # no arrays read for the demo segments
    segs = store.segments([s for s in seg_ids if origins[s][0] == "agent"])
    segs = [s for s in segs if s.task_return is not None]
    if not segs:
        return HeldOutSegments(
            np.zeros((0, 0, 0), np.float32), np.zeros((0, 0), np.int64), np.zeros(0)
        )
    return HeldOutSegments(
        embeddings=np.stack([s.embeddings for s in segs]),
        actions=np.stack([s.actions for s in segs]),
        task_return=np.array([s.task_return for s in segs], dtype=np.float64),
    )


def _records(
    store: PreferenceStore, pair_ids: Sequence[int], pairs: Sequence[PairRecord] | None
) -> list[PairRecord]:
    """The records of ``pair_ids``, in that order: from ``pairs`` when given, else the store."""
    if pairs is None:
        return store.pairs([int(i) for i in pair_ids])
    by_id = {p.id: p for p in pairs}
    return [by_id[int(i)] for i in pair_ids]


def _as_rows(holdout: np.ndarray, n: int) -> np.ndarray:
    holdout = np.asarray(holdout)
    if holdout.dtype == bool:
        if holdout.shape != (n,):
            raise ValueError(f"holdout mask has shape {holdout.shape}, expected ({n},)")
        return np.flatnonzero(holdout)
    return holdout.astype(np.int64)


# ----------------------------------------------------------------------------- diagnostics


def reward_diagnostics(
    data: PreferenceData,
    holdout: np.ndarray,
    segment_returns: SegmentReturns,
    *,
    segments: HeldOutSegments | None = None,
    demo_side: Sequence[str | None] | None = None,
) -> RewardDiagnostics:
    """Diagnostics of a reward model on the held-out rows of ``data`` and on held-out ``segments``.

    ``holdout`` is a bool mask (N,) or row indices; only those rows are scored. ``demo_side`` (N,)
    gives each pair's demo side (``"left"``, ``"right"`` or ``None``, from ``store.pairs``); without
    it, demo-vs-agent pairs are those with an auto effective label (the demo is the preferred side).
    """
    rows = _as_rows(holdout, len(data.target))
    target = np.asarray(data.target, dtype=np.float64)[rows]
    source = np.asarray(data.label_source)[rows]
    diff = _returns(segment_returns, data.left_emb[rows], data.left_act[rows]) - _returns(
        segment_returns, data.right_emb[rows], data.right_act[rows]
    )
    acc_auto, n_auto = _accuracy(diff[source == "auto"], target[source == "auto"])
    person = np.isin(source, PERSON_SOURCES)
    acc_human, n_human = _accuracy(diff[person], target[person])
    if demo_side is None:
        side = np.where(source == "auto", np.where(target > 0.5, "left", "right"), "")
    else:
        side = np.array([s or "" for s in demo_side], dtype="<U5")[rows]
    agent_side_diff = np.where(side == "left", -diff, diff)[side != ""]  # R_agent - R_demo
    agent_preferred = float((agent_side_diff > 0).mean()) if agent_side_diff.size else math.nan
    rho, auc, n_seg = math.nan, math.nan, 0
    if segments is not None and segments.task_return.size:
        learned = _returns(segment_returns, segments.embeddings, segments.actions)
        rho = spearman(learned, segments.task_return)
        auc = roc_auc(learned, segments.task_return > 0)
        n_seg = int(segments.task_return.size)
    return RewardDiagnostics(
        acc_auto_holdout=acc_auto,
        acc_human_holdout=acc_human,
        spearman=rho,
        auc_has_log=auc,
        agent_preferred=agent_preferred,
        n_auto_holdout=n_auto,
        n_human_holdout=n_human,
        n_segments=n_seg,
    )


def _returns(fn: SegmentReturns, emb: np.ndarray, act: np.ndarray) -> np.ndarray:
    if emb.shape[0] == 0:
        return np.zeros(0, dtype=np.float64)
    out = fn(emb, act)
    out = out.detach().cpu().numpy() if hasattr(out, "detach") else np.asarray(out)
    return np.asarray(out, dtype=np.float64).reshape(emb.shape[0])
