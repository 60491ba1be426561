"""A displayed pair's two clips, composed into one side-by-side picture per time step.

Both clips go into ONE picture per step (left clip, a gap, right clip), so the two sides can never
drift apart: the player shows step ``t`` of both or of neither. The page gets every step at once,
stacked in one PNG (:meth:`PairFrames.sprite_uri`, played by :mod:`labeler.player`) at the clips'
native resolution (64x64 each), and scales it up with ``image-rendering: pixelated``. Segments of different lengths are padded by
holding their last frame (no action is shown past a segment's end).

Example:
    >>> import numpy as np
    >>> clip = np.zeros((4, 64, 64, 3), np.uint8)
    >>> pair = PairFrames.build(clip, clip, [0, 1, 2, 1], [1, 1, 1, 9], ("stay", "go", "jump"))
    >>> pair.composed(0).shape, len(pair), pair.actions(3)
    ((64, 132, 3), 4, ('go', 'a9'))
"""

from __future__ import annotations

import base64
import dataclasses
import io
import threading
from collections.abc import Sequence

import numpy as np
from PIL import Image

GAP_PX = 4
"""Blank columns between the two clips (at native resolution)."""
BACKGROUND = 255
PLACEHOLDER = 160
"""Grey level standing in for a clip that was never stored or was evicted."""


def action_name(action: int, names: Sequence[str] = ()) -> str:
    """Name of an action id (the task's ``names``), or ``a<id>`` for an id outside them."""
    return names[action] if 0 <= action < len(names) else f"a{action}"


def _fit(frames: np.ndarray | None, length: int, size: int) -> np.ndarray:
    """Frames (length, size, size, 3): integer-upscaled, padded by holding the last frame."""
    if frames is None or frames.shape[0] == 0:
        return np.full((length, size, size, 3), PLACEHOLDER, np.uint8)
    if frames.shape[0] < length:
        pad = np.repeat(frames[-1:], length - frames.shape[0], axis=0)
        frames = np.concatenate([frames, pad])
    rows = np.arange(size) * frames.shape[1] // size
    cols = np.arange(size) * frames.shape[2] // size
    return frames[:length][:, rows][:, :, cols]


@dataclasses.dataclass(frozen=True)
class PairFrames:
    """Side-by-side frames of one displayed pair; PNG data URIs are made once per step, lazily."""

    left: np.ndarray
    """Left clip, shape (T, S, S, 3), uint8 (``T`` = the longer segment's length)."""
    right: np.ndarray
    """Right clip, shape (T, S, S, 3), uint8."""
    left_actions: tuple[str, ...]
    """Action name per step under the left clip (``""`` past the segment's end)."""
    right_actions: tuple[str, ...]
    """Action name per step under the right clip."""
    _uris: dict[int, str] = dataclasses.field(default_factory=dict, repr=False, compare=False)
    _lock: threading.Lock = dataclasses.field(
        default_factory=threading.Lock, repr=False, compare=False
    )

    @classmethod
    def build(
        cls,
        left: np.ndarray | None,
        right: np.ndarray | None,
        left_actions: Sequence[int],
        right_actions: Sequence[int],
        action_names: Sequence[str] = (),
    ) -> PairFrames:
        """Pair two clips of shape (L, h, w, 3) uint8; ``None`` shows a grey placeholder.
        ``action_names`` are the task's (from the store's task record)."""
        length = max(len(left_actions), len(right_actions), 1)
        sizes = [c.shape[1] for c in (left, right) if c is not None and c.ndim == 4]
        size = max(sizes, default=64)
        names_l = tuple(action_name(int(a), action_names) for a in left_actions)
        names_r = tuple(action_name(int(a), action_names) for a in right_actions)
        return cls(
            left=_fit(left, length, size),
            right=_fit(right, length, size),
            left_actions=names_l + ("",) * (length - len(names_l)),
            right_actions=names_r + ("",) * (length - len(names_r)),
        )

    def __len__(self) -> int:
        return int(self.left.shape[0])

    def clamp(self, index: int) -> int:
        """``index`` limited to the valid steps."""
        return min(max(int(index), 0), len(self) - 1)

    def actions(self, index: int) -> tuple[str, str]:
        """Action names (left, right) at step ``index``."""
        t = self.clamp(index)
        return self.left_actions[t], self.right_actions[t]

    @property
    def picture_size(self) -> tuple[int, int]:
        """(height, width) of one step's :meth:`composed` picture: (S, 2S + GAP_PX)."""
        size = int(self.left.shape[1])
        return size, 2 * size + GAP_PX

    def composed(self, index: int) -> np.ndarray:
        """Step ``index`` of both clips side by side, shape (S, 2S + GAP_PX, 3), uint8."""
        t = self.clamp(index)
        size = self.left.shape[1]
        out = np.full((*self.picture_size, 3), BACKGROUND, np.uint8)
        out[:, :size] = self.left[t]
        out[:, size + GAP_PX :] = self.right[t]
        return out

    def sprite_uri(self) -> str:
        """``data:image/png`` URI of every step's :meth:`composed` picture stacked top to bottom
        (step ``t`` in rows ``t*S`` to ``(t+1)*S``): the page plays it without a message per
        step (:mod:`labeler.player`). Made once per pair."""
        return self._cached_uri(
            -1, lambda: np.concatenate([self.composed(t) for t in range(len(self))])
        )

    def png_uri(self, index: int) -> str:
        """``data:image/png`` URI of :meth:`composed` (cached per step)."""
        t = self.clamp(index)
        return self._cached_uri(t, lambda: self.composed(t))

    def _cached_uri(self, key: int, picture) -> str:
        """The PNG data URI of ``picture()``, made once per ``key`` (a step, or -1: all)."""
        with self._lock:
            uri = self._uris.get(key)
        if uri is None:
            buf = io.BytesIO()
            Image.fromarray(picture()).save(buf, format="PNG", compress_level=1)
            uri = "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
            with self._lock:
                self._uris[key] = uri
        return uri
