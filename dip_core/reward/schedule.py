"""When a run's reward rounds happen, how many questions each adds for a teacher, and how long
its segments are: functions of the config (and the demos' lengths) alone, shared by the trainer,
the CLI's checks and the benchmarks."""

from __future__ import annotations

import math

import numpy as np

from dip_core.run.config import TrainConfig

AUTO_SEGMENT_STEPS = 10
"""The longest segment ``dip.segment_length="auto"`` gives."""


def auto_segment_length(demo_lengths: np.ndarray | list[int]) -> int:
    """``dip.segment_length="auto"``: 10 steps, or the 25th percentile of the demos' lengths
    where that is shorter (at least 2), so that at least three quarters of the demos give
    demo segments. A segment lies within one episode, so demos shorter than a segment add
    nothing to the preferences: on MiniGrid MultiRoom-N2-S4 (demos of 4-13 steps) 10-step
    segments left 17 of 25 demos out."""
    lengths = np.asarray(demo_lengths, np.int64)
    if lengths.size == 0:
        return AUTO_SEGMENT_STEPS
    quartile = int(np.floor(np.percentile(lengths, 25)))
    return int(min(AUTO_SEGMENT_STEPS, max(2, quartile)))


def round_offset(rounds_done: int, every: int, growth: float) -> int:
    """Env steps from the first reward round to round ``rounds_done + 1``: the gaps are
    ``every``, ``every * growth``, ``every * growth**2``, ... (``growth`` 1: evenly spaced)."""
    if growth == 1.0:
        return rounds_done * every
    return int(round(every * (growth**rounds_done - 1) / (growth - 1)))


def round_steps(cfg: TrainConfig) -> list[int]:
    """Env steps of a run's reward rounds."""
    d, steps, k = cfg.dip, [], 0
    while (at := d.first_round_at + round_offset(k, d.reward_every, d.reward_every_growth)) <= (
        cfg.total_steps
    ):
        steps.append(at)
        k += 1
    return steps


def teacher_allowance(cfg: TrainConfig, step: int) -> int:
    """Answers the run's teacher may have given by env step ``step`` (its rate, capped by its
    budget); 0 without a teacher."""
    t = cfg.teacher
    if t is None:
        return 0
    return min(t.budget, math.floor(step * t.labels_per_1000_steps / 1000 + 1e-9))


def queries_for_round(cfg: TrainConfig, round_index: int, supplied: int) -> int:
    """Agent-vs-agent queries round ``round_index`` (0-based) adds: ``dip.queries_per_round``,
    or more where a teacher could otherwise run out of questions before the next round. By the
    next round (the run's end after the last) the teacher may answer
    :func:`teacher_allowance` pairs; ``supplied`` pairs were made for it before this round
    (queries, and the review pairs it answers). A round adds at most half the clip pool's
    segments (each query takes two)."""
    d, steps = cfg.dip, round_steps(cfg)
    n = d.queries_per_round
    if cfg.teacher is not None and round_index < len(steps):
        until = steps[round_index + 1] if round_index + 1 < len(steps) else cfg.total_steps
        reviews = d.review_pairs_per_round if cfg.teacher.reviews else 0
        n = max(n, teacher_allowance(cfg, until) - supplied - reviews)
    return min(n, d.clip_pool // 2)


def label_supply(cfg: TrainConfig) -> tuple[int, int]:
    """(pairs a teacher or person can answer over the run, the teacher's spendable budget).
    Each round adds :func:`queries_for_round` agent-vs-agent queries, and
    ``review_pairs_per_round`` demo-vs-agent pairs with clips where the teacher reviews them.
    (Pairs are added only while the clip pool holds enough agent segments.)"""
    d, rounds = cfg.dip, len(round_steps(cfg))
    reviews = d.review_pairs_per_round if cfg.teacher is not None and cfg.teacher.reviews else 0
    supplied = 0
    for k in range(rounds):
        supplied += queries_for_round(cfg, k, supplied) + reviews
    return supplied, teacher_allowance(cfg, cfg.total_steps)
