"""Gymnasium registration of the project's environments."""

from __future__ import annotations

import gymnasium as gym

TREECHOP_ID = "dip_core/TreeChop-v0"


def register_envs() -> None:
    """Register ``dip_core/TreeChop-v0`` (idempotent)."""
    if TREECHOP_ID not in gym.registry:
        gym.register(id=TREECHOP_ID, entry_point="dip_core.envs.treechop.env:TreeChopEnv")
