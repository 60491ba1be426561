"""Seed ranges of training and held-out worlds (or layouts), shared by every env config."""

from __future__ import annotations


def span(seeds: range) -> str:
    """``10000-10999``, or one seed on its own."""
    return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])


def check_disjoint(train: range, held: range, *, what: str, fix: str) -> None:
    """Refuse training seeds that overlap the held-out ones (evaluation would see them)."""
    if train.start < held.stop and held.start < train.stop:
        raise ValueError(
            f"training {what} {span(train)} overlap the held-out {what} {span(held)}: move {fix}"
        )
