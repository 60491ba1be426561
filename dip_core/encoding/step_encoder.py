"""Frames to the embeddings a run's agent and reward model read, with an optional bit of the past.

A policy that sees only the current frame acts the same in every state that looks the same. Where
its top action changes nothing (standing still, ``do`` on grass, walking into water) the next
frame is the same frame, and a greedy policy repeats that action until the time limit. A learnt
reward that sees only a small window around the player (``reward.view``) cannot tell standing
still from walking on open grass, and may pay for the former.

With ``changed_flag`` the embedding gains one last dim, ``changed``: 1.0 where the frame's
embedding differs from the previous step's of the same episode (and at an episode's first step),
0.0 where the step left it as it was. Both the agent and the reward model read it, so "that did
nothing" is something the reward can learn to price and the policy can react to. With ``previous_action`` it
also gains, before ``changed``, a one-hot of the action that led to the frame (zeros at an
episode's first step). With ``revisits`` it gains, between the two, how often the episode has
shown this frame before (:data:`REVISIT_CAP` or more: 1.0): a policy that walks in a loop of one
or a few states sees the count climb, and the reward model can price going round in circles,
which demos rarely do. Without any of them the embedding is the encoder's, unchanged.

Revisits need each episode's earlier frames: the caller keeps one :class:`Visits` per episode
(a fresh one when an episode starts) and passes them to ``encode`` and ``encode_next``.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence
from typing import Protocol

import numpy as np

REVISIT_CAP = 4
"""Earlier visits at which the ``revisits`` input saturates (it reads ``min(n, cap) / cap``)."""

CHANGE_TOLERANCE = 1e-3
"""Largest absolute difference of two embeddings still counted as the same frame (a patch that
changes moves its codes by ~0.1 or more; the same frame encodes within ~1e-6)."""


class _Encoder(Protocol):
    latent_dim: int

    def encode(self, frames: np.ndarray) -> np.ndarray: ...


def frame_keys(z: np.ndarray) -> list[bytes]:
    """Frame embeddings (B, D) as keys, one per row: equal for embeddings of the same frame."""
    grid = np.round(np.asarray(z, np.float64) / CHANGE_TOLERANCE).astype(np.int64)
    return [row.tobytes() for row in grid]


class Visits:
    """The frames one episode has shown so far, by their embedding (for ``revisits``)."""

    def __init__(self) -> None:
        self._seen: collections.Counter[bytes] = collections.Counter()

    def see(self, key: bytes) -> int:
        """Count the frame of :func:`frame_keys` key ``key`` as seen; how often it was before."""
        before = self._seen[key]
        self._seen[key] = before + 1
        return before


class StepEncoder:
    """Wraps a frozen encoder; ``encode`` starts episodes, ``encode_next`` continues them."""

    def __init__(
        self,
        encoder: _Encoder,
        *,
        changed_flag: bool,
        previous_action: int = 0,
        revisits: bool = False,
    ) -> None:
        self.inner = encoder
        self.changed_flag = changed_flag
        self.previous_action = previous_action
        """Actions to one-hot the previous action over (0: no previous-action dims)."""
        self.revisits = revisits

    @property
    def extra_dims(self) -> int:
        return self.previous_action + int(self.revisits) + int(self.changed_flag)

    @property
    def latent_dim(self) -> int:
        return self.inner.latent_dim + self.extra_dims

    @property
    def patch_grid(self) -> tuple[int, int] | None:
        """The inner encoder's patch layout; any dims past its codes are extra inputs."""
        return getattr(self.inner, "patch_grid", None)

    def _revisit_column(self, z: np.ndarray, visits: Sequence[Visits] | None) -> np.ndarray:
        if visits is None or len(visits) != len(z):
            raise ValueError(
                "StepEncoder: revisits needs one Visits per frame's episode"
                f" ({len(z)} frames, {'no' if visits is None else len(visits)} Visits)"
            )
        keys = frame_keys(z)  # one rounding for the batch, not one per row
        seen = np.array([v.see(k) for v, k in zip(visits, keys, strict=True)], np.float32)
        return np.minimum(seen, REVISIT_CAP) / REVISIT_CAP

    def _extend(
        self,
        z: np.ndarray,
        changed: np.ndarray,
        actions: np.ndarray | None,
        revisits: np.ndarray | None = None,
    ) -> np.ndarray:
        parts = [z]
        if self.previous_action:
            one_hot = np.zeros((len(z), self.previous_action), np.float32)
            if actions is not None:
                one_hot[np.arange(len(z)), np.asarray(actions, np.int64)] = 1.0
            parts.append(one_hot)
        if self.revisits:
            assert revisits is not None
            parts.append(revisits[:, None])
        if self.changed_flag:
            parts.append(changed.astype(np.float32)[:, None])
        return np.concatenate(parts, axis=1) if len(parts) > 1 else z

    def encode(self, frames: np.ndarray, visits: Sequence[Visits] | None = None) -> np.ndarray:
        """Embeddings of first frames of episodes (B, latent_dim): ``changed`` is 1, no
        previous action. ``visits``: each frame's episode's :class:`Visits` (with
        ``revisits``; new ones here, as the episodes start)."""
        z = self.inner.encode(frames)
        seen = self._revisit_column(z, visits) if self.revisits else None
        return self._extend(z, np.ones(len(z), bool), None, seen)

    def encode_next(
        self,
        frames: np.ndarray,
        prev: np.ndarray,
        actions: np.ndarray | None = None,
        visits: Sequence[Visits] | None = None,
    ) -> np.ndarray:
        """Embeddings of frames that follow ``prev`` (this encoder's embeddings, (B, latent_dim))
        in the same episodes, reached by ``actions`` (B,) (needed with ``previous_action``);
        ``visits`` as for :meth:`encode`, the ones those episodes started with."""
        z = self.inner.encode(frames)
        if not self.extra_dims:
            return z
        if self.previous_action and actions is None:
            raise ValueError("StepEncoder.encode_next: previous_action needs the actions taken")
        seen = self._revisit_column(z, visits) if self.revisits else None
        base = np.asarray(prev, np.float32)[:, : z.shape[1]]
        return self._extend(z, np.abs(z - base).max(axis=1) > CHANGE_TOLERANCE, actions, seen)

    def encode_episode(self, frames: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """Embeddings of one episode's frames in order (T, latent_dim); ``actions`` (T - 1,)
        lead from each frame to the next (needed with ``previous_action``)."""
        z = self.inner.encode(frames)
        if not self.extra_dims:
            return z
        changed = np.ones(len(z), bool)
        changed[1:] = np.abs(z[1:] - z[:-1]).max(axis=1) > CHANGE_TOLERANCE
        # One episode: the same Visits for every frame, in order.
        seen = self._revisit_column(z, [Visits()] * len(z)) if self.revisits else None
        out = self._extend(z, changed, None, seen)
        if self.previous_action:
            if actions is None or len(actions) != len(z) - 1:
                raise ValueError(
                    f"StepEncoder.encode_episode: previous_action needs {len(z) - 1} actions"
                )
            d = z.shape[1]
            out[np.arange(1, len(z)), d + np.asarray(actions, np.int64)] = 1.0
        return out


def run_encoder(encoder: _Encoder, cfg, n_actions: int) -> StepEncoder:
    """The step encoder of a run's ``TrainConfig`` (its ``changed_flag``, ``previous_action``
    and ``revisits``)."""
    return StepEncoder(
        encoder,
        changed_flag=cfg.changed_flag,
        previous_action=n_actions if cfg.previous_action else 0,
        revisits=cfg.revisits,
    )


def as_step_encoder(encoder: _Encoder | StepEncoder) -> StepEncoder:
    """``encoder`` itself if it is a :class:`StepEncoder`, else it wrapped without the flag."""
    return encoder if isinstance(encoder, StepEncoder) else StepEncoder(encoder, changed_flag=False)
