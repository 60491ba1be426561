"""Labelled segment pairs as arrays: what the reward model trains on and the store hands out.

One record for both: :class:`PreferencePairs` is what a Bradley-Terry fit needs; the store's
:class:`PreferenceData` adds each pair's id and the source of its effective label (for the
diagnostics and the weights). No torch, no SQLite: both sides import it.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class PreferencePairs:
    """Labelled segment pairs (the store's ``PreferenceData`` has the same fields)."""

    left_emb: np.ndarray
    """Left segments' embeddings, float32 (N, L, D)."""
    left_act: np.ndarray
    """Left segments' actions, int64 (N, L)."""
    right_emb: np.ndarray
    """Right segments' embeddings, float32 (N, L, D)."""
    right_act: np.ndarray
    """Right segments' actions, int64 (N, L)."""
    target: np.ndarray
    """P(left preferred): 1.0, 0.0 or 0.5 for equal; float32 (N,)."""
    weight: np.ndarray
    """Per-pair loss weight, float32 (N,)."""

    def __post_init__(self) -> None:
        n, length, d = self.left_emb.shape
        checks = {
            "left_act": (self.left_act.shape, (n, length)),
            "right_emb": (self.right_emb.shape[::2], (n, d)),
            "right_act": (self.right_act.shape[:1], (n,)),
            "target": (self.target.shape, (n,)),
            "weight": (self.weight.shape, (n,)),
        }
        for name, (got, want) in checks.items():
            if tuple(got) != want:
                raise ValueError(f"PreferencePairs.{name}: shape {got} does not match {want}")


@dataclasses.dataclass(frozen=True)
class PreferenceData(PreferencePairs):
    """Effective labels of a store as arrays (skip-only pairs are excluded); ``weight`` is
    ``human_weight`` for labels by people and teachers, 1.0 for auto ones."""

    pair_ids: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    """Shape (N,), int64."""
    label_source: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, "<U7"))
    """Shape (N,), str: ``"auto" | "human" | "teacher"``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.left_emb.shape[0]
        for name in ("pair_ids", "label_source"):
            if getattr(self, name).shape != (n,):
                raise ValueError(
                    f"PreferenceData.{name}: shape {getattr(self, name).shape}, want ({n},)"
                )

    def __len__(self) -> int:
        return int(self.pair_ids.shape[0])
