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
episode's first step). Without either the embedding is the encoder's, unchanged.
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

    def __init__(self, encoder: _Encoder, *, changed_flag: bool, previous_action: int = 0) -> None:
        self.inner = encoder
        self.changed_flag = changed_flag
        self.previous_action = previous_action
        """Actions to one-hot the previous action over (0: no previous-action dims)."""

    @property
    def extra_dims(self) -> int:
        return self.previous_action + int(self.changed_flag)

    @property
    def latent_dim(self) -> int:
        return self.inner.latent_dim + self.extra_dims

    @property
    def patch_grid(self) -> tuple[int, int] | None:
        """The inner encoder's patch layout; any dims past its codes are extra inputs."""
        return getattr(self.inner, "patch_grid", None)

    def _extend(self, z: np.ndarray, changed: np.ndarray, actions: np.ndarray | None) -> np.ndarray:
        parts = [z]
        if self.previous_action:
            one_hot = np.zeros((len(z), self.previous_action), np.float32)
            if actions is not None:
                one_hot[np.arange(len(z)), np.asarray(actions, np.int64)] = 1.0
            parts.append(one_hot)
        if self.changed_flag:
            parts.append(changed.astype(np.float32)[:, None])
        return np.concatenate(parts, axis=1) if len(parts) > 1 else z

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """Embeddings of first frames of episodes (B, latent_dim): ``changed`` is 1, no
        previous action."""
        z = self.inner.encode(frames)
        return self._extend(z, np.ones(len(z), bool), None)

    def encode_next(
        self, frames: np.ndarray, prev: np.ndarray, actions: np.ndarray | None = None
    ) -> np.ndarray:
        """Embeddings of frames that follow ``prev`` (this encoder's embeddings, (B, latent_dim))
        in the same episodes, reached by ``actions`` (B,) (needed with ``previous_action``)."""
        z = self.inner.encode(frames)
        if not self.extra_dims:
            return z
        if self.previous_action and actions is None:
            raise ValueError("StepEncoder.encode_next: previous_action needs the actions taken")
        base = np.asarray(prev, np.float32)[:, : z.shape[1]]
        return self._extend(z, np.abs(z - base).max(axis=1) > CHANGE_TOLERANCE, actions)

    def encode_episode(self, frames: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """Embeddings of one episode's frames in order (T, latent_dim); ``actions`` (T - 1,)
        lead from each frame to the next (needed with ``previous_action``)."""
        z = self.inner.encode(frames)
        if not self.extra_dims:
            return z
        changed = np.ones(len(z), bool)
        changed[1:] = np.abs(z[1:] - z[:-1]).max(axis=1) > CHANGE_TOLERANCE
        out = self._extend(z, changed, None)
        if self.previous_action:
            if actions is None or len(actions) != len(z) - 1:
                raise ValueError(
                    f"StepEncoder.encode_episode: previous_action needs {len(z) - 1} actions"
                )
            d = z.shape[1]
            out[np.arange(1, len(z)), d + np.asarray(actions, np.int64)] = 1.0
        return out


def run_encoder(encoder: _Encoder, cfg, n_actions: int) -> StepEncoder:
    """The step encoder of a run's ``TrainConfig`` (its ``changed_flag`` and ``previous_action``)."""
    return StepEncoder(
        encoder,
        changed_flag=cfg.changed_flag,
        previous_action=n_actions if cfg.previous_action else 0,
    )


def as_step_encoder(encoder: _Encoder | StepEncoder) -> StepEncoder:
    """``encoder`` itself if it is a :class:`StepEncoder`, else it wrapped without the flag."""
    return encoder if isinstance(encoder, StepEncoder) else StepEncoder(encoder, changed_flag=False)
