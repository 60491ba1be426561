"""Env families: what an env id alone does not say about a task, filled in per family.

A family matches ids by prefix and supplies action names, the metric's name and success
threshold, the question people are asked, a scripted expert, how frames are laid out, and the run
settings that suit its frames (the autoencoder's patch size, the reward model's view). Anything
unknown falls back to generic defaults, and every field can be set in the run config instead.

To add a family, append a :class:`Family` to ``FAMILIES``; nothing else changes.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from typing import Any

import numpy as np

from dip_core.task import TaskSpec


def _no_kwargs(probe: dict[str, Any], size: int) -> dict[str, Any]:
    return {}


@dataclasses.dataclass(frozen=True)
class Family:
    """Defaults for the envs whose id starts with one of ``prefixes``."""

    name: str
    prefixes: tuple[str, ...] = ()
    module: str | None = None
    """The package that registers these ids (imported before ``gym.make``)."""
    action_names: tuple[str, ...] | None = None
    metric: str = "return"
    success_threshold: float | None = None
    question: str = "Which clip is closer to doing the task well?"
    expert: str | None = None
    """``module:Class`` of the scripted expert (``Class.for_env(env, noise=, rng=)``)."""
    pad_frames: bool = False
    """Pad smaller frames at the bottom right instead of resizing them (pixel-art tiles)."""
    make_kwargs: Callable[[dict[str, Any], int], dict[str, Any]] = _no_kwargs
    """Extra ``gym.make`` kwargs from the probed env facts and the frame size."""
    patch_size: Callable[[dict[str, Any], int], int] = lambda probe, size: 8
    """The patch autoencoder's patch side for these frames."""
    default_view: str = "full"
    """``full`` or ``agent``: the frames a config gets when it does not set ``view``."""
    agent_frame: Callable[[Any, int], np.ndarray] | None = None
    """``(env, size) -> frame``: an agent-centred frame (``view="agent"``), for families that
    can draw one; ``None``: only the env's own frames."""
    content_key: Callable[[Any, Any], bytes] | None = None
    """``(env.unwrapped, first observation) -> bytes``: what makes two layouts the same, for
    the content split (``None``: the env's own first observation)."""

    def matches(self, env_id: str) -> bool:
        return any(env_id.startswith(p) for p in self.prefixes)

    def register(self) -> None:
        """Import the package that registers the family's ids (a clear error if missing)."""
        if self.module is None:
            return
        try:
            importlib.import_module(self.module)
        except ImportError as exc:
            raise ValueError(
                f"{self.name} envs need the {self.module!r} package: pip install"
                f" 'dip-rl[{self.name}]'"
            ) from exc


def _minigrid_tile(probe: dict[str, Any], size: int) -> int:
    width, height = probe.get("grid") or (None, None)
    return max(1, size // max(width or 8, height or 8))


def _minigrid_agent_frame(env: Any, size: int) -> np.ndarray:
    """What the MiniGrid agent sees, as a picture: its own view cone (``agent_view_size`` tiles
    a side, facing up, cells it cannot see black), and below the agent the object it carries.
    One tile per autoencoder patch; the layout outside the cone is not in the frame."""
    from minigrid.core.grid import Grid

    u = env.unwrapped
    view = u.agent_view_size
    tile = size // (view + 1)
    out = np.zeros((size, size, 3), np.uint8)
    out[: view * tile, : view * tile] = u.get_pov_render(tile)
    if u.carrying is not None:
        col = view // 2
        out[view * tile : (view + 1) * tile, col * tile : (col + 1) * tile] = Grid.render_tile(
            u.carrying, tile_size=tile
        )
    return out


def _minigrid_content(env: Any, obs: Any) -> bytes:
    """A MiniGrid layout: every cell's object, colour and state, the agent's pose, the mission."""
    del obs
    pose = np.array([*env.agent_pos, env.agent_dir], np.int64)
    return env.grid.encode().tobytes() + pose.tobytes() + str(env.mission).encode()


MINIGRID = Family(
    name="minigrid",
    prefixes=("MiniGrid-", "BabyAI-"),
    module="minigrid",
    action_names=("left", "right", "forward", "pickup", "drop", "toggle", "done"),
    metric="return",
    success_threshold=0.1,
    question="Which clip gets closer to reaching the green goal square?",
    expert="dip_core.envs.minigrid.expert:MiniGridExpert",
    pad_frames=True,
    # The whole grid, one tile per patch: tiles of size // grid px, no view-cone highlight.
    make_kwargs=lambda probe, size: {"tile_size": _minigrid_tile(probe, size), "highlight": False},
    patch_size=_minigrid_tile,
    default_view="agent",
    agent_frame=_minigrid_agent_frame,
    content_key=_minigrid_content,
)
"""MiniGrid and BabyAI: frames are the agent's own view (:func:`_minigrid_agent_frame`, one tile
per autoencoder patch); ``view="full"`` draws the whole grid at ``size // grid`` px per tile
(padded to ``size``) instead. With the whole grid the reward model told demos from the agent by
their layouts: DoorKey-8x8, 40k steps, seed 0, validation layouts: DIP-RL reached the goal in
39% of episodes (greedy 7%) with full frames, 94% (greedy 57%) with the agent's view. The env's reward is ``1 - 0.9 * steps /
max_steps`` on reaching the goal and 0 otherwise, so any success scores at least 0.1."""

GENERIC = Family(name="generic")

FAMILIES: tuple[Family, ...] = (MINIGRID,)


def family_of(env_id: str) -> Family:
    """The family of ``env_id`` (``GENERIC`` when none matches)."""
    for fam in FAMILIES:
        if fam.matches(env_id):
            return fam
    return GENERIC


def load_expert(task: TaskSpec, env: Any, *, noise: float, rng: np.random.Generator) -> Any:
    """The task's scripted expert for ``env``; a clear error when the task has none."""
    if task.expert is None:
        raise ValueError(
            f"env {task.env_id!r} has no scripted expert: bring demonstrations instead (dip-rl"
            " demos import-minari, or a dataset folder in field 'demos')"
        )
    module, _, name = task.expert.partition(":")
    cls = getattr(importlib.import_module(module), name)
    return cls.for_env(env, noise=noise, rng=rng)
