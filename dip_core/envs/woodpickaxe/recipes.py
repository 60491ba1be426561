"""WoodPickaxe's actions and the wood its chain uses, read from Crafter's recipes (``data.yaml``):
what the env and its scripted expert share."""

from __future__ import annotations

import numpy as np
from crafter import constants

from dip_core.envs.treechop import actions as treechop

ACTION_NAMES: tuple[str, ...] = (*treechop.ACTION_NAMES, "place_table", "make_wood_pickaxe")
"""TreeChop's six actions, then the two the chain needs; index i is Crafter's ``CRAFTER_ACTIONS[i]``."""
CRAFTER_ACTIONS: tuple[str, ...] = (*treechop.CRAFTER_ACTIONS, "place_table", "make_wood_pickaxe")


def _wood(uses: dict[str, int], what: str) -> int:
    if set(uses) != {"wood"}:
        raise RuntimeError(f"Crafter's {what} recipe uses {uses}: WoodPickaxe expects wood only")
    return int(uses["wood"])


TABLE_WOOD = _wood(constants.place["table"]["uses"], "table")
"""Wood a table uses (Crafter's ``data.yaml``)."""
PICKAXE_WOOD = _wood(constants.make["wood_pickaxe"]["uses"], "wood pickaxe")
"""Wood a wood pickaxe uses (it also needs a table ``nearby``: within one cell)."""
WOOD_NEEDED = TABLE_WOOD + PICKAXE_WOOD
"""Wood the whole chain uses: the first stage."""


def table_nearby(tables: np.ndarray, cell) -> bool:
    """Whether a ``tables`` cell (a mask of the semantic map) lies within one cell of ``cell``,
    diagonals included: Crafter's ``nearby`` for making a wood pickaxe."""
    x, y = int(cell[0]), int(cell[1])
    return bool(tables[max(x - 1, 0) : x + 2, max(y - 1, 0) : y + 2].any())
