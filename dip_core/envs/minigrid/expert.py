"""A scripted, optionally noisy expert for MiniGrid grid worlds, used to record demonstrations.

The expert reads the true simulator state (``env.unwrapped``: grid, agent position and
direction, carried object) at every call and returns the first action of a shortest plan
to the goal. The plan comes from a breadth-first search over abstract states

    (position, direction, carried object, where each movable object lies, doors opened)

so that the recorded demonstrations are optimal in episode length. Because it replans
from the real state at every step, the expert recovers from its own noisy actions (a
random ``drop`` of the key, a random ``toggle`` that shuts a door again, ...): noise only
costs steps, it never derails the expert.

Supported objects: walls, goal, floor, keys (picked up when carrying nothing; dropped only
when no plan exists without dropping, e.g. the agent holds the wrong key), doors (a closed
unlocked door opens with ``toggle``; a locked one opens with ``toggle`` while carrying the
key of the same colour), lava (never entered) and balls/boxes (treated as fixed obstacles).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from minigrid.core.actions import Actions
from minigrid.core.constants import DIR_TO_VEC

__all__ = ["ACTION_NAMES", "MiniGridExpert"]

ACTION_NAMES: tuple[str, ...] = ("left", "right", "forward", "pickup", "drop", "toggle", "done")
"""Names of MiniGrid's actions, indexed by action id (checked against ``Actions`` below)."""

_ENUM_NAMES = tuple(Actions(i).name for i in range(len(Actions)))
if _ENUM_NAMES != ACTION_NAMES:  # pragma: no cover - only trips if minigrid renumbers actions
    raise ImportError(
        f"minigrid's Actions enum {_ENUM_NAMES} no longer matches ACTION_NAMES {ACTION_NAMES}; "
        "the expert's action ids would be wrong"
    )

_LEFT = int(Actions.left)
_RIGHT = int(Actions.right)
_FORWARD = int(Actions.forward)
_PICKUP = int(Actions.pickup)
_DROP = int(Actions.drop)
_TOGGLE = int(Actions.toggle)

_DIRS: tuple[tuple[int, int], ...] = tuple((int(v[0]), int(v[1])) for v in DIR_TO_VEC)

# Static cell kinds of the abstract map (movable objects are tracked separately).
_EMPTY = 0  # nothing there: walkable, and an object may be dropped there
_PASS = 1  # walkable object that cannot receive a drop (floor, unknown overlappable objects)
_BLOCK = 2  # wall, ball, box, or any other non-overlappable object
_LAVA = 3  # walkable in the simulator but ends the episode with no reward: never entered
_GOAL = 4  # stepping into it ends the episode with reward: the search target
_DOOR = 5  # a door: walkable iff open (see ``_Problem.doors``)

# Abstract search state: (x, y, dir, carried movable index or -1, movable positions
# (None while carried), bitmask of open doors).
_State = tuple[int, int, int, int, tuple[tuple[int, int] | None, ...], int]

_DEFAULT_MAX_STATES = 200_000


@dataclass(frozen=True)
class _Door:
    """A door of the current grid: where it is, its colour and whether it starts locked."""

    pos: tuple[int, int]
    color: str
    locked: bool


@dataclass(frozen=True)
class _Problem:
    """Planning problem extracted from the live simulator state (read fresh at each call)."""

    width: int
    height: int
    cells: tuple[tuple[int, ...], ...]  # cells[x][y] -> static kind
    doors: tuple[_Door, ...]
    door_index: dict[tuple[int, int], int]
    movable_types: tuple[str, ...]  # "key", or the type of an object already being carried
    movable_colors: tuple[str, ...]
    start: _State


