"""TreeChop on Crafter: collect 4 wood, with the task reward hidden from the learner.

The learner's reward is always 0. The task reward (+1 per log) is reported only in
``info["task_reward"]`` (and the running count in ``info["logs"]``), for evaluation, the SAC
baseline and the simulated teacher.

Two settings of the worlds (``TreeChopConfig.worlds``):

- ``procedural`` (default): every episode is played in a world drawn from a pool of
  ``train_worlds`` training worlds (seeds ``train_seed_start`` on). A disjoint set of
  ``heldout_worlds`` held-out worlds (seeds ``heldout_seed_start`` on) is for evaluation only:
  ``split="heldout"`` draws from it, and ``reset(options={"world_seed": s})`` plays world ``s``.
- ``fixed``: the paper's setting, one world (``world_seed``) in every episode.

Worlds come from :mod:`dip_core.envs.treechop.worlds`: generated once, cached on disk, and unpickled fresh at
each reset (~0.3 ms); the first frame after a reset equals a fresh generation bit for bit. Crafter
picks creatures to despawn from a Python ``set``, whose order depends on memory addresses; this env
orders them by position so runs are identical across processes.

:class:`CrafterConfig` and :class:`CrafterEnv` hold what every Crafter task shares (the worlds and
their splits, frames, Crafter's dynamics); a task subclasses both with its actions, its progress
(the task reward) and its end (TreeChop here, ``dip_core.envs.woodpickaxe`` a longer chain).

Example:
    >>> import gymnasium as gym
    >>> import dip_core  # registers the env
    >>> env = gym.make("dip_core/TreeChop-v0", worlds="fixed")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype, env.action_space.n, info["world_seed"]
    ((64, 64, 3), dtype('uint8'), 6, 2)
"""

from __future__ import annotations

from typing import Any, Literal

import gymnasium as gym
import numpy as np
from crafter import constants, engine, objects
from pydantic import BaseModel, ConfigDict, Field, model_validator

from dip_core.envs.seeds import check_disjoint
from dip_core.envs.treechop import worlds
from dip_core.envs.treechop.actions import ACTION_NAMES, CRAFTER_ACTIONS
from dip_core.envs.treechop.worlds import AREA as _AREA
from dip_core.envs.treechop.worlds import CHUNK as _CHUNK
from dip_core.envs.treechop.worlds import PeacefulPlayer as _PeacefulPlayer
from dip_core.registration import TREECHOP_ID
from dip_core.run import paths
from dip_core.task import TaskSpec

_VIEW = (9, 9)


