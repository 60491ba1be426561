"""WoodPickaxe on Crafter: collect wood, place a table, make a wood pickaxe (a chain of stages).

The same worlds as TreeChop (the world cache, the training pool, the held-out and validation
sets: :class:`~dip_core.envs.treechop.env.CrafterConfig`), with the learner's reward always 0 and
the task reward only in ``info["task_reward"]``: +1 the first time the episode reaches each stage,

1. **wood**: ``WOOD_NEEDED`` wood collected in all (what the table and the pickaxe use, read from
   Crafter's recipes: 2 + 1 in Crafter 1.8),
2. **table**: a table placed,
3. **pickaxe**: a wood pickaxe made (it needs a table within one cell, diagonals included),

so the episode's summed task reward, ``info["stages"]``, is 0-3 and the episode succeeds (and
terminates) once the pickaxe is made. A table placed with two wood before the third is
collected counts as stage 2 alone; the pickaxe needs all three wood in every order, so success is
always 3 stages. The actions are TreeChop's six and the two the chain needs: ``place_table`` and
``make_wood_pickaxe``.

Example:
    >>> import gymnasium as gym
    >>> import dip_core  # registers the env
    >>> env = gym.make("dip_core/WoodPickaxe-v0", worlds="fixed")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, env.action_space.n, info["stages"], info["success"]
    ((64, 64, 3), 8, 0, False)
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import Field

from dip_core.envs.treechop.env import CrafterConfig, CrafterEnv
from dip_core.envs.woodpickaxe.recipes import (
    ACTION_NAMES,
    CRAFTER_ACTIONS,
    PICKAXE_WOOD,
    TABLE_WOOD,
    WOOD_NEEDED,
)
from dip_core.registration import WOODPICKAXE_ID
from dip_core.task import TaskSpec

STAGES: tuple[str, ...] = ("wood", "table", "pickaxe")
"""The stages, in the order the chain reaches them."""


class WoodPickaxeConfig(CrafterConfig):
    """Settings of the WoodPickaxe task (TreeChop's worlds and splits). Frozen."""

    id: Literal["dip_core/WoodPickaxe-v0"] = WOODPICKAXE_ID
    """The Gymnasium id (this config's kind)."""
    max_steps: int = Field(100, gt=0)
    """Time limit: the episode is truncated after this many steps. On the 100 held-out worlds
    the scripted expert with the demos' noise (0.1) made the pickaxe in 500 of 500 episodes
    within 100 steps (a median 15 steps, at most 41) and a uniform random policy in 7 of 1,000
    (0.7%; 1.5% within 120 steps, 3.0% within 150): docs/woodpickaxe.md."""
    terminate_on_success: bool = True
    """End the episode once the pickaxe is made. Off (``diverse()``): play on to the time limit,
    so frames show the pickaxe held."""

    @classmethod
    def env_class(cls) -> type[WoodPickaxeEnv]:
        return WoodPickaxeEnv

    def task(self) -> TaskSpec:
        return TaskSpec(
            env_id=self.id,
            env_kwargs=self.model_dump(mode="json", exclude={"id"}),
            action_names=ACTION_NAMES,
            metric="stages",
            success_threshold=float(len(STAGES)),
            question="Which clip gets closer to making a wood pickaxe?",
            expert="dip_core.envs.woodpickaxe.expert:WoodPickaxeExpert",
        )

    def make_expert(self, env: WoodPickaxeEnv, *, noise: float, rng: np.random.Generator):
        from dip_core.envs.woodpickaxe.expert import WoodPickaxeExpert

        return WoodPickaxeExpert.for_env(env, noise=noise, rng=rng)

    def demo_identity(self) -> dict[str, Any]:
        """Settings demos must have been recorded with (worlds and goal) to train this task."""
        return self._worlds_identity() | {
            "peaceful": self.peaceful,
            "terminate_on_success": self.terminate_on_success,
        }

    def diverse(self) -> WoodPickaxeConfig:
        """Non-task play for the autoencoder: longer episodes that go on after the pickaxe, so
        frames show tables placed and the pickaxe held (the noisy expert chops on)."""
        return self.model_copy(update={"max_steps": 250, "terminate_on_success": False})

    def worlds_record(self) -> dict[str, Any]:
        return super().worlds_record() | {"stages": list(STAGES), "wood_needed": WOOD_NEEDED}


class WoodPickaxeEnv(CrafterEnv):
    """Gymnasium env: WoodPickaxe on Crafter. See the module docstring; the arguments are
    :class:`~dip_core.envs.treechop.env.CrafterEnv`'s. ``info`` adds ``stages`` (0-3),
    ``success`` (pickaxe made), ``wood`` (wood held) and ``tables`` (tables placed)."""

    config_class = WoodPickaxeConfig
    action_names = ACTION_NAMES
    crafter_actions = CRAFTER_ACTIONS
    config: WoodPickaxeConfig

    def _begin_task(self) -> None:
        self._stages = 0

    def _reached(self) -> tuple[bool, bool, bool]:
        assert self._player is not None
        done = self._player.achievements
        return (
            done["collect_wood"] >= WOOD_NEEDED,
            done["place_table"] >= 1,
            done["make_wood_pickaxe"] >= 1,
        )

    def _progress(self) -> tuple[float, bool]:
        reached = self._reached()
        stages = sum(reached)
        task_reward = float(stages - self._stages)
        self._stages = stages
        return task_reward, reached[-1] and self.config.terminate_on_success

    def _task_info(self) -> dict[str, Any]:
        assert self._player is not None
        return {
            "stages": self._stages,
            "success": self._reached()[-1],
            "wood": int(self._player.inventory["wood"]),
            "tables": int(self._player.achievements["place_table"]),
        }


__all__ = [
    "ACTION_NAMES", "CRAFTER_ACTIONS", "PICKAXE_WOOD", "STAGES", "TABLE_WOOD", "WOOD_NEEDED",
    "WoodPickaxeConfig", "WoodPickaxeEnv",
]  # fmt: skip
