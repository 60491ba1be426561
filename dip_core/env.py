"""TreeChop on Crafter: collect 4 wood in a fixed world, with the task reward hidden from the learner.

The learner's reward is always 0. The task reward (+1 per log) is reported only in
``info["task_reward"]`` (and the running count in ``info["logs"]``), for evaluation, the SAC
baseline and the simulated teacher.

The world is generated once (Crafter's generator takes ~0.8 s) and a deep copy of its state is
restored at every reset (~1-2 ms); the first frame after a reset equals a fresh generation bit for
bit. Crafter picks creatures to despawn from a Python ``set``, whose order depends on memory
addresses; this env orders them by position so runs are identical across processes.

Example:
    >>> import gymnasium as gym
    >>> import dip_core  # registers the env
    >>> env = gym.make("dip_core/TreeChop-v0")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype, env.action_space.n
    ((64, 64, 3), dtype('uint8'), 6)
"""

from __future__ import annotations

import copy
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from crafter import constants, engine, objects, worldgen
from pydantic import BaseModel, ConfigDict, Field

ACTION_NAMES: tuple[str, ...] = ("noop", "left", "right", "up", "down", "do")
"""The reduced action set, in order; index i maps to Crafter's action ``CRAFTER_ACTIONS[i]``."""
CRAFTER_ACTIONS: tuple[str, ...] = ("noop", "move_left", "move_right", "move_up", "move_down", "do")
"""Crafter's names for the six actions (Crafter's indices 0-5 are these, in this order)."""

_VIEW = (9, 9)
_AREA = (64, 64)
_CHUNK = (12, 12)


class TreeChopConfig(BaseModel):
    """Settings of the TreeChop task. Frozen: a run's config is saved next to its outputs."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    world_seed: int | None = 2
    """Seed of the world generator. ``None`` generates a new world at every reset (slow, ~0.8 s),
    drawn from the env's ``np_random``: used for diverse autoencoder frames."""
    size: Literal[64, 128] = 64
    """Observation height and width in pixels (RGB uint8)."""
    max_steps: int = Field(250, gt=0)
    """Time limit: the episode is truncated after this many steps."""
    logs_target: int = Field(4, gt=0)
    """The episode terminates once this many logs are collected."""
    peaceful: bool = True
    """No zombies or skeletons, and no damage from hunger, thirst or fatigue."""
    daylight_cycle: bool = False
    """Crafter's day/night cycle (nights darken and add noise to frames). Off: always day."""


class _PeacefulPlayer(objects.Player):
    """A player whose food, drink and energy never run down."""

    def _update_life_stats(self) -> None:
        pass


