"""Tests for the scripted MiniGrid expert used to record demonstrations.

They check that the noiseless expert solves the stock tasks quickly, that the noisy expert
still succeeds (it replans from the true state), that lava is never entered, that key
colours are respected, and that bad arguments fail loudly.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import minigrid  # noqa: F401  (importing registers the MiniGrid-* environment ids)
import numpy as np
import pytest
from minigrid.core.actions import Actions
from minigrid.core.world_object import Key, Lava
from minigrid.wrappers import ImgObsWrapper

from dip_core.envs.minigrid.expert import ACTION_NAMES, MiniGridExpert

SEEDS = range(30)
SOLVED_ENV_IDS = (
    "MiniGrid-DoorKey-5x5-v0",
    "MiniGrid-DoorKey-6x6-v0",
    "MiniGrid-DoorKey-8x8-v0",
    "MiniGrid-Empty-6x6-v0",
    "MiniGrid-LavaGapS5-v0",
)


def _on_lava(env: gym.Env) -> bool:
    """Whether the agent currently stands on a lava cell."""
    base: Any = env.unwrapped
    cell = base.grid.get(*base.agent_pos)
    return cell is not None and cell.type == "lava"


def _run_episode(env: gym.Env, expert: MiniGridExpert) -> tuple[bool, int, bool]:
    """Run ``expert`` until the episode ends; return (success, steps, ever stood on lava)."""
    touched_lava = False
    steps = 0
    while True:
        _, reward, terminated, truncated, _ = env.step(expert.act())
        steps += 1
        touched_lava |= _on_lava(env)
        if terminated or truncated:
            return bool(terminated and not truncated and float(reward) > 0.0), steps, touched_lava


def _find(env: gym.Env, obj_type: str) -> list[tuple[int, int]]:
    """Grid positions of every object of type ``obj_type``."""
    grid = env.unwrapped.grid  # type: ignore[attr-defined]
    return [
        (x, y)
        for x in range(grid.width)
        for y in range(grid.height)
        if (o := grid.get(x, y)) is not None and o.type == obj_type
    ]


def test_action_names_match_minigrid() -> None:
    assert ACTION_NAMES == tuple(a.name for a in sorted(Actions, key=int))
    assert [ACTION_NAMES.index(a.name) for a in Actions] == [int(a) for a in Actions]


@pytest.mark.parametrize("env_id", SOLVED_ENV_IDS)
def test_noiseless_expert_solves(env_id: str) -> None:
    env = gym.make(env_id)
    lengths = []
    for seed in SEEDS:
        env.reset(seed=seed)
        expert = MiniGridExpert(env, rng=np.random.default_rng(seed))
        success, steps, touched_lava = _run_episode(env, expert)
        assert success, f"{env_id} seed {seed}: not solved in {steps} steps"
        assert not touched_lava
        lengths.append(steps)
    median = float(np.median(lengths))
    print(f"{env_id}: median {median} steps, max {max(lengths)}")
    if env_id == "MiniGrid-DoorKey-6x6-v0":
        assert median <= 20, median


def test_noisy_expert_recovers_on_doorkey() -> None:
    env = gym.make("MiniGrid-DoorKey-6x6-v0")
    rng = np.random.default_rng(123)
    results = []
    for seed in SEEDS:
        env.reset(seed=seed)
        results.append(_run_episode(env, MiniGridExpert(env, noise=0.2, rng=rng)))
    successes = sum(ok for ok, _, _ in results)
    print(f"noise 0.2 DoorKey-6x6: {successes}/30, mean {np.mean([s for _, s, _ in results])}")
    assert successes >= 27


def test_recovers_from_dropped_key_and_closed_door() -> None:
    env = gym.make("MiniGrid-DoorKey-6x6-v0")
    env.reset(seed=7)
    base: Any = env.unwrapped
    expert = MiniGridExpert(env, rng=np.random.default_rng(0))
    while base.carrying is None:
        env.step(expert.act())
    env.step(int(Actions.drop))  # the key goes back on the floor in front of the agent
    assert base.carrying is None
    door_pos = _find(env, "door")[0]
    while not base.grid.get(*door_pos).is_open:
        env.step(expert.act())
    env.step(int(Actions.toggle))  # shut the (now unlocked) door again
    assert not base.grid.get(*door_pos).is_open
    success, _, _ = _run_episode(env, expert)
    assert success


def _lava_room(gap: bool) -> gym.Env:
    """Empty 6x6 room with a lava column between agent and goal, with or without a gap."""
    env = gym.make("MiniGrid-Empty-6x6-v0")
    env.reset(seed=0)
    grid = env.unwrapped.grid  # type: ignore[attr-defined]
    for y in range(1, 5):
        if not (gap and y == 4):
            grid.set(2, y, Lava())
    return env


def test_plan_never_steps_into_lava() -> None:
    env = _lava_room(gap=True)
    expert = MiniGridExpert(env, rng=np.random.default_rng(0))
    plan = expert.plan()
    assert plan is not None
    base: Any = env.unwrapped
    for action in plan:
        front = base.grid.get(*base.front_pos)
        assert not (action == Actions.forward and front is not None and front.type == "lava")
        _, reward, terminated, _, _ = env.step(action)
        assert not _on_lava(env)
    assert terminated and float(reward) > 0.0


def test_no_plan_falls_back_safely() -> None:
    env = _lava_room(gap=False)  # the goal is only reachable through lava
    expert = MiniGridExpert(env, rng=np.random.default_rng(0))
    assert expert.plan() is None
    for _ in range(12):
        action = expert.act()
        assert action in (int(Actions.left), int(Actions.toggle))
        _, _, terminated, _, _ = env.step(action)
        assert not terminated and not _on_lava(env)


def test_locked_door_needs_key_of_same_colour() -> None:
    env = gym.make("MiniGrid-DoorKey-6x6-v0")
    env.reset(seed=3)
    base: Any = env.unwrapped
    (key_pos,) = _find(env, "key")
    base.grid.set(*key_pos, Key("red"))  # the door is yellow: this key cannot open it
    expert = MiniGridExpert(env, rng=np.random.default_rng(0))
    assert expert.plan() is None
    assert expert.act() in (int(Actions.left), int(Actions.toggle))

    base.carrying = Key("yellow")  # now the agent holds the right key
    plan = expert.plan()
    assert plan is not None and int(Actions.pickup) not in plan
    assert _run_episode(env, expert)[0]


def test_drops_a_wrong_key_to_fetch_the_right_one() -> None:
    env = gym.make("MiniGrid-DoorKey-6x6-v0")
    env.reset(seed=5)
    base: Any = env.unwrapped
    base.carrying = Key("red")
    plan = MiniGridExpert(env, rng=np.random.default_rng(0)).plan()
    assert plan is not None
    assert plan.index(int(Actions.drop)) < plan.index(int(Actions.pickup))
    assert plan.index(int(Actions.pickup)) < plan.index(int(Actions.toggle))
    assert _run_episode(env, MiniGridExpert(env, rng=np.random.default_rng(0)))[0]


def test_works_through_wrappers_and_is_reproducible() -> None:
    env = ImgObsWrapper(gym.make("MiniGrid-DoorKey-5x5-v0"))
    actions = []
    for _ in range(2):
        env.reset(seed=11)
        expert = MiniGridExpert(env, noise=1.0, rng=np.random.default_rng(42))
        actions.append([expert.act() for _ in range(50)])
    assert actions[0] == actions[1]
    assert all(0 <= a < env.action_space.n for a in actions[0])
    assert len(set(actions[0])) > 3


@pytest.mark.parametrize("noise", [-0.1, 1.5, math.nan, math.inf, "0.1", None, True])
def test_bad_noise_raises(noise: Any) -> None:
    env = gym.make("MiniGrid-Empty-6x6-v0")
    with pytest.raises(ValueError, match="noise"):
        MiniGridExpert(env, noise=noise, rng=np.random.default_rng(0))


def test_rng_must_be_a_generator() -> None:
    env = gym.make("MiniGrid-Empty-6x6-v0")
    with pytest.raises(TypeError, match="Generator"):
        MiniGridExpert(env, rng=0)  # type: ignore[arg-type]
