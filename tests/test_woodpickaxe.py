"""WoodPickaxe: the stages and success of a scripted play, the expert and a random policy on
held-out worlds, what the reward model's view shows, the task record, and the whole pipeline
through the command line (demos, autoencoder, every method, eval, the store's question, export)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dip_core  # noqa: F401  (registers the envs)
from dip_core.data.recording import rollout
from dip_core.envs import env_config
from dip_core.envs.treechop.env import TreeChopConfig
from dip_core.envs.woodpickaxe.env import (
    ACTION_NAMES,
    WOOD_NEEDED,
    WoodPickaxeConfig,
    WoodPickaxeEnv,
)
from dip_core.envs.woodpickaxe.expert import WoodPickaxeExpert
from dip_core.registration import WOODPICKAXE_ID
from dip_core.run.config import TREECHOP_REWARD_VIEW, WOODPICKAXE_REWARD_VIEW, TrainConfig
from dip_core.run.methods import METHODS
from dip_core.store import PreferenceStore

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"train_worlds": 40, "heldout_worlds": 8, "validation_worlds": 4}
ENV = ["--env", WOODPICKAXE_ID, "--env-kwargs", json.dumps(SMALL)]
A = {name: i for i, name in enumerate(ACTION_NAMES)}
UNIT = 7  # px per Crafter cell in a 64-px frame (9 x 9 cells)


def _patch(frame: np.ndarray, row: int, col: int) -> np.ndarray:
    return frame[row * UNIT : (row + 1) * UNIT, col * UNIT : (col + 1) * UNIT]


def test_env_checks_and_keeps_treechop_actions_first() -> None:
    env = gym.make(WOODPICKAXE_ID)
    check_env(env.unwrapped, skip_render_check=False)
    assert env.action_space == gym.spaces.Discrete(8)
    assert ACTION_NAMES[:6] == TreeChopConfig().task().action_names
    assert ACTION_NAMES[6:] == ("place_table", "make_wood_pickaxe")
    assert WOOD_NEEDED == 3  # Crafter's data.yaml: a table uses 2 wood, a wood pickaxe 1


def test_stages_and_success_from_a_scripted_play() -> None:
    """Three trees in a row left of the player: chop, step, chop, step, chop (stage 1), place a
    table (stage 2), make the pickaxe (stage 3: success, the episode ends). Crafting too early
    changes nothing."""
    env = WoodPickaxeEnv(worlds="fixed")
    frame, info = env.reset(seed=0)
    assert info["stages"] == 0 and not info["success"] and info["wood"] == 0
    x, y = env._player.pos
    for dx in range(1, 5):  # grass above and below the row, so no creature walks in
        for dy in (-1, 0, 1):
            env._world[(x - dx, y + dy)] = "grass"
    for obj in list(env._world.objects):
        if obj is not env._player and env._player.distance(obj) < 6:
            env._world.remove(obj)
    for dx in (1, 2, 3):
        env._world[(x - dx, y)] = "tree"

    rewards: list[float] = []

    def step(action: str) -> tuple[np.ndarray, dict, bool]:
        frame, reward, terminated, truncated, info = env.step(A[action])
        assert reward == 0.0 and not truncated, "the learner's reward is always 0"
        rewards.append(info["task_reward"])
        return frame, info, terminated

    for action in ("make_wood_pickaxe", "left", "do", "place_table"):  # too early: nothing
        _, info, _ = step(action)
    # a table uses 2 wood: with 1 the place action did nothing
    assert info["wood"] == 1 and info["tables"] == 0 and info["stages"] == 0 and sum(rewards) == 0
    for action in ("left", "do", "left", "do"):
        frame, info, done = step(action)
    assert info["wood"] == 3 and info["stages"] == 1 and rewards[-1] == 1.0 and not done
    assert _patch(frame, 7, 5).any() and not _patch(frame, 8, 1).any(), "wood, no pickaxe yet"
    faced = _patch(frame, 3, 3).copy()  # the cell left of the player (row 3, column 4)
    frame, info, done = step("place_table")
    assert info["stages"] == 2 and rewards[-1] == 1.0 and info["tables"] == 1
    assert info["wood"] == 1 and not done
    assert not np.array_equal(_patch(frame, 3, 3), faced), "the table is in the view's 3x3"
    frame, info, done = step("make_wood_pickaxe")
    assert done and info["success"] and info["stages"] == 3 and rewards[-1] == 1.0
    assert info["wood"] == 0 and _patch(frame, 8, 1).any(), "the pickaxe held is in the view"
    assert sum(rewards) == info["stages"] == env.config.task().success_threshold


def test_the_reward_view_shows_the_chain() -> None:
    cells = {
        (r, c) for w in WOODPICKAXE_REWARD_VIEW for r in range(*w.rows) for c in range(*w.cols)
    }
    assert {(r, c) for r in range(2, 5) for c in range(3, 6)} <= cells  # crafting's "nearby"
    assert (7, 5) in cells and (8, 1) in cells  # the wood count and the wood pickaxe
    cfg = TrainConfig.model_validate({"env": {"id": WOODPICKAXE_ID}})
    assert cfg.reward.view == WOODPICKAXE_REWARD_VIEW
    assert cfg.demos == "datasets/dip-core-woodpickaxe-v0/demos"
    assert cfg.encoder == "runs/autoencoder-dip-core-woodpickaxe-v0"
    assert cfg.ae.patch_size == 7 and isinstance(cfg.env, WoodPickaxeConfig)
    tree = TrainConfig()  # TreeChop keeps its own
    assert tree.reward.view == TREECHOP_REWARD_VIEW and tree.demos == "datasets/treechop_demos"


def test_woodpickaxe_keeps_a_sharper_policy_and_more_updates_unless_told_otherwise() -> None:
    pickaxe = TrainConfig.model_validate({"env": {"id": WOODPICKAXE_ID}})
    assert pickaxe.sac.target_entropy_ratio == 0.3 and pickaxe.update_every == 2
    assert pickaxe.sac.gamma == 0.95 and pickaxe.sac.value_clip, "the rest stays the project's"
    told = TrainConfig.model_validate(
        {"env": {"id": WOODPICKAXE_ID}, "sac": {"target_entropy_ratio": 0.5, "lr": 1e-3}}
    )
    assert told.sac.target_entropy_ratio == 0.5 and told.sac.lr == 1e-3
    assert told.update_every == 2, "a group given in part does not drop the task's other settings"
    fewer = TrainConfig.model_validate({"env": {"id": WOODPICKAXE_ID}, "update_every": 4})
    assert fewer.update_every == 4 and fewer.sac.target_entropy_ratio == 0.3
    tree = TrainConfig()
    assert tree.sac.target_entropy_ratio == 0.5 and tree.update_every == 4  # TreeChop
    other = TrainConfig.model_validate({"env": {"id": "MiniGrid-DoorKey-8x8-v0"}})
    assert other.sac.target_entropy_ratio == 0.5 and other.update_every == 4
    saved = TrainConfig.model_validate_json(fewer.model_dump_json())
    assert saved.update_every == 4, "a saved run's setting is kept on reload"
    saved = TrainConfig.model_validate_json(told.model_dump_json())
    assert saved.sac.target_entropy_ratio == 0.5, "a saved run's setting is kept on reload"


def test_woodpickaxe_takes_a_smaller_demo_share_unless_told_otherwise() -> None:
    pickaxe = TrainConfig.model_validate({"env": {"id": WOODPICKAXE_ID}})
    assert pickaxe.demo_fraction == 0.1
    assert pickaxe.model_copy(update={"method": "sqil"}).effective_demo_fraction == 0.1
    told = TrainConfig.model_validate({"env": {"id": WOODPICKAXE_ID}, "demo_fraction": 0.5})
    assert told.demo_fraction == 0.5, "a config that sets it keeps it"
    for env in (
        {"id": "dip_core/TreeChop-v0"},
        TreeChopConfig(),
        {"id": "MiniGrid-DoorKey-8x8-v0"},
    ):
        assert TrainConfig.model_validate({"env": env}).demo_fraction == 0.25, env
    assert TrainConfig().demo_fraction == 0.25
    saved = TrainConfig.model_validate_json(
        pickaxe.model_copy(update={"demo_fraction": 0.25}).model_dump_json()
    )
    assert saved.demo_fraction == 0.25, "a saved run's share is kept on reload"


def test_task_record_and_the_same_worlds_as_treechop() -> None:
    cfg = env_config(WOODPICKAXE_ID, {"max_steps": 80})
    task = cfg.task()
    assert task.metric == "stages" and task.success_threshold == 3
    assert task.question == "Which clip gets closer to making a wood pickaxe?"
    assert task.expert == "dip_core.envs.woodpickaxe.expert:WoodPickaxeExpert"
    assert task.env_kwargs["max_steps"] == 80 and len(task.action_names) == 8
    tree = TreeChopConfig()
    assert cfg.train_seeds == tree.train_seeds and cfg.heldout_seeds == tree.heldout_seeds
    assert cfg.validation_seeds == tree.validation_seeds and cfg.world_cache == tree.world_cache
    assert WoodPickaxeConfig().max_steps == 100


def test_expert_makes_the_pickaxe_on_heldout_worlds_within_the_limit() -> None:
    cfg = WoodPickaxeConfig()
    env = cfg.make(split="heldout", expert=True)
    for i, world in enumerate(cfg.heldout_seeds[:8]):
        rng = np.random.default_rng([i, 5])
        expert = WoodPickaxeExpert.for_env(env, noise=0.1, rng=rng)
        ep = rollout(env, expert, seed=i, rng=rng, world_seed=world)
        assert ep.terminated and ep.ret == 3 and ep.length < cfg.max_steps, (world, ep.length)


def test_expert_recovers_from_a_table_placed_early() -> None:
    """A noisy step that places the table with 2 wood: the expert chops one more and walks
    back to the table to make the pickaxe."""
    env = WoodPickaxeEnv(semantic_info=True, worlds="fixed")
    _, info = env.reset(seed=0)
    expert = WoodPickaxeExpert.for_env(env, rng=np.random.default_rng(0))
    while info["wood"] < 2:
        _, _, _, _, info = env.step(expert.act(info))
    _, _, _, _, info = env.step(A["place_table"])
    assert info["tables"] == 1 and info["wood"] == 0
    done = False
    while not done:
        _, _, terminated, truncated, info = env.step(expert.act(info))
        done = terminated or truncated
    assert terminated and info["success"] and info["tables"] == 1


def test_random_policy_rarely_makes_the_pickaxe() -> None:
    """20 held-out episodes (the documented rate, 0.6% of 500, is measured in the benchmark)."""
    cfg = WoodPickaxeConfig()
    env = cfg.make(split="heldout")
    rng = np.random.default_rng(0)
    wins = [
        rollout(env, None, seed=i, rng=rng, world_seed=w).ret >= 3
        for i, w in enumerate(cfg.heldout_seeds[:20])
    ]
    assert sum(wins) <= 2


def cli(*args: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-m", "dip_core.cli", *args],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


@pytest.fixture(scope="module")
def assets(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("woodpickaxe")
    demos, diverse, ae = root / "demos", root / "diverse", root / "ae"
    table = cli("demos", "record", *ENV, "--episodes", "6", "--out", str(demos))
    assert "env=dip_core/WoodPickaxe-v0" in table and "success 6/6" in table, table
    manifest = json.loads((demos / "manifest.json").read_text())
    assert manifest["env_config"]["max_steps"] == 100, "the task's own time limit"
    cli(
        "pretrain-ae", *ENV, "--demos", str(demos), "--diverse", str(diverse),
        "--out", str(ae), "--steps", "40", "--diverse-worlds", "4",
    )  # fmt: skip
    return {"root": root, "demos": demos, "diverse": diverse, "ae": ae}


def train_small(assets, name: str) -> tuple[Path, str]:
    """A 500-step run of method ``name`` on the module's data (reused when it has finished)."""
    run = assets["root"] / f"run-{name}"
    if (run / "summary.json").exists():
        return run, ""
    sets = {
        "demos": str(assets["demos"]), "diverse": str(assets["diverse"]),
        "encoder": str(assets["ae"]), "eval_episodes": 4, "eval_train_episodes": 2,
        "num_envs": 2, "vector": "sync", "learning_starts": 150, "bc_steps": 40,
        "dip.first_round_at": 200, "dip.reward_every": 200, "dip.pairs_per_round": 16,
        "sac.batch_size": 32,
    }  # fmt: skip
    args = [f"{k}={json.dumps(v)}" for k, v in sets.items()]
    out = cli(
        "train", *ENV, "--method", name, "--steps", "500", "--run-dir", str(run), "--quiet",
        *[a for kv in args for a in ("--set", kv)],
    )  # fmt: skip
    return run, out


