"""Any registered Gymnasium env with image frames and discrete actions, as a DIP-RL task.

``GymEnvConfig(id=..., kwargs=...)`` makes ``gym.make(id, **kwargs)`` and wraps it so it looks
like every other task to the trainer:

1. :class:`Frames`: the observation becomes an ``size`` x ``size`` x 3 uint8 frame. ``pixels``
   says where frames come from: ``obs`` (the env's own observation, which must be H x W x 3
   uint8), ``render`` (``env.render()`` with ``render_mode="rgb_array"``, for envs whose
   observation is not a picture, such as MiniGrid's symbolic grid), ``auto`` (``obs`` when the
   observation space is such an image, else ``render``). A frame of another size is resized
   (area interpolation), or padded at the bottom and right when the family asks for it (pixel art
   stays aligned to its tiles).
2. :class:`HiddenReward`: the env's reward moves to ``info["task_reward"]``; the learner gets 0.
3. :class:`Layouts`: every reset plays a layout drawn from a training pool of reset seeds, or the
   layout ``options={"world_seed": s}`` names. The env must generate its layout from its reset
   seed, as Gymnasium asks of every env; ``env.reset(seed=s)`` is what plays layout ``s``. The
   training, validation and held-out splits are kept apart by *content*, not by seed
   (:mod:`dip_core.envs.layouts`): no training seed plays a held-out or validation layout.

Families (:mod:`dip_core.envs.families`) fill in what an id alone does not say: action names, the
success threshold, the question people are asked, a scripted expert, and the frame layout.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from typing import Any, Literal

import cv2
import gymnasium as gym
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

import dip_core.envs.families as families
import dip_core.envs.layouts as layouts
from dip_core.envs.seeds import Split, check_disjoint
from dip_core.task import TaskSpec


class GymEnvConfig(BaseModel):
    """A Gymnasium env as a task: the id, its kwargs, frames and the train / held-out layouts."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: str
    """Registered Gymnasium id (``gym.make(id, **kwargs)``); import its package first, or name
    it as ``module:Id`` (Gymnasium imports ``module``)."""
    kwargs: dict[str, Any] = {}
    """Keyword arguments of ``gym.make`` (JSON values)."""
    size: int = Field(64, ge=8)
    """Frame height and width the learner sees (pixels)."""
    pixels: Literal["auto", "obs", "render"] = "auto"
    """Where frames come from: the observation, ``env.render()``, or ``auto`` (see the module)."""
    view: Literal["full", "agent"] | None = None
    """``full``: the frames above. ``agent``: the family's agent-centred frame (MiniGrid: the
    agent's own view cone and what it carries), which the policy and the reward model both
    read; a reward model reading a whole frame can tell a demo from the agent by its layout.
    ``None``: the family's default (:attr:`frame_view`)."""
    train_layouts: int = Field(1000, ge=1)
    """Training pool: this many reset seeds from ``train_seed_start`` on, passing over any
    whose layout is a held-out or validation one."""
    train_seed_start: int = Field(10_000, ge=0)
    heldout_layouts: int = Field(100, ge=1)
    """Held-out evaluation layouts, all different: reset seeds from ``heldout_seed_start`` on
    (repeats passed over); never trained on, and reported once per decision."""
    heldout_seed_start: int = Field(1_000_000, ge=0)
    validation_layouts: int = Field(100, ge=1)
    """Validation layouts, all different and none a held-out one: reset seeds from
    ``validation_seed_start`` on. Tuning and model selection read these, not the held-out ones."""
    validation_seed_start: int = Field(2_000_000, ge=0)
    split_by: Literal["content", "seed"] = "content"
    """How the splits are kept apart. ``content`` (default): no training seed plays a held-out
    or validation layout, and each evaluation layout is played once. ``seed``: seed ranges only,
    for an env whose initial states do not differ by seed (a held-out layout may then be a
    training one: the summary says so)."""
    fixed_layout: int | None = None
    """Train on this one layout only (the paper's fixed-world setting); ``None``: the pool."""
    split: Split = "train"
    """Which layouts a reset draws from when no layout is named."""
    action_names: tuple[str, ...] | None = None
    """Names of the actions; ``None``: the family's (else ``a0``, ``a1``, ...)."""
    metric: str | None = None
    """Name of the episode metric (summed env reward); ``None``: the family's or ``return``."""
    success_threshold: float | None = None
    """An episode succeeds at this metric; ``None``: the family's, else the env spec's
    ``reward_threshold``."""
    question: str | None = None
    """What people are asked in the labeler; ``None``: the family's."""

    @model_validator(mode="after")
    def _disjoint(self) -> GymEnvConfig:
        # The seeds each split may scan (layouts.SCAN_FACTOR times its size) must not overlap.
        def scanned(start: int, count: int) -> range:
            return range(start, start + layouts.SCAN_FACTOR * count)

        train = (
            range(self.fixed_layout, self.fixed_layout + 1)
            if self.fixed_layout is not None
            else scanned(self.train_seed_start, self.train_layouts)
        )
        held = scanned(self.heldout_seed_start, self.heldout_layouts)
        val = scanned(self.validation_seed_start, self.validation_layouts)
        fix = "train_seed_start, validation_seed_start, heldout_seed_start or fixed_layout"
        check_disjoint(train, held, what="layouts", fix=fix)
        check_disjoint(train, val, what="layouts", fix=fix, other="validation")
        check_disjoint(val, held, what="layouts", fix=fix, first="validation")
        return self

    # ------------------------------------------------------------------ layouts
    @property
    def splits(self) -> layouts.LayoutSplits:
        """The three splits, kept apart by content (computed once per process)."""
        return _splits(self.model_dump_json(exclude={"split"}))

    @property
    def train_seeds(self) -> tuple[int, ...]:
        return self.splits.train

    @property
    def validation_seeds(self) -> tuple[int, ...]:
        return self.splits.validation

    @property
    def heldout_seeds(self) -> tuple[int, ...]:
        return self.splits.heldout

    def seeds(self, split: Split) -> tuple[int, ...]:
        s = self.splits
        return {"train": s.train, "validation": s.validation, "heldout": s.heldout}[split]

    @property
    def procedural(self) -> bool:
        return self.fixed_layout is None

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        return (self.size, self.size, 3)

    # ------------------------------------------------------------------ the task
    @property
    def family(self) -> families.Family:
        return families.family_of(self.id)

    def task(self) -> TaskSpec:
        fam = self.family
        n = self._probe()["actions"]  # first: an env that does not fit says so before anything
        threshold = self.success_threshold
        if threshold is None:
            threshold = fam.success_threshold
        if threshold is None:
            threshold = gym.spec(self.id).reward_threshold
        if threshold is None:
            raise ValueError(
                f"env {self.id!r}: no success threshold is known for it; set field"
                " 'env.success_threshold' (e.g. --set env.success_threshold=1)"
            )
        names = self.action_names or fam.action_names or tuple(f"a{i}" for i in range(n))
        if len(names) != n:
            raise ValueError(
                f"env {self.id!r}: field 'env.action_names' has {len(names)} names, the action"
                f" space has {n} actions"
            )
        return TaskSpec(
            env_id=self.id,
            env_kwargs=self.kwargs,
            action_names=tuple(names),
            metric=self.metric or fam.metric,
            success_threshold=float(threshold),
            question=self.question or fam.question,
            expert=fam.expert,
        )

    def make(self, *, split: Split | None = None, expert: bool = False) -> gym.Env:
        """The wrapped env (``expert`` is accepted for symmetry: experts read ``env.unwrapped``)."""
        del expert
        probe = self._probe()
        env = gym.make(self.id, **self._make_kwargs(probe))
        env = Frames(
            env, self.size, probe["pixels"], pad=self.family.pad_frames, draw=self._agent_frame()
        )
        env = HiddenReward(env)
        return Layouts(env, self.seeds(split or self.split))

    def make_expert(self, env: gym.Env, *, noise: float, rng: np.random.Generator):
        """The family's scripted expert for ``env`` (``act(info) -> int``)."""
        return families.load_expert(self.task(), env, noise=noise, rng=rng)

    def prepare(self, *, progress: bool = True) -> None:
        """Nothing to generate ahead: layouts come from reset seeds."""
        del progress

    def demo_identity(self) -> dict[str, Any]:
        """Settings demos must have been recorded with to be used by a run of this config (the
        view only where it is not the full frame, so earlier datasets keep matching)."""
        full = self.frame_view == "full"
        return {"id": self.id, "kwargs": self.kwargs} | ({} if full else {"view": "agent"})

    def diverse(self) -> GymEnvConfig:
        """The config of non-task frames for the autoencoder (same env: random and noisy play)."""
        return self

    def worlds_record(self) -> dict[str, Any]:
        """What the summary records about the layouts (and what the content split found)."""
        held = self.heldout_seeds
        return {
            "setting": "procedural" if self.procedural else "fixed",
            "env_id": self.id,
            "train_seed_start": self.train_seeds[0],
            "heldout_seed_start": held[0],
            "heldout_seed_last": held[-1],
            "validation_seed_start": self.validation_seeds[0],
            "split_by": self.split_by,
        } | self.splits.record()

    # ------------------------------------------------------------------ helpers
    @property
    def frame_view(self) -> Literal["full", "agent"]:
        """The view in use: ``view``, or the family's default."""
        return self.view or self.family.default_view

    def _agent_frame(self):
        """The family's agent-centred frame drawer (``view="agent"``), else None."""
        if self.frame_view == "full":
            return None
        draw = self.family.agent_frame
        if draw is None:
            raise ValueError(
                f"env {self.id!r}: its family draws no agent-centred frame; set field"
                " 'env.view' to 'full'"
            )
        return draw

    def patch_size(self) -> int:
        """The autoencoder patch side that suits these frames (one tile per patch)."""
        if self.frame_view == "agent" and self.family.agent_frame is not None:
            return max(1, self.size // (self._agent_view() + 1))
        return self.family.patch_size(self._probe(), self.size)

    def _agent_view(self) -> int:
        return int(self.kwargs.get("agent_view_size", 7))

    def _make_kwargs(self, probe: dict[str, Any]) -> dict[str, Any]:
        kwargs = {**self.family.make_kwargs(probe, self.size), **self.kwargs}
        if probe["pixels"] == "render":
            kwargs.setdefault("render_mode", "rgb_array")
        return kwargs

    def _probe(self) -> dict[str, Any]:
        return _probe(self.id, json.dumps(self.kwargs, sort_keys=True), self.pixels)


@functools.lru_cache(maxsize=16)
def _splits(config_json: str) -> layouts.LayoutSplits:
    cfg = GymEnvConfig.model_validate_json(config_json)
    cfg._probe()  # an env that does not fit says so first
    if cfg.split_by == "seed":
        return layouts.by_seed(
            train=(cfg.train_seed_start, cfg.train_layouts), fixed=cfg.fixed_layout,
            validation=(cfg.validation_seed_start, cfg.validation_layouts),
            heldout=(cfg.heldout_seed_start, cfg.heldout_layouts),
        )  # fmt: skip

    return layouts.split_layouts(
        lambda: gym.make(cfg.id, **cfg.kwargs),
        cfg.family.content_key or layouts.observation_key,
        train=None if cfg.fixed_layout is not None else (cfg.train_seed_start, cfg.train_layouts),
        fixed=cfg.fixed_layout,
        validation=(cfg.validation_seed_start, cfg.validation_layouts),
        heldout=(cfg.heldout_seed_start, cfg.heldout_layouts),
    )


@functools.lru_cache(maxsize=32)
def _probe(env_id: str, kwargs_json: str, pixels: str) -> dict[str, Any]:
    """Facts about an env, read once from a throwaway instance: actions, frame source, grid."""
    kwargs = json.loads(kwargs_json)
    families.family_of(env_id).register()
    try:
        env = gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        raise ValueError(
            f"env {env_id!r}: {exc}; check field 'env.id' (import the package that registers"
            " it, or write 'package:EnvId')"
        ) from exc
    except TypeError as exc:  # the env's constructor refused a keyword argument
        raise ValueError(
            f"env {env_id!r}: {exc}; check field 'env.kwargs' (--env-kwargs): name only"
            " arguments the env's constructor takes"
        ) from exc
    try:
        space = env.action_space
        if not isinstance(space, gym.spaces.Discrete):
            raise ValueError(
                f"env {env_id!r}: action space {space} is not Discrete; DIP-RL's SAC needs"
                " discrete actions (wrap the env, e.g. with a fixed action set)"
            )
        obs_space = env.observation_space
        is_image = (
            isinstance(obs_space, gym.spaces.Box)
            and obs_space.dtype == np.uint8
            and len(obs_space.shape) == 3
            and obs_space.shape[-1] == 3
        )
        source = pixels if pixels != "auto" else ("obs" if is_image else "render")
        if source == "obs" and not is_image:
            raise ValueError(
                f"env {env_id!r}: observation space {obs_space} is not an H x W x 3 uint8"
                " image; set field 'env.pixels' to 'render' (frames from env.render())"
            )
        if source == "render" and "rgb_array" not in env.metadata.get("render_modes", []):
            raise ValueError(
                f"env {env_id!r}: observations are not images and it cannot render"
                " 'rgb_array' frames; wrap it so observations are H x W x 3 uint8"
            )
        grid = getattr(env.unwrapped, "width", None), getattr(env.unwrapped, "height", None)
        return {"actions": int(space.n), "pixels": source, "grid": grid}
    finally:
        env.close()


class Frames(gym.ObservationWrapper):
    """Observations become ``size`` x ``size`` x 3 uint8 frames (see the module docstring)."""

    def __init__(
        self, env: gym.Env, size: int, source: str, *, pad: bool = False, draw=None
    ) -> None:
        super().__init__(env)
        self.size, self.source, self.pad, self.draw = size, source, pad, draw
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)

    def observation(self, observation: Any) -> np.ndarray:
        if self.draw is not None:  # an agent-centred frame, drawn at ``size`` already
            return self.draw(self.env, self.size)
        frame = self.env.render() if self.source == "render" else observation
        return fit_frame(np.asarray(frame, np.uint8), self.size, pad=self.pad)


