"""Gymnasium registration of the project's environments."""

from __future__ import annotations

import gymnasium as gym

TREECHOP_ID = "dip_core/TreeChop-v0"
WOODPICKAXE_ID = "dip_core/WoodPickaxe-v0"
CRAFTER_IDS = (TREECHOP_ID, WOODPICKAXE_ID)
"""The Crafter tasks: their configs are their own (``CrafterConfig``), not ``GymEnvConfig``."""


def register_envs() -> None:
    """Register ``dip_core/TreeChop-v0`` and ``dip_core/WoodPickaxe-v0`` (idempotent)."""
    if TREECHOP_ID not in gym.registry:
        gym.register(id=TREECHOP_ID, entry_point="dip_core.envs.treechop.env:TreeChopEnv")
    if WOODPICKAXE_ID not in gym.registry:
        gym.register(id=WOODPICKAXE_ID, entry_point="dip_core.envs.woodpickaxe.env:WoodPickaxeEnv")