def _extract_problem(env: gymnasium.Env) -> _Problem:
    """Translate ``env.unwrapped``'s grid, agent pose and carried object into a ``_Problem``.

    Keys on the grid become movable objects; the carried object (whatever its type) is a
    movable object too, so that the planner can drop it when it is in the way.
    """
    base: Any = env.unwrapped
    grid = getattr(base, "grid", None)
    agent_pos = getattr(base, "agent_pos", None)
    agent_dir = getattr(base, "agent_dir", None)
    if grid is None or agent_pos is None or agent_dir is None:
        raise RuntimeError("MiniGridExpert needs a MiniGrid env that has been reset")

    width, height = int(grid.width), int(grid.height)
    cells = [[_EMPTY] * height for _ in range(width)]
    doors: list[_Door] = []
    open_mask = 0
    movable_types: list[str] = []
    movable_colors: list[str] = []
    movable_pos: list[tuple[int, int] | None] = []

    for x in range(width):
        for y in range(height):
            obj = grid.get(x, y)
            if obj is None:
                continue
            kind = obj.type
            if kind == "key":
                movable_types.append("key")
                movable_colors.append(obj.color)
                movable_pos.append((x, y))
            elif kind == "door":
                if obj.is_open:
                    open_mask |= 1 << len(doors)
                doors.append(_Door(pos=(x, y), color=obj.color, locked=bool(obj.is_locked)))
                cells[x][y] = _DOOR
            elif kind == "goal":
                cells[x][y] = _GOAL
            elif kind == "lava":
                cells[x][y] = _LAVA
            elif kind in ("wall", "ball", "box"):
                cells[x][y] = _BLOCK
            else:
                cells[x][y] = _PASS if obj.can_overlap() else _BLOCK

    carried = -1
    carrying = getattr(base, "carrying", None)
    if carrying is not None:
        carried = len(movable_types)
        movable_types.append(str(carrying.type))
        movable_colors.append(str(carrying.color))
        movable_pos.append(None)

    ax, ay = int(agent_pos[0]), int(agent_pos[1])
    start: _State = (ax, ay, int(agent_dir) % 4, carried, tuple(movable_pos), open_mask)
    return _Problem(
        width=width,
        height=height,
        cells=tuple(tuple(col) for col in cells),
        doors=tuple(doors),
        door_index={d.pos: i for i, d in enumerate(doors)},
        movable_types=tuple(movable_types),
        movable_colors=tuple(movable_colors),
        start=start,
    )


def _successors(
    problem: _Problem, state: _State, allow_drop: bool
) -> Iterator[tuple[int, _State | None]]:
    """Yield ``(action, next_state)`` for every useful action; ``None`` marks reaching the goal.

    Useless or harmful actions are not generated: ``done``, closing an open door, entering
    lava, bumping into obstacles, and (unless ``allow_drop``) dropping the carried object.
    """
    x, y, d, carried, locs, opened = state
    yield _LEFT, (x, y, (d - 1) % 4, carried, locs, opened)
    yield _RIGHT, (x, y, (d + 1) % 4, carried, locs, opened)

    dx, dy = _DIRS[d]
    fx, fy = x + dx, y + dy
    if not (0 <= fx < problem.width and 0 <= fy < problem.height):
        return
    front = (fx, fy)
    kind = problem.cells[fx][fy]
    movable_here = locs.index(front) if front in locs else -1

    if movable_here >= 0:
        # Keys cannot be walked over; they can be picked up with empty hands.
        if carried < 0:
            new_locs = locs[:movable_here] + (None,) + locs[movable_here + 1 :]
            yield _PICKUP, (x, y, d, movable_here, new_locs, opened)
        return

    if kind == _GOAL:
        yield _FORWARD, None
    elif kind in (_EMPTY, _PASS):
        yield _FORWARD, (fx, fy, d, carried, locs, opened)
    elif kind == _DOOR:
        i = problem.door_index[front]
        if opened & (1 << i):
            yield _FORWARD, (fx, fy, d, carried, locs, opened)
        else:
            door = problem.doors[i]
            can_open = not door.locked or (
                carried >= 0
                and problem.movable_types[carried] == "key"
                and problem.movable_colors[carried] == door.color
            )
            if can_open:
                yield _TOGGLE, (x, y, d, carried, locs, opened | (1 << i))
    # _LAVA and _BLOCK: nothing useful to do facing them.

    if allow_drop and carried >= 0 and kind == _EMPTY:
        new_locs = locs[:carried] + (front,) + locs[carried + 1 :]
        yield _DROP, (x, y, d, -1, new_locs, opened)


