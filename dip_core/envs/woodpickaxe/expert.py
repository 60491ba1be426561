"""A scripted WoodPickaxe expert that plans on the semantic map, stage by stage.

1. While it holds less wood than what is left of the chain needs (the table's and the pickaxe's
   before a table stands, the pickaxe's after), it chops as the TreeChop expert does (walk to the
   nearest tree, face it, ``do``).
2. With enough wood and no table yet, it places one on the cell it faces (a chopped tree leaves
   grass there, so this is usually the next step), or first steps to where it can.
3. With a table within one cell (Crafter's ``nearby``), it makes the pickaxe; a table further
   away (one placed by a noisy step) it walks back to.

After the pickaxe (episodes that go on, ``terminate_on_success=False``) it chops on. ``noise``
replaces the planned action by a uniformly random one at that rate, as the TreeChop expert's.
The expert needs ``info["semantic"]``, ``info["player_pos"]`` and ``info["facing"]`` (the env
built with ``semantic_info=True``) and the env's ``info["wood"]`` and ``info["success"]``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from dip_core.envs.treechop.expert import TreeChopExpert
from dip_core.envs.woodpickaxe.recipes import (
    ACTION_NAMES,
    PICKAXE_WOOD,
    WOOD_NEEDED,
    table_nearby,
)

if TYPE_CHECKING:  # the env builds its expert: importing it here would be a cycle
    from dip_core.envs.woodpickaxe.env import WoodPickaxeEnv

_MOVES: dict[tuple[int, int], int] = {
    (-1, 0): ACTION_NAMES.index("left"),
    (1, 0): ACTION_NAMES.index("right"),
    (0, -1): ACTION_NAMES.index("up"),
    (0, 1): ACTION_NAMES.index("down"),
}
_NOOP = ACTION_NAMES.index("noop")
_PLACE = ACTION_NAMES.index("place_table")
_MAKE = ACTION_NAMES.index("make_wood_pickaxe")


class WoodPickaxeExpert:
    """Chop to ``WOOD_NEEDED`` wood, place a table, make the pickaxe (see the module docstring).

    Args:
        material_ids: material name -> id in the semantic map (``WoodPickaxeEnv.material_ids``).
        noise: probability of a uniformly random action instead of the planned one.
        rng: random generator for the noise.
    """

    def __init__(
        self, material_ids: Mapping[str, int], *, noise: float = 0.0, rng: np.random.Generator
    ) -> None:
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise={noise}: expected a probability in [0, 1]")
        ids = material_ids
        self._chopper = TreeChopExpert(ids, rng=rng)  # its six actions are this env's first six
        self._table = ids["table"]
        self._free = np.array([ids["grass"], ids["sand"], ids["path"]])
        """Cells the player walks on, and where a table may stand (with no creature on them)."""
        self.noise = noise
        self.rng = rng

    @classmethod
    def for_env(
        cls, env: WoodPickaxeEnv, *, noise: float = 0.0, rng: np.random.Generator
    ) -> WoodPickaxeExpert:
        """An expert for ``env``, which must be built with ``semantic_info=True``."""
        if not env.semantic_info:
            raise ValueError("WoodPickaxeExpert needs an env built with semantic_info=True")
        return cls(env.material_ids, noise=noise, rng=rng)

    def act(self, info: dict[str, Any]) -> int:
        """The next action given the latest ``info`` (from ``reset`` or ``step``)."""
        if self.noise and self.rng.random() < self.noise:
            return int(self.rng.integers(len(ACTION_NAMES)))
        return self.plan(
            info["semantic"],
            tuple(info["player_pos"]),
            tuple(info["facing"]),
            wood=int(info["wood"]),
            done=bool(info["success"]),
        )

    def plan(
        self,
        semantic: np.ndarray,
        pos: tuple[int, int],
        facing: tuple[int, int],
        *,
        wood: int,
        done: bool = False,
    ) -> int:
        """The planned action in this state (``done``: the pickaxe is made already)."""
        x, y = int(pos[0]), int(pos[1])
        tables = semantic == self._table
        if done:
            return self._chopper.plan(semantic, pos, facing)
        if tables.any():
            if wood < PICKAXE_WOOD:
                return self._chopper.plan(semantic, pos, facing)
            if table_nearby(tables, (x, y)):
                return _MAKE
            return self._step_to(semantic, (x, y), _near(tables))
        if wood < WOOD_NEEDED:
            return self._chopper.plan(semantic, pos, facing)
        free = np.isin(semantic, self._free)
        ahead = (x + int(facing[0]), y + int(facing[1]))
        if _inside(semantic, ahead) and free[ahead]:
            return _PLACE
        # Step to a free neighbour, preferring one with a free cell beyond it (faced next).
        options = [
            d for d in _MOVES if _inside(semantic, _add((x, y), d)) and free[_add((x, y), d)]
        ]
        beyond = [
            d for d in options if _inside(semantic, _add((x, y), d, 2)) and free[_add((x, y), d, 2)]
        ]
        pick = (beyond or options or [None])[0]
        return _NOOP if pick is None else _MOVES[pick]

    def _step_to(self, semantic: np.ndarray, start: tuple[int, int], goal: np.ndarray) -> int:
        """First move of a shortest walk from ``start`` to a ``goal`` cell (noop if none)."""
        free = np.isin(semantic, self._free)
        first: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
        queue = deque([start])
        while queue:
            cell = queue.popleft()
            for d in _MOVES:
                nb = _add(cell, d)
                if not _inside(semantic, nb) or nb in first or not free[nb]:
                    continue
                first[nb] = d if first[cell] is None else first[cell]
                if goal[nb]:
                    return _MOVES[first[nb]]
                queue.append(nb)
        return _NOOP


def _near(mask: np.ndarray) -> np.ndarray:
    """Cells within one cell of a ``mask`` cell, diagonals included (Crafter's ``nearby``)."""
    padded = np.pad(mask, 1)
    w, h = mask.shape
    out = np.zeros_like(mask)
    for dx in (0, 1, 2):
        for dy in (0, 1, 2):
            out |= padded[dx : dx + w, dy : dy + h]
    return out


def _add(cell: tuple[int, int], d: tuple[int, int], k: int = 1) -> tuple[int, int]:
    return (cell[0] + k * d[0], cell[1] + k * d[1])


def _inside(semantic: np.ndarray, cell: tuple[int, int]) -> bool:
    return 0 <= cell[0] < semantic.shape[0] and 0 <= cell[1] < semantic.shape[1]