class CrafterConfig(BaseModel):
    """Settings every Crafter task shares: the worlds and their splits, frames, the time limit.
    A task subclasses it with its ``id`` (a ``Literal``), its time limit and its goal. Frozen: a
    run's config is saved next to its outputs."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str
    """The Gymnasium id (this config's kind: other envs use ``GymEnvConfig``)."""
    worlds: Literal["procedural", "fixed"] = "procedural"
    """``procedural``: a world drawn from the training pool at every reset; ``fixed``: the
    paper's setting, world ``world_seed`` in every episode."""
    world_seed: int = 2
    """The world of the ``fixed`` setting."""
    train_worlds: int = Field(1000, ge=1)
    """Size of the training pool (``procedural``): seeds ``train_seed_start`` and up."""
    train_seed_start: int = Field(10_000, ge=0)
    heldout_worlds: int = Field(100, ge=1)
    """Size of the held-out evaluation set: seeds ``heldout_seed_start`` and up. Never trained on."""
    heldout_seed_start: int = Field(1_000_000, ge=0)
    validation_worlds: int = Field(100, ge=1)
    """Size of the validation set: seeds ``validation_seed_start`` and up, never trained on.
    Tuning and model selection read these, so the held-out figure is reported once."""
    validation_seed_start: int = Field(2_000_000, ge=0)
    split: Literal["train", "validation", "heldout"] = "train"
    """Which worlds a ``procedural`` reset draws from (``heldout`` / ``validation`` for
    evaluation)."""
    world_cache: str | None = paths.WORLDS
    """Folder of generated worlds (shared by every run and every Crafter task: a world's state
    does not depend on the task); ``None`` keeps them in memory only."""
    size: Literal[64, 128] = 64
    """Observation height and width in pixels (RGB uint8)."""
    max_steps: int = Field(150, gt=0)
    """Time limit: the episode is truncated after this many steps."""
    peaceful: bool = True
    """No zombies or skeletons, and no damage from hunger, thirst or fatigue."""
    daylight_cycle: bool = False
    """Crafter's day/night cycle (nights darken and add noise to frames). Off: always day."""

    @model_validator(mode="after")
    def _disjoint(self) -> CrafterConfig:
        fix = "train_seed_start, validation_seed_start, heldout_seed_start or world_seed"
        check_disjoint(self.train_seeds, self.heldout_seeds, what="worlds", fix=fix)
        check_disjoint(
            self.train_seeds, self.validation_seeds, what="worlds", fix=fix, other="validation"
        )
        check_disjoint(
            self.validation_seeds, self.heldout_seeds, what="worlds", fix=fix, first="validation"
        )
        return self

    @property
    def train_seeds(self) -> range:
        """World seeds of training (the pool, or the one fixed world)."""
        if self.worlds == "fixed":
            return range(self.world_seed, self.world_seed + 1)
        return range(self.train_seed_start, self.train_seed_start + self.train_worlds)

    @property
    def heldout_seeds(self) -> range:
        return range(self.heldout_seed_start, self.heldout_seed_start + self.heldout_worlds)

    @property
    def validation_seeds(self) -> range:
        return range(
            self.validation_seed_start, self.validation_seed_start + self.validation_worlds
        )

    def seeds(self, split: Literal["train", "validation", "heldout"]) -> range:
        if split == "train":
            return self.train_seeds
        return self.validation_seeds if split == "validation" else self.heldout_seeds

    # ------------------------------------------------------------------ the task protocol
    # The same methods as ``dip_core.envs.gym_env.GymEnvConfig``: the trainer, evaluation and
    # recording see any env through them. A task adds ``task()``, ``make_expert()``,
    # ``demo_identity()`` and ``diverse()``, and names its env class in ``env_class()``.
    @property
    def procedural(self) -> bool:
        return self.worlds == "procedural"

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return (self.size, self.size, 3)

    @classmethod
    def env_class(cls) -> type[CrafterEnv]:
        raise NotImplementedError

    def make(
        self,
        *,
        split: Literal["train", "validation", "heldout"] | None = None,
        expert: bool = False,
    ) -> CrafterEnv:
        """The env (``expert``: with the semantic info the scripted expert plans on)."""
        cfg = self if split is None else self.model_copy(update={"split": split})
        return self.env_class()(cfg, semantic_info=expert)

    def prepare(self, *, progress: bool = True) -> None:
        """Generate (once, in parallel, cached on disk) every world a run may play, and check
        that no training world is a held-out or validation world by content (the seeds
        differ; the content split asks that the terrain does too)."""
        seeds = [*self.train_seeds, *self.validation_seeds, *self.heldout_seeds]
        worlds.ensure_worlds(self.world_cache, self.peaceful, seeds, progress=progress)
        worlds.check_content_disjoint(
            self.world_cache, self.peaceful, self.train_seeds,
            [*self.validation_seeds, *self.heldout_seeds],
        )  # fmt: skip

    def _worlds_identity(self) -> dict[str, Any]:
        """The world settings demos must have been recorded with."""
        keys = ("worlds",) + (("world_seed",) if self.worlds == "fixed" else ("train_seed_start",))
        return {k: getattr(self, k) for k in keys}

    def worlds_record(self) -> dict[str, Any]:
        """What the summary records about the worlds."""
        held = self.heldout_seeds
        return {
            "setting": self.worlds,
            "env_id": self.id,
            "world_seed": self.world_seed if self.worlds == "fixed" else None,
            "train_worlds": len(self.train_seeds),
            "train_seed_start": self.train_seeds.start,
            "heldout_seed_start": held.start,
            "heldout_seed_last": held[-1],
            "validation_seed_start": self.validation_seeds.start,
            "validation_worlds": len(self.validation_seeds),
            "split_by": "content",
            "max_steps": self.max_steps,
        }


class TreeChopConfig(CrafterConfig):
    """Settings of the TreeChop task. Frozen: a run's config is saved next to its outputs."""

    id: Literal["dip_core/TreeChop-v0"] = TREECHOP_ID
    """The Gymnasium id (this config's kind: other envs use ``GymEnvConfig``)."""
    max_steps: int = Field(150, gt=0)
    """Time limit: the episode is truncated after this many steps. On the 100 held-out worlds a
    uniform random policy reaches 4 logs in 19% of episodes within 250 steps, 6% within 150 (the
    expert needs a median 16); the paper's fixed-world table used 250 (world 2 is harder:
    random 1% at 250)."""
    logs_target: int = Field(4, gt=0)
    """The episode terminates once this many logs are collected."""

    @classmethod
    def env_class(cls) -> type[TreeChopEnv]:
        return TreeChopEnv

    def task(self) -> TaskSpec:
        return TaskSpec(
            env_id=self.id,
            env_kwargs=self.model_dump(mode="json", exclude={"id"}),
            action_names=ACTION_NAMES,
            metric="logs",
            success_threshold=float(self.logs_target),
            question="Which clip is closer to chopping trees well?",
            expert="dip_core.envs.treechop.expert:TreeChopExpert",
        )

    def make_expert(self, env: TreeChopEnv, *, noise: float, rng: np.random.Generator):
        from dip_core.envs.treechop.expert import TreeChopExpert  # the expert imports this module

        return TreeChopExpert.for_env(env, noise=noise, rng=rng)

    def demo_identity(self) -> dict[str, Any]:
        """Settings demos must have been recorded with (worlds and goal) to train this task."""
        keys = ("worlds", "logs_target", "peaceful")
        keys += ("world_seed",) if self.worlds == "fixed" else ("train_seed_start",)
        return {k: getattr(self, k) for k in keys}

    def diverse(self) -> TreeChopConfig:
        """Non-task play for the autoencoder: longer episodes that go on to 9 logs, so frames
        show chopped trees and wood in the inventory."""
        return self.model_copy(update={"max_steps": 200, "logs_target": 9})

    def worlds_record(self) -> dict[str, Any]:
        record = super().worlds_record()
        max_steps = record.pop("max_steps")
        return record | {"logs_target": self.logs_target, "max_steps": max_steps}


class CrafterEnv(gym.Env):
    """Gymnasium env: a Crafter task. See the module docstring. A task subclasses it with its
    config class, its actions and :meth:`_progress` (the task reward and the episode's end).

    Args:
        config: task settings; keyword arguments override its fields
            (``gym.make("dip_core/TreeChop-v0", max_steps=100)``).
        semantic_info: add ``info["semantic"]`` (the world's material/object id map, int) and
            ``info["player_pos"]``/``info["facing"]``; used by the scripted expert, off by default
            because a heavy ``info`` slows vector envs.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    config_class: type[CrafterConfig] = CrafterConfig
    action_names: tuple[str, ...] = ()
    """The task's actions, by index."""
    crafter_actions: tuple[str, ...] = ()
    """Crafter's name of each action (``player.action``)."""

    def __init__(
        self,
        config: CrafterConfig | None = None,
        *,
        semantic_info: bool = False,
        render_mode: str | None = None,
        **overrides: Any,
    ) -> None:
        base = config or self.config_class()
        self.config = base.model_copy(update=overrides) if overrides else base
        self.config = self.config_class.model_validate(self.config.model_dump())
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}: only 'rgb_array' is supported")
        self.render_mode = render_mode
        self.semantic_info = semantic_info
        size = self.config.size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
        self.action_space = gym.spaces.Discrete(len(self.action_names))
        self._textures = engine.Textures(constants.root / "assets")
        self._world = engine.World(_AREA, constants.materials, _CHUNK)
        self._size = np.array((size, size))
        item_rows = int(np.ceil(len(constants.items) / _VIEW[0]))
        self._local_grid = [_VIEW[0], _VIEW[1] - item_rows]
        self._item_view = engine.ItemView(self._textures, [_VIEW[0], item_rows])
        self._bank = worlds.bank(self.config.world_cache, self.config.peaceful)
        self._player: objects.Player | None = None
        self._bind_views()
        self._step_count = 0
        self._begin_task()
        self._last_obs: np.ndarray | None = None
        self.current_world_seed: int | None = None
        """Seed of the world in play (set when a world is generated)."""

    # ------------------------------------------------------------------ the task
    def _begin_task(self) -> None:
        """Reset the task's progress at the start of an episode."""

    def _progress(self) -> tuple[float, bool]:
        """After a step: the task reward it earned, and whether the task is done (terminates)."""
        raise NotImplementedError

    def _task_info(self) -> dict[str, Any]:
        """The task's entries of ``info`` (its progress, and ``success``)."""
        return {}

    # ------------------------------------------------------------------ world state
    @property
    def material_ids(self) -> dict[str, int]:
        """Material name -> id in ``info["semantic"]`` (objects follow: player, cow, ...)."""
        return {k: v for k, v in self._world._mat_ids.items() if k is not None}

    def generate_world(self, world_seed: int) -> np.ndarray:
        """Generate a world from scratch (slow, never cached) and play it; returns the frame."""
        self._world, self._player = worlds.generate(world_seed, self.config.peaceful)
        return self._enter(world_seed)

    def load_world(self, world_seed: int) -> np.ndarray:
        """Play a fresh copy of world ``world_seed`` from the cache; returns the first frame."""
        self._world, self._player = self._bank.load(world_seed)
        return self._enter(world_seed)

    def _enter(self, world_seed: int) -> np.ndarray:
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
        self._begin_task()
        self._update_daylight()

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.load_world(self._pick_world(options))
        # Creature dynamics draw from the world's RandomState (shared by every object):
        # reseed it in place from the env's generator so ``reset(seed=s)`` fixes an episode.
        self._world.random.seed(int(self.np_random.integers(2**31 - 1)))
        self._last_obs = self._render()
        return self._last_obs, self._info(0.0)

    def _pick_world(self, options: dict[str, Any] | None) -> int:
        if options and options.get("world_seed") is not None:
            return int(options["world_seed"])
        cfg = self.config
        if cfg.worlds == "fixed" and cfg.split == "train":
            return cfg.world_seed
        pool = cfg.seeds(cfg.split)
        return pool[int(self.np_random.integers(len(pool)))]

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._player is None:
            raise RuntimeError(f"{type(self).__name__}.step() called before reset()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in Discrete({self.action_space.n})")
        player = self._player
        self._step_count += 1
        self._update_daylight()
        player.action = self.crafter_actions[int(action)]
        reach = 2 * max(_VIEW)
        for obj in self._world.objects:
            if player.distance(obj) < reach:
                obj.update()
        if self._step_count % 10 == 0:
            for chunk, objs in self._world.chunks.items():
                self._balance_chunk(chunk, objs)
        task_reward, done = self._progress()
        terminated = done or player.health <= 0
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
            **self._task_info(),
            "died": self._player.health <= 0,
            "world_seed": self.current_world_seed,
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


class TreeChopEnv(CrafterEnv):
    """Gymnasium env: TreeChop on Crafter (collect ``logs_target`` wood). See the module
    docstring and :class:`CrafterEnv` for the arguments."""

    config_class = TreeChopConfig
    action_names = ACTION_NAMES
    crafter_actions = CRAFTER_ACTIONS
    config: TreeChopConfig

    def _begin_task(self) -> None:
        self._logs = 0

    def _progress(self) -> tuple[float, bool]:
        assert self._player is not None
        logs = int(self._player.achievements["collect_wood"])
        task_reward = float(logs - self._logs)
        self._logs = logs
        return task_reward, logs >= self.config.logs_target

    def _task_info(self) -> dict[str, Any]:
        return {"logs": self._logs, "success": self._logs >= self.config.logs_target}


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
    "CrafterConfig",
    "CrafterEnv",
    "TreeChopConfig",
    "TreeChopEnv",
    "make_env",
    "make_vector_env",
]