@pytest.mark.parametrize("name", list(METHODS))
def test_every_method_trains_and_evaluates_on_heldout_worlds(assets, name: str) -> None:
    shutil.rmtree(assets["root"] / f"run-{name}", ignore_errors=True)
    run, out = train_small(assets, name)
    assert f"of {WOODPICKAXE_ID}" in out and "stages" in out and "reach 3" in out, out
    summary = json.loads((run / "summary.json").read_text())
    assert summary["task"]["env_id"] == WOODPICKAXE_ID and summary["task"]["metric"] == "stages"
    saved = json.loads((run / "config.json").read_text())
    assert saved["task"] == summary["task"] and saved["config"]["env"]["train_worlds"] == 40
    assert saved["config"]["reward"]["view"][-1] == {"rows": [8, 9], "cols": [1, 2]}
    held = summary["eval_heldout_sampled"]
    assert held["episodes"] == 4 and held["worlds"] == 4
    assert 0 <= held["mean_stages"] <= held["max_stages"] <= 3 and 0 <= held["success"] <= 1
    assert summary["worlds"]["success_threshold"] == 3
    shown = cli("eval", str(run), "--episodes", "2", "--split", "heldout", "--device", "cpu")
    assert "mean stages" in shown and "reach 3" in shown, shown
    if METHODS[name].learns_reward:
        with PreferenceStore.open(run / "store.sqlite", create=False) as store:
            task = store.task()
            assert task is not None and task.action_names[6] == "place_table"
            assert store.stats().pairs > 0
        exported = assets["root"] / "export"
        cli("export", str(run / "store.sqlite"), str(exported))
        info = json.loads((exported / "info.json").read_text())
        assert info["task"]["env_id"] == WOODPICKAXE_ID
        cli("import", str(exported), str(assets["root"] / "copy.sqlite"))
        with PreferenceStore.open(assets["root"] / "copy.sqlite", create=False) as copy:
            assert copy.task() == task, "the task record survives export and import"
        from labeler.server import LabelerServer

        server = LabelerServer(run / "store.sqlite", port=0)
        server.start()
        try:  # read from the store's task record
            assert server._ctx.question == "Which clip gets closer to making a wood pickaxe?"
        finally:
            server.stop()


