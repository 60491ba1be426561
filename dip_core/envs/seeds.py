"""Seed ranges of training and held-out worlds (or layouts), shared by every env config."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

Split = Literal["train", "validation", "heldout"]
"""Which worlds or layouts: training, validation (tuning reads it) or held-out (reported once)."""


def span(seeds: Sequence[int]) -> str:
    """``10000-10999``, or one seed on its own (a content-filtered split: first to last)."""
    return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])


def check_disjoint(
    train: range,
    held: range,
    *,
    what: str,
    fix: str,
    first: str = "training",
    other: str = "held-out",
) -> None:
    """Refuse two seed ranges that overlap (evaluation or validation would see training seeds)."""
    if train.start < held.stop and held.start < train.stop:
        raise ValueError(f"{first} {what} {span(train)} overlap the {other} {what} {span(held)}:"
                         f" move {fix}")  # fmt: skip