def fit_frame(frame: np.ndarray, size: int, *, pad: bool = False) -> np.ndarray:
    """``frame`` (H, W, 3) as (size, size, 3): as is, padded at the bottom right, or resized."""
    h, w = frame.shape[:2]
    if (h, w) == (size, size):
        return frame
    if pad and h <= size and w <= size:
        out = np.zeros((size, size, 3), np.uint8)
        out[:h, :w] = frame
        return out
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)


class HiddenReward(gym.Wrapper):
    """The env's reward goes to ``info["task_reward"]`` (evaluation only); the learner sees 0."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "task_reward": 0.0}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, 0.0, terminated, truncated, {**info, "task_reward": float(reward)}


class Layouts(gym.Wrapper):
    """Each reset plays a layout (reset seed) from ``seeds``, or the one ``options`` names.

    The first ``reset(seed=s)`` seeds the draw; later resets without a seed continue it, so a run
    is reproducible. ``info["world_seed"]`` names the layout in play.
    """

    def __init__(self, env: gym.Env, seeds: Sequence[int]) -> None:
        super().__init__(env)
        self.seeds = seeds
        self._rng = np.random.default_rng()
        self.current_world_seed: int | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng([seed, 29])
        options = dict(options or {})
        world = options.pop("world_seed", None)
        if world is None:
            world = self.seeds[int(self._rng.integers(len(self.seeds)))]
        self.current_world_seed = int(world)
        obs, info = self.env.reset(seed=int(world), options=options or None)
        return obs, {**info, "world_seed": int(world)}
