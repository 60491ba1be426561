"""Training, validation and held-out layouts of a Gymnasium env, kept apart by content.

Disjoint reset seeds do not make disjoint layouts: MiniGrid-DoorKey-6x6's 1,000 training seeds
give only 496 distinct layouts, and 66 of its 100 held-out seeds play exactly a training one. So
each split is defined by what a reset *makes*: a layout's content key is a digest of its initial
state (the family's ``content_key``: MiniGrid's grid, agent pose and mission; otherwise the env's
own first observation). Then

- **held-out**: the first ``heldout_layouts`` seeds from ``heldout_seed_start`` whose contents
  all differ (a repeated layout is skipped, so 100 episodes are 100 different layouts);
- **validation**: likewise from ``validation_seed_start``, skipping held-out contents; what
  tuning and model selection read, so the held-out figure is reported once, not tuned on;
- **training**: ``train_layouts`` seeds from ``train_seed_start``, skipping every seed whose
  layout is a held-out or validation one (repeats among training seeds stay: they are the
  training distribution).

Keys come from a reset each (~0.3 ms on MiniGrid), computed once per process and config.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from typing import Any

import numpy as np

SCAN_FACTOR = 20
"""A split may look at up to this many times its size in seeds before giving up."""


@dataclasses.dataclass(frozen=True)
class LayoutSplits:
    """Reset seeds of each split, and what the content check found."""

    train: tuple[int, ...]
    validation: tuple[int, ...]
    heldout: tuple[int, ...]
    train_skipped: int
    """Training seeds passed over because their layout is a held-out or validation one."""
    train_distinct: int
    """Distinct layouts among the training seeds."""
    validation_skipped: int
    """Validation seeds passed over (a held-out layout, or a repeat)."""
    heldout_skipped: int
    """Held-out seeds passed over because they repeat an earlier held-out layout."""

    def record(self) -> dict[str, int]:
        """The counts a run's summary keeps."""
        return {
            "train_layouts": len(self.train),
            "train_distinct_layouts": self.train_distinct,
            "train_seeds_skipped": self.train_skipped,
            "validation_layouts": len(self.validation),
            "heldout_layouts": len(self.heldout),
            "heldout_seeds_skipped": self.heldout_skipped,
        }


def observation_key(env: Any, obs: Any) -> bytes:
    """Content of a layout as the env's own first observation (its state, for an env that
    observes all of it; a picture for an env that observes pixels)."""
    del env
    if isinstance(obs, dict):
        return json.dumps({k: np.asarray(v).tolist() for k, v in sorted(obs.items())}).encode()
    return np.ascontiguousarray(obs).tobytes()


def digest(raw: bytes) -> str:
    return hashlib.blake2b(raw, digest_size=16).hexdigest()


def _keys(make: Callable[[], Any], key: Callable[[Any, Any], bytes]) -> Callable[[int], str]:
    env = make()

    def of(seed: int) -> str:
        obs, _ = env.reset(seed=int(seed))
        return digest(key(env.unwrapped, obs))

    return of


def _take(
    start: int,
    count: int,
    content: Callable[[int], str],
    avoid: set[str],
    *,
    unique: bool,
    what: str,
    field: str,
) -> tuple[tuple[int, ...], set[str], int]:
    """The first ``count`` seeds from ``start`` whose layout is not in ``avoid`` (``unique``: nor
    a repeat of an earlier one); their keys; how many seeds were passed over."""
    seeds: list[int] = []
    keys: set[str] = set()
    skipped = 0
    for seed in range(start, start + SCAN_FACTOR * count):
        k = content(seed)
        if k in avoid or (unique and k in keys):
            skipped += 1
            continue
        seeds.append(seed)
        keys.add(k)
        if len(seeds) == count:
            return tuple(seeds), keys, skipped
    raise ValueError(
        f"{what}: {SCAN_FACTOR * count} seeds from {start} give fewer than {count} layouts apart"
        f" from the other splits (this env has few distinct layouts): lower field"
        f" 'env.{field}' (e.g. --set env.{field}=10), or set 'env.split_by' to 'seed' if its"
        " initial states do not depend on the seed"
    )


def by_seed(
    *,
    train: tuple[int, int],
    fixed: int | None,
    validation: tuple[int, int],
    heldout: tuple[int, int],
) -> LayoutSplits:
    """Seed ranges alone (``split_by="seed"``): nothing is checked, nothing passed over."""

    def seeds(start: int, count: int) -> tuple[int, ...]:
        return tuple(range(start, start + count))

    tr = (fixed,) if fixed is not None else seeds(*train)
    # distinct layouts unknown without the check: the seed count stands in for it
    return LayoutSplits(tr, seeds(*validation), seeds(*heldout), 0, len(tr), 0, 0)


def split_layouts(
    make: Callable[[], Any],
    key: Callable[[Any, Any], bytes],
    *,
    train: tuple[int, int] | None,
    fixed: int | None,
    validation: tuple[int, int],
    heldout: tuple[int, int],
) -> LayoutSplits:
    """The three splits (each a ``(start, count)``; ``fixed``: train on that one layout only)."""
    content = _keys(make, key)
    held, held_keys, held_skipped = _take(
        *heldout, content, set(), unique=True, what="held-out layouts", field="heldout_layouts"
    )
    val, val_keys, val_skipped = _take(
        *validation, content, held_keys, unique=True, what="validation layouts",
        field="validation_layouts",
    )  # fmt: skip
    avoid = held_keys | val_keys
    if fixed is not None:
        if content(fixed) in avoid:
            raise ValueError(
                f"fixed_layout {fixed} plays a held-out or validation layout; pick another"
                " (field 'fixed_layout')"
            )
        return LayoutSplits((fixed,), val, held, 0, 1, val_skipped, held_skipped)
    assert train is not None
    seeds, keys, skipped = _take(
        *train, content, avoid, unique=False, what="training layouts", field="train_layouts"
    )
    return LayoutSplits(seeds, val, held, skipped, len(keys), val_skipped, held_skipped)