def test_the_counts_diagnosis_sorts_a_woodpickaxe_run_by_wood_and_table(assets) -> None:
    """``benchmarks/treechop_counts.py`` on a WoodPickaxe run groups steps by the inventory's
    wood and a table within one cell, and counts every episode's end (stages, wood, tables)."""
    run, _ = train_small(assets, "dip")

    def counts(*flags: str) -> dict:
        done = subprocess.run(
            [sys.executable, "benchmarks/treechop_counts.py", str(run), "--episodes", "2",
             "--split", "train", *flags],
            cwd=ROOT, capture_output=True, text=True, timeout=300,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-3000:]
        return json.loads(done.stdout.strip().splitlines()[-1])

    out = counts()
    assert out["metric"] == "stages" and 0 <= out["mean_stages"] <= 3
    groups = out["groups"]
    assert sum(g["steps"] for g in groups.values()) == round(out["mean_steps"] * 2)
    names = {
        f"{side}-{n}{t}" for side in ("tree", "free") for n in range(4) for t in ("", "-table")
    }
    assert set(groups) <= names
    for g in groups.values():
        assert abs(sum(g["action_share"].values()) - 1) < 0.01
        assert list(g["reward"]) == list(ACTION_NAMES)
    assert sum(out["ends"].values()) == 2
    for end in out["ends"]:
        stages, wood, tables = (int(part.split()[1]) for part in end.split(", "))
        assert 0 <= stages <= 3 and wood >= 0 and tables >= 0
    assert np.isfinite(out["reward_per_step"]) and np.isfinite(out["discounted_return"])
    # --expert: the scripted expert plays the same worlds instead, under the run's reward
    expert = counts("--expert", "0")
    assert expert["mean_stages"] == 3 and expert["ends"] == {"stages 3, wood 0, tables 1": 2}
    assert expert["reward_per_step"] != out["reward_per_step"]
