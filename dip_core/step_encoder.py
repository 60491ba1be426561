"""Frames to the embeddings a run's agent and reward model read, with an optional bit of the past.

A policy that sees only the current frame acts the same in every state that looks the same. Where
its top action changes nothing (standing still, ``do`` on grass, walking into water) the next
frame is the same frame, and a greedy policy repeats that action until the time limit. A learnt
reward that sees only a small window around the player (``reward.view``) cannot tell standing
still from walking on open grass, and may pay for the former.

With ``changed_flag`` the embedding gains one last dim, ``changed``: 1.0 where the frame's
embedding differs from the previous step's of the same episode (and at an episode's first step),
0.0 where the step left it as it was. Both the agent and the reward model read it, so "that did
nothing" is something the reward can learn to price and the policy can react to. Without it the
embedding is the encoder's, unchanged.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

CHANGE_TOLERANCE = 1e-3
"""Largest absolute difference of two embeddings still counted as the same frame (a patch that
changes moves its codes by ~0.1 or more; the same frame encodes within ~1e-6)."""


class _Encoder(Protocol):
    latent_dim: int

    def encode(self, frames: np.ndarray) -> np.ndarray: ...


class StepEncoder:
    """Wraps a frozen encoder; ``encode`` starts episodes, ``encode_next`` continues them."""

    def __init__(self, encoder: _Encoder, *, changed_flag: bool) -> None:
        self.inner = encoder
        self.changed_flag = changed_flag

    @property
    def latent_dim(self) -> int:
        return self.inner.latent_dim + int(self.changed_flag)

    @property
    def patch_grid(self) -> tuple[int, int] | None:
        """The inner encoder's patch layout; any dims past its codes are extra inputs."""
        return getattr(self.inner, "patch_grid", None)

    def _with_flag(self, z: np.ndarray, changed: np.ndarray) -> np.ndarray:
        return np.concatenate([z, changed.astype(np.float32)[:, None]], axis=1)

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """Embeddings of first frames of episodes (B, latent_dim): ``changed`` is 1."""
        z = self.inner.encode(frames)
        return self._with_flag(z, np.ones(len(z), bool)) if self.changed_flag else z

    def encode_next(self, frames: np.ndarray, prev: np.ndarray) -> np.ndarray:
        """Embeddings of frames that follow ``prev`` (this encoder's embeddings, (B, latent_dim))
        in the same episodes."""
        z = self.inner.encode(frames)
        if not self.changed_flag:
            return z
        base = np.asarray(prev, np.float32)[:, : z.shape[1]]
        return self._with_flag(z, np.abs(z - base).max(axis=1) > CHANGE_TOLERANCE)

    def encode_episode(self, frames: np.ndarray) -> np.ndarray:
        """Embeddings of one episode's frames in order (T, latent_dim)."""
        z = self.inner.encode(frames)
        if not self.changed_flag:
            return z
        changed = np.ones(len(z), bool)
        changed[1:] = np.abs(z[1:] - z[:-1]).max(axis=1) > CHANGE_TOLERANCE
        return self._with_flag(z, changed)


def as_step_encoder(encoder: _Encoder | StepEncoder) -> StepEncoder:
    """``encoder`` itself if it is a :class:`StepEncoder`, else it wrapped without the flag."""
    return encoder if isinstance(encoder, StepEncoder) else StepEncoder(encoder, changed_flag=False)