def _bfs(problem: _Problem, allow_drop: bool, max_states: int) -> list[int] | None:
    """Breadth-first search from ``problem.start``; the shortest action list to the goal or None.

    Gives up (returns None) after ``max_states`` distinct states, which bounds the cost of a
    call on large grids when dropping objects is allowed.
    """
    parents: dict[_State, tuple[_State, int] | None] = {problem.start: None}
    frontier: deque[_State] = deque([problem.start])
    while frontier:
        state = frontier.popleft()
        for action, nxt in _successors(problem, state, allow_drop):
            if nxt is None:
                plan = [action]
                link = parents[state]
                while link is not None:
                    prev, prev_action = link
                    plan.append(prev_action)
                    link = parents[prev]
                plan.reverse()
                return plan
            if nxt in parents:
                continue
            parents[nxt] = (state, action)
            if len(parents) > max_states:
                return None
            frontier.append(nxt)
    return None


class MiniGridExpert:
    """Shortest-plan MiniGrid expert with epsilon-style action noise, for demonstrations.

    At every ``act`` call the expert re-reads the simulator state and replans with BFS, so
    it needs no memory of past steps and recovers from random actions. With probability
    ``noise`` it returns a uniformly random action in ``range(env.action_space.n)`` instead,
    drawn from ``rng`` (so recorded demonstrations are reproducible from the seed).
    """

    def __init__(
        self,
        env: gymnasium.Env,
        *,
        noise: float = 0.0,
        rng: np.random.Generator,
        max_states: int = _DEFAULT_MAX_STATES,
    ) -> None:
        """Bind the expert to ``env``.

        ``noise`` is the probability of a random action and must lie in [0, 1].
        ``max_states`` caps the states one search may visit (the expert then falls back to
        a harmless action instead of stalling on huge grids).
        """
        if isinstance(noise, bool) or not isinstance(noise, int | float | np.floating | np.integer):
            raise ValueError(f"noise must be a probability in [0, 1], got {noise!r}")
        noise = float(noise)
        if not math.isfinite(noise) or not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise must be a probability in [0, 1], got {noise!r}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        if max_states < 1:
            raise ValueError(f"max_states must be >= 1, got {max_states}")
        self.env = env
        self.noise = noise
        self.rng = rng
        self.max_states = int(max_states)

    def plan(self) -> list[int] | None:
        """Return a shortest action sequence from the current true state to the goal, or None.

        A plan that never drops the carried object is preferred; dropping is only searched
        for when no such plan exists (e.g. the agent holds a key of the wrong colour).
        """
        problem = _extract_problem(self.env)
        plan = _bfs(problem, allow_drop=False, max_states=self.max_states)
        if plan is None and problem.start[3] >= 0:
            plan = _bfs(problem, allow_drop=True, max_states=self.max_states)
        return plan

    def expert_action(self) -> int:
        """Return the noiseless action: the first step of ``plan()``, or a safe fallback.

        Without a plan (goal unreachable or absent) the expert toggles a closed door in
        front of it, and otherwise turns left, which can never end the episode badly.
        """
        plan = self.plan()
        if plan:
            return plan[0]
        base: Any = self.env.unwrapped
        front = base.grid.get(*base.front_pos)
        if front is not None and front.type == "door" and not front.is_open:
            return _TOGGLE
        return _LEFT

    @classmethod
    def for_env(
        cls, env: gymnasium.Env, *, noise: float = 0.0, rng: np.random.Generator
    ) -> MiniGridExpert:
        """The expert for ``env`` (the constructor; the name every task's expert offers)."""
        return cls(env, noise=noise, rng=rng)

    def act(self, info: dict[str, Any] | None = None) -> int:
        """Return the action to take now; ``info`` is accepted for policy-API symmetry, unused."""
        del info
        if self.noise > 0.0 and self.rng.random() < self.noise:
            return int(self.rng.integers(int(self.env.action_space.n)))
        return self.expert_action()