class TreeChopEnv(gym.Env):
    """Gymnasium env: TreeChop on Crafter. See the module docstring.

    Args:
        config: task settings; keyword arguments override its fields
            (``gym.make("dip_core/TreeChop-v0", max_steps=100)``).
        semantic_info: add ``info["semantic"]`` (the world's material/object id map, int) and
            ``info["player_pos"]``/``info["facing"]``; used by the scripted expert, off by default
            because a heavy ``info`` slows vector envs.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        config: TreeChopConfig | None = None,
        *,
        semantic_info: bool = False,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        base = config or TreeChopConfig()
        self.config = base.model_copy(update=overrides) if overrides else base
        self.config = TreeChopConfig.model_validate(self.config.model_dump())
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}: only 'rgb_array' is supported")
        self.render_mode = render_mode
        self.semantic_info = semantic_info
        size = self.config.size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(len(ACTION_NAMES))
        self._textures = engine.Textures(constants.root / "assets")
        self._world = engine.World(_AREA, constants.materials, _CHUNK)
        self._size = np.array((size, size))
        item_rows = int(np.ceil(len(constants.items) / _VIEW[0]))
        self._local_grid = [_VIEW[0], _VIEW[1] - item_rows]
        self._item_view = engine.ItemView(self._textures, [_VIEW[0], item_rows])
        self._snapshot: tuple[engine.World, objects.Player] | None = None
        self._player: objects.Player | None = None
        self._bind_views()
        self._step_count = 0
        self._logs = 0
        self._last_obs: np.ndarray | None = None
        self.current_world_seed: int | None = None
        """Seed of the world in play (set when a world is generated)."""

    # ------------------------------------------------------------------ world state
    @property
    def material_ids(self) -> dict[str, int]:
        """Material name -> id in ``info["semantic"]`` (objects follow: player, cow, ...)."""
        return {k: v for k, v in self._world._mat_ids.items() if k is not None}

    def generate_world(self, world_seed: int) -> np.ndarray:
        """Generate a world from scratch (slow) and make it the current state; returns the frame."""
        world = engine.World(_AREA, constants.materials, _CHUNK)
        world.reset(seed=world_seed)
        player_cls = _PeacefulPlayer if self.config.peaceful else objects.Player
        player = player_cls(world, (_AREA[0] // 2, _AREA[1] // 2))
        world.add(player)
        worldgen.generate_world(world, player)
        if self.config.peaceful:
            for obj in world.objects:
                if isinstance(obj, objects.Zombie | objects.Skeleton):
                    world.remove(obj)
        self._world, self._player = world, player
        self.current_world_seed = world_seed
        self._bind_views()
        self._begin_episode()
        return self._render()

    def _bind_views(self) -> None:
        self._local_view = engine.LocalView(self._world, self._textures, self._local_grid)
        self._sem_view = engine.SemanticView(
            self._world,
            [
                objects.Player,
                objects.Cow,
                objects.Zombie,
                objects.Skeleton,
                objects.Arrow,
                objects.Plant,
            ],
        )
        # The peaceful player is drawn with the player's id.
        ids = self._sem_view._obj_ids
        ids[_PeacefulPlayer] = ids[objects.Player]

    def _begin_episode(self) -> None:
        self._step_count = 0
        self._logs = 0
        self._update_daylight()

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if self.config.world_seed is None:
            self.generate_world(int(self.np_random.integers(2**31 - 1)))
        else:
            if self._snapshot is None:
                self.generate_world(self.config.world_seed)
                self._snapshot = copy.deepcopy((self._world, self._player))
            self._world, self._player = copy.deepcopy(self._snapshot)
            self._bind_views()
            self._begin_episode()
        # Creature dynamics draw from the world's RandomState (shared by every object):
        # reseed it in place from the env's generator so ``reset(seed=s)`` fixes an episode.
        self._world.random.seed(int(self.np_random.integers(2**31 - 1)))
        self._last_obs = self._render()
        return self._last_obs, self._info(0.0)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._player is None:
            raise RuntimeError("TreeChopEnv.step() called before reset()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in Discrete({self.action_space.n})")
        player = self._player
        self._step_count += 1
        self._update_daylight()
        player.action = CRAFTER_ACTIONS[int(action)]
        reach = 2 * max(_VIEW)
        for obj in self._world.objects:
            if player.distance(obj) < reach:
                obj.update()
        if self._step_count % 10 == 0:
            for chunk, objs in self._world.chunks.items():
                self._balance_chunk(chunk, objs)
        logs = int(player.achievements["collect_wood"])
        task_reward = float(logs - self._logs)
        self._logs = logs
        terminated = logs >= self.config.logs_target or player.health <= 0
        truncated = not terminated and self._step_count >= self.config.max_steps
        self._last_obs = self._render()
        return self._last_obs, 0.0, terminated, truncated, self._info(task_reward)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return None if self._last_obs is None else self._last_obs.copy()

    def _info(self, task_reward: float) -> dict[str, Any]:
        assert self._player is not None
        info: dict[str, Any] = {
            "task_reward": task_reward,
            "logs": self._logs,
            "success": self._logs >= self.config.logs_target,
            "died": self._player.health <= 0,
        }
        if self.semantic_info:
            info["semantic"] = self._sem_view()
            info["player_pos"] = np.array(self._player.pos)
            info["facing"] = np.array(self._player.facing)
        return info

    # ------------------------------------------------------------------ Crafter internals
    def _update_daylight(self) -> None:
        if self.config.daylight_cycle:
            progress = (self._step_count / 300) % 1 + 0.3
            self._world.daylight = 1 - np.abs(np.cos(np.pi * progress)) ** 3
        else:
            self._world.daylight = 1.0

    def _render(self) -> np.ndarray:
        assert self._player is not None
        unit = self._size // np.array(_VIEW)
        canvas = np.zeros((*self._size, 3), np.uint8)
        local = self._local_view(self._player, unit)
        items = self._item_view(self._player.inventory, unit)
        view = np.concatenate([local, items], 1)
        border = (self._size - unit * np.array(_VIEW)) // 2
        (x, y), (w, h) = border, view.shape[:2]
        canvas[x : x + w, y : y + h] = view
        return canvas.transpose((1, 0, 2))

    def _balance_chunk(self, chunk: tuple[int, int, int, int], objs: set[Any]) -> None:
        # Same rules as crafter.Env, with hostile creatures left out in peaceful mode.
        light = self._world.daylight
        world, player = self._world, self._player
        if not self.config.peaceful:
            self._balance_object(
                chunk, objs, objects.Zombie, "grass", 6, 0, 0.3, 0.4,
                lambda pos: objects.Zombie(world, pos, player),
                lambda num, space: (0 if space < 50 else 3.5 - 3 * light, 3.5 - 3 * light),
            )  # fmt: skip
            self._balance_object(
                chunk, objs, objects.Skeleton, "path", 7, 7, 0.1, 0.1,
                lambda pos: objects.Skeleton(world, pos, player),
                lambda num, space: (0 if space < 6 else 1, 2),
            )  # fmt: skip
        self._balance_object(
            chunk, objs, objects.Cow, "grass", 5, 5, 0.01, 0.1,
            lambda pos: objects.Cow(world, pos),
            lambda num, space: (0 if space < 30 else 1, 1.5 + light),
        )  # fmt: skip

    def _balance_object(
        self, chunk, objs, cls, material, spawn_dist, despawn_dist, spawn_prob, despawn_prob,
        ctor, target_fn,
    ) -> None:  # fmt: skip
        assert self._player is not None
        xmin, xmax, ymin, ymax = chunk
        random = self._world.random
        # Sorted by position: set order depends on memory addresses (not reproducible).
        creatures = sorted(
            (obj for obj in objs if isinstance(obj, cls)), key=lambda o: (o.pos[0], o.pos[1])
        )
        mask = self._world.mask(*chunk, material)
        target_min, target_max = target_fn(len(creatures), mask.sum())
        if len(creatures) < int(target_min) and random.uniform() < spawn_prob:
            xs = np.tile(np.arange(xmin, xmax)[:, None], [1, ymax - ymin])
            ys = np.tile(np.arange(ymin, ymax)[None, :], [xmax - xmin, 1])
            xs, ys = xs[mask], ys[mask]
            i = random.randint(0, len(xs))
            pos = np.array((xs[i], ys[i]))
            empty = self._world[pos][1] is None
            away = self._player.distance(pos) >= spawn_dist
            if empty and away:
                self._world.add(ctor(pos))
        elif len(creatures) > int(target_max) and random.uniform() < despawn_prob:
            obj = creatures[random.randint(0, len(creatures))]
            if self._player.distance(obj.pos) >= despawn_dist:
                self._world.remove(obj)


def make_env(config: TreeChopConfig | None = None, **kwargs: Any) -> TreeChopEnv:
    """Build a TreeChop env (the plain class, without Gymnasium's checker wrappers)."""
    return TreeChopEnv(config, **kwargs)


def make_vector_env(
    num_envs: int,
    config: TreeChopConfig | None = None,
    *,
    mode: Literal["sync", "async"] = "async",
) -> gym.vector.VectorEnv:
    """A Gymnasium vector env of ``num_envs`` TreeChop copies (``async``: one process each).

    Episodes auto-reset at the next step (Gymnasium's default next-step autoreset).
    """
    cfg = config or TreeChopConfig()
    fns = [lambda: TreeChopEnv(cfg) for _ in range(num_envs)]
    if mode == "async":
        return gym.vector.AsyncVectorEnv(fns, context="spawn")
    return gym.vector.SyncVectorEnv(fns)


__all__ = [
    "ACTION_NAMES",
    "CRAFTER_ACTIONS",
    "TreeChopConfig",
    "TreeChopEnv",
    "make_env",
    "make_vector_env",
]
