"""The task record, any Gymnasium env as a task, the method registry, and the labeler's
independence from env code."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from dip_core.envs import GymEnvConfig, env_config, parse_env_kwargs
from dip_core.envs.treechop.env import TreeChopConfig
from dip_core.run.config import TrainConfig
from dip_core.run.methods import METHODS, method
from dip_core.store import PreferenceStore, StoreError
from dip_core.task import TaskSpec

DOORKEY = "MiniGrid-DoorKey-5x5-v0"
ROOT = Path(__file__).resolve().parents[1]


def test_treechop_and_minigrid_task_records() -> None:
    tree = TreeChopConfig().task()
    assert tree.metric == "logs" and tree.success_threshold == 4 and len(tree.action_names) == 6
    assert (
        "chopping trees" in tree.question
        and tree.expert == "dip_core.envs.treechop.expert:TreeChopExpert"
    )
    grid = GymEnvConfig(id=DOORKEY).task()
    assert grid.action_names[:3] == ("left", "right", "forward") and len(grid.action_names) == 7
    assert grid.metric == "return" and grid.success_threshold == pytest.approx(0.1)
    assert TaskSpec.from_json(grid.to_json()) == grid


def test_any_registered_env_becomes_a_task_with_generic_defaults() -> None:
    cart = GymEnvConfig(id="CartPole-v1")  # no family: render frames, a0.., the spec threshold
    task = cart.task()
    assert task.action_names == ("a0", "a1") and task.success_threshold == 475
    env = cart.make()
    obs, info = env.reset(seed=0)
    assert (
        obs.shape == (64, 64, 3)
        and obs.dtype == np.uint8
        and info["world_seed"] in range(10_000, 11_000)
    )
    _, reward, *_, info = env.step(0)
    assert reward == 0.0 and info["task_reward"] == 1.0, (
        "the task reward is hidden from the learner"
    )


def test_envs_that_do_not_fit_are_refused_with_the_field_to_change() -> None:
    with pytest.raises(ValueError, match="not Discrete"):
        GymEnvConfig(id="Pendulum-v1").task()
    with pytest.raises(ValueError, match="env 'NoSuchEnv-v0'.*field 'env.id'"):
        GymEnvConfig(id="NoSuchEnv-v0").task()
    with pytest.raises(ValueError, match="unexpected keyword argument 'nope'.*field 'env.kwargs'"):
        GymEnvConfig(id=DOORKEY, kwargs={"nope": 1}).task()
    with pytest.raises(ValueError, match="overlap the held-out layouts"):
        GymEnvConfig(id=DOORKEY, train_seed_start=1_000_050)
    with pytest.raises(ValueError, match="overlap the validation layouts"):
        GymEnvConfig(id=DOORKEY, train_seed_start=1_999_000)
    with pytest.raises(ValueError, match="action_names"):
        GymEnvConfig(id=DOORKEY, action_names=("a", "b")).task()
    with pytest.raises(ValueError, match="not valid JSON"):
        parse_env_kwargs("{max_steps: 3}")
    with pytest.raises(ValueError, match="field 'max_steps'"):
        env_config("dip_core/TreeChop-v0", {"max_steps": -1})


def test_layouts_train_and_heldout_are_disjoint_and_reproducible() -> None:
    cfg = GymEnvConfig(id=DOORKEY, train_layouts=5, heldout_layouts=8, validation_layouts=8)
    env = cfg.make()
    seen = set()
    env.reset(seed=3)
    for _ in range(30):
        seen.add(env.reset()[1]["world_seed"])
    assert seen <= set(cfg.train_seeds) and len(seen) > 1
    held = cfg.make(split="heldout")
    assert held.reset(seed=1)[1]["world_seed"] in cfg.heldout_seeds
    a = env.reset(options={"world_seed": 1_000_007})[0]
    b = cfg.make().reset(seed=99, options={"world_seed": 1_000_007})[0]
    assert np.array_equal(a, b), "a named layout is the same frame in any env instance"
    frames = [cfg.make().reset(options={"world_seed": s})[0] for s in (10_000, 10_001)]
    assert not np.array_equal(*frames), "different seeds, different layouts"


def _contents(cfg: GymEnvConfig, seeds) -> list[bytes]:
    """Each seed's layout as MiniGrid's own state (grid, agent pose, mission)."""
    env = gym.make(cfg.id, **cfg.kwargs)
    out = []
    for s in seeds:
        env.reset(seed=int(s))
        u = env.unwrapped
        out.append(
            u.grid.encode().tobytes() + bytes([*u.agent_pos, u.agent_dir]) + u.mission.encode()
        )
    return out


def test_splits_are_disjoint_by_content_not_only_by_seed() -> None:
    # DoorKey-6x6: 1,000 seeds give ~500 layouts; by seed, 66 of 100 held-out ones were training ones
    cfg = GymEnvConfig(id="MiniGrid-DoorKey-6x6-v0", train_layouts=300, heldout_layouts=40,
                       validation_layouts=40)  # fmt: skip
    train, val, held = (
        set(_contents(cfg, cfg.seeds(s))) for s in ("train", "validation", "heldout")
    )
    assert len(cfg.train_seeds) == 300 and not train & held and not train & val and not val & held
    assert len(held) == 40 and len(val) == 40, "every evaluation layout is played once"
    by_seed = GymEnvConfig(id=cfg.id, train_layouts=300, heldout_layouts=40, validation_layouts=40,
                           split_by="seed")  # fmt: skip
    leaked = set(_contents(by_seed, by_seed.train_seeds)) & set(
        _contents(by_seed, by_seed.heldout_seeds)
    )
    assert leaked, (
        "the seed split does leak layouts here, so the content check is what keeps them apart"
    )
    rec = cfg.worlds_record()
    assert rec["split_by"] == "content" and rec["train_seeds_skipped"] > 0
    assert rec["train_distinct_layouts"] == len(train)


def test_an_env_with_too_few_layouts_for_its_splits_is_refused_with_the_fix() -> None:
    cfg = GymEnvConfig(id=DOORKEY)  # DoorKey-5x5 has fewer than 100 distinct layouts in all
    with pytest.raises(ValueError, match="held-out layouts.*env.heldout_layouts.*split_by"):
        _ = cfg.train_seeds


def test_run_config_takes_the_env_family_defaults() -> None:
    cfg = TrainConfig.model_validate({"env": {"id": DOORKEY, "kwargs": {"max_steps": 50}}})
    assert isinstance(cfg.env, GymEnvConfig) and cfg.env.kwargs == {"max_steps": 50}
    assert cfg.demos == "datasets/minigrid-doorkey-5x5-v0-agent/demos"
    assert cfg.reward.view is None and cfg.ae.patch_size == 8  # the agent's 7x7 view: 8 px tiles
    assert cfg.env.frame_view == "agent" and cfg.demos.endswith("-agent/demos")
    full = TrainConfig.model_validate({"env": {"id": DOORKEY, "view": "full"}})
    assert full.ae.patch_size == 12 and full.demos == "datasets/minigrid-doorkey-5x5-v0/demos"
    assert cfg.reward.hidden == TrainConfig().reward.hidden, "the rest of the group is kept"
    old = TrainConfig.model_validate({"env": {"worlds": "fixed"}})  # configs without an id
    assert isinstance(old.env, TreeChopConfig) and old.env.worlds == "fixed"
    partial = TrainConfig.model_validate({"sac": {"lr": 1e-4}})
    assert partial.sac.hidden == 128 and partial.sac.gamma == 0.95 and partial.sac.lr == 1e-4


def test_store_keeps_one_task(tmp_path: Path) -> None:
    tree, grid = TreeChopConfig().task(), GymEnvConfig(id=DOORKEY).task()
    with PreferenceStore.open(tmp_path / "s.sqlite") as store:
        assert store.task() is None
        store.set_task(tree)
        store.set_task(tree)  # the same task again (a resumed run) is fine
        with pytest.raises(StoreError, match="meta.task.*another store"):
            store.set_task(grid)
    with PreferenceStore.open(tmp_path / "s.sqlite", create=False) as store:
        assert store.task() == tree


def test_method_registry_drives_config_and_trainer() -> None:
    assert set(METHODS) == {"dip", "sqil", "sac", "bc"}
    assert [m.name for m in METHODS.values() if m.sees_task_reward] == ["sac"]
    assert [m.name for m in METHODS.values() if m.learns_reward] == ["dip"]
    assert all(m.reward is not None for m in METHODS.values() if m.env_loop)
    assert TrainConfig(method="sac").effective_demo_fraction == 0.0
    assert TrainConfig(method="sqil").effective_demo_fraction == TrainConfig().demo_fraction
    with pytest.raises(ValueError, match="unknown method 'ppo'; known: dip, sqil, sac, bc"):
        TrainConfig(method="ppo")
    assert method("bc").env_loop is False
    # The trainer, config and CLI read the record's fields; none tests a method's name.
    for name in ("run/trainer.py", "run/config.py", "cli/train.py"):
        text = (ROOT / "dip_core" / name).read_text()
        for m in METHODS:
            assert f'method == "{m}"' not in text and f'method != "{m}"' not in text, name


def test_labeler_imports_no_env_code() -> None:
    code = (
        "import sys\n"
        "import labeler.server, labeler.session, labeler.clips, labeler.report\n"
        "import labeler.status, labeler.metrics, labeler.viewlog, labeler.names, labeler.page_script\n"
        "env = ('crafter', 'minigrid', 'minari', 'dip_core.envs.treechop.env', 'dip_core.envs',\n"
        "       'dip_core.envs.treechop.expert', 'dip_core.envs.treechop.worlds', 'dip_core.data.recording', 'dip_core.run.config')\n"
        "print(sorted(m for m in sys.modules if m in env or m.split('.')[0] in env))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert json.loads(out.stdout.replace("'", '"')) == []


def test_env_without_an_expert_records_nothing_and_pretrains_on_diverse_frames(tmp_path) -> None:
    from dip_core.cli.ae import ensure_frames, pretrain
    from dip_core.data.recording import record_demos
    from dip_core.encoding.autoencoder import AEConfig

    cart = GymEnvConfig(id="CartPole-v1", kwargs={"max_episode_steps": 20})
    with pytest.raises(ValueError, match="no scripted expert: bring demonstrations"):
        record_demos(tmp_path / "demos", config=cart, episodes=2, progress=False)
    assert not (tmp_path / "demos").exists(), "a failed recording leaves no empty dataset"
    ensure_frames(tmp_path / "demos", tmp_path / "diverse", env_cfg=cart, worlds=4)
    assert not (tmp_path / "demos").exists() and (tmp_path / "diverse" / "manifest.json").is_file()

    def pretrained(steps: int) -> dict:
        return pretrain(
            tmp_path / f"ae{steps}", tmp_path / "demos", tmp_path / "diverse",
            AEConfig(steps=steps, batch_size=4, patch_size=8), seed=0, env_cfg=cart,
            progress=False,
        )  # fmt: skip

    first, report = pretrained(1), pretrained(40)
    assert report["steps"] == 40 and report["tree_adjacent_probe"] is None
    # it learned from the diverse frames: held-out worlds' frames are reconstructed better
    assert report["holdout_mse_heldout_worlds"] < first["holdout_mse_heldout_worlds"]


def test_device_setting_resolves_or_says_why_not() -> None:
    import torch

    from dip_core.run.devices import resolve

    assert resolve("cpu") == torch.device("cpu")
    cuda = torch.cuda.is_available()
    assert resolve("auto") == torch.device("cuda" if cuda else "cpu")
    if cuda:
        assert resolve("cuda") == torch.device("cuda")
    else:
        with pytest.raises(ValueError, match="field 'device' is 'cuda'.*--device cpu or auto"):
            resolve("cuda")
    with pytest.raises(ValueError, match="device"):
        TrainConfig(device="gpu")
    assert TrainConfig().device == "auto"


def test_agent_centred_frames_show_the_view_cone_and_what_is_carried(tmp_path) -> None:
    from dip_core.data.demos import DatasetError, load_dataset
    from dip_core.data.recording import record_demos

    cfg = TrainConfig.model_validate({"env": {"id": "MiniGrid-DoorKey-6x6-v0", "view": "agent"}})
    env_cfg = cfg.env
    assert cfg.ae.patch_size == 8 and cfg.demos.endswith("-agent/demos"), "own folders, 8 px tiles"
    env = env_cfg.make(expert=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and not obs[56:].any(), (
        "nothing carried: the row below is empty"
    )
    expert = env_cfg.make_expert(env, noise=0.0, rng=np.random.default_rng(0))
    while env.unwrapped.carrying is None:
        obs, *_, info = env.step(expert.act(info))
    assert obs[56:, 24:32].any() and not obs[56:, :24].any(), "the key, under the agent"
    full = GymEnvConfig(id="MiniGrid-DoorKey-6x6-v0", view="full")
    record_demos(tmp_path / "full", episodes=1, config=full, progress=False)
    with pytest.raises(DatasetError, match="env_config.view"):
        load_dataset(tmp_path / "full", kind="task", env_config=env_cfg.demo_identity())
