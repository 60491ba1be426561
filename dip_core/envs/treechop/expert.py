"""A scripted TreeChop expert that plans on the semantic map: walk to the nearest tree, chop.

It stands in for the paper's human demonstrators. ``noise`` replaces the planned action with a
uniformly random one at that rate, to mimic human variability (and to spread demos over states).
The expert needs ``info["semantic"]`` and ``info["player_pos"]``: build the env with
``semantic_info=True``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from dip_core.envs.treechop.actions import ACTION_NAMES

if TYPE_CHECKING:  # the env builds its expert: importing it here would be a cycle
    from dip_core.envs.treechop.env import TreeChopEnv

_MOVES: dict[tuple[int, int], int] = {
    (-1, 0): ACTION_NAMES.index("left"),
    (1, 0): ACTION_NAMES.index("right"),
    (0, -1): ACTION_NAMES.index("up"),
    (0, 1): ACTION_NAMES.index("down"),
}
_DO = ACTION_NAMES.index("do")
_NOOP = ACTION_NAMES.index("noop")


class TreeChopExpert:
    """Breadth-first search from the player to a cell next to a tree, then face it and chop.

    Args:
        material_ids: material name -> id in the semantic map (``TreeChopEnv.material_ids``;
            Crafter's own ``Env`` uses the same ids).
        noise: probability of a uniformly random action instead of the planned one.
        rng: random generator for the noise.
    """

    def __init__(
        self, material_ids: Mapping[str, int], *, noise: float = 0.0, rng: np.random.Generator
    ) -> None:
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise={noise}: expected a probability in [0, 1]")
        ids = material_ids
        self._tree = ids["tree"]
        self._walkable = np.array([ids["grass"], ids["sand"], ids["path"]])
        self.noise = noise
        self.rng = rng

    @classmethod
    def for_env(
        cls, env: TreeChopEnv, *, noise: float = 0.0, rng: np.random.Generator
    ) -> TreeChopExpert:
        """An expert for ``env``, which must be built with ``semantic_info=True``."""
        if not env.semantic_info:
            raise ValueError("TreeChopExpert needs an env built with semantic_info=True")
        return cls(env.material_ids, noise=noise, rng=rng)

    def act(self, info: dict[str, Any]) -> int:
        """The next action given the latest ``info`` (from ``reset`` or ``step``)."""
        if self.noise and self.rng.random() < self.noise:
            return int(self.rng.integers(len(ACTION_NAMES)))
        return self.plan(info["semantic"], tuple(info["player_pos"]), tuple(info["facing"]))

    def plan(self, semantic: np.ndarray, pos: tuple[int, int], facing: tuple[int, int]) -> int:
        """Planned action: chop if facing a tree, turn to an adjacent tree, else step toward one."""
        x, y = int(pos[0]), int(pos[1])
        ahead = (x + int(facing[0]), y + int(facing[1]))
        if self._inside(semantic, ahead) and semantic[ahead] == self._tree:
            return _DO
        for (dx, dy), action in _MOVES.items():
            nb = (x + dx, y + dy)
            if self._inside(semantic, nb) and semantic[nb] == self._tree:
                return action  # moving into a tree only turns the player to face it
        first_step = self._first_step_to_tree(semantic, (x, y))
        return _NOOP if first_step is None else _MOVES[first_step]

    def _first_step_to_tree(
        self, semantic: np.ndarray, start: tuple[int, int]
    ) -> tuple[int, int] | None:
        free = np.isin(semantic, self._walkable)
        trees = semantic == self._tree
        first: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
        queue = deque([start])
        while queue:
            cell = queue.popleft()
            for d in _MOVES:
                nb = (cell[0] + d[0], cell[1] + d[1])
                if not self._inside(semantic, nb) or nb in first:
                    continue
                if trees[nb]:
                    return first[cell]  # ``cell`` is next to a tree (never start: handled above)
                if free[nb]:
                    first[nb] = d if first[cell] is None else first[cell]
                    queue.append(nb)
        return None

    @staticmethod
    def _inside(semantic: np.ndarray, cell: tuple[int, int]) -> bool:
        return 0 <= cell[0] < semantic.shape[0] and 0 <= cell[1] < semantic.shape[1]
