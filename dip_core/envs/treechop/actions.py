"""TreeChop's action set: what the env, its scripted expert and the WoodPickaxe task share."""

from __future__ import annotations

ACTION_NAMES: tuple[str, ...] = ("noop", "left", "right", "up", "down", "do")
"""The reduced action set, in order; index i maps to Crafter's action ``CRAFTER_ACTIONS[i]``."""
CRAFTER_ACTIONS: tuple[str, ...] = ("noop", "move_left", "move_right", "move_up", "move_down", "do")
"""Crafter's names for the six actions (Crafter's indices 0-5 are these, in this order)."""
