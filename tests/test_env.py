from __future__ import annotations

import hashlib
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dip_core  # noqa: F401  (registers the env)
from dip_core.data.recording import rollout
from dip_core.envs.treechop.env import ACTION_NAMES, TreeChopConfig, TreeChopEnv, make_vector_env
from dip_core.envs.treechop.expert import TreeChopExpert


def test_make_and_check_env() -> None:
    env = gym.make("dip_core/TreeChop-v0")
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert env.action_space == gym.spaces.Discrete(6)
    assert ACTION_NAMES == ("noop", "left", "right", "up", "down", "do")


def test_size_128_and_overrides() -> None:
    env = gym.make("dip_core/TreeChop-v0", size=128, max_steps=7)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (128, 128, 3)
    for t in range(7):
        _, _, terminated, truncated, _ = env.step(0)
        assert not terminated
        assert truncated == (t == 6)


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ValueError, match="size"):
        TreeChopEnv(size=96)
    with pytest.raises(ValueError, match="action"):
        env = TreeChopEnv()
        env.reset(seed=0)
        env.step(6)


def _play(env: TreeChopEnv, seed: int, actions: np.ndarray) -> list[np.ndarray]:
    obs, _ = env.reset(seed=seed)
    frames = [obs]
    for a in actions:
        obs, _, terminated, truncated, _ = env.step(int(a))
        frames.append(obs)
        if terminated or truncated:
            obs, _ = env.reset()
            frames.append(obs)
    return frames


def test_reset_restores_fresh_world_and_is_deterministic() -> None:
    env = TreeChopEnv(worlds="fixed")
    fresh = env.generate_world(env.config.world_seed)
    obs, info = env.reset(seed=3)
    np.testing.assert_array_equal(obs, fresh)
    assert info["world_seed"] == env.config.world_seed
    actions = np.random.default_rng(0).integers(0, 6, 300)
    a = _play(env, 5, actions)
    b = _play(TreeChopEnv(worlds="fixed"), 5, actions)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    # the second reset of one env restores the same first frame
    obs2, _ = env.reset(seed=11)
    np.testing.assert_array_equal(obs2, fresh)


def test_procedural_resets_draw_training_worlds_and_heldout_is_disjoint() -> None:
    cfg = TreeChopConfig(train_worlds=6, heldout_worlds=4)
    env = TreeChopEnv(cfg)
    seen = [env.reset(seed=s)[1]["world_seed"] for s in range(40)]
    assert set(seen) == set(cfg.train_seeds)  # every episode a training world; all get drawn
    assert [env.reset(seed=s)[1]["world_seed"] for s in range(40)] == seen  # seeded draws
    held = TreeChopEnv(cfg.model_copy(update={"split": "heldout"}))
    drawn = {held.reset(seed=s)[1]["world_seed"] for s in range(30)}
    assert drawn == set(cfg.heldout_seeds)
    assert not drawn & set(cfg.train_seeds)
    # a world from the cache is the world Crafter generates for that seed, bit for bit
    seed = cfg.heldout_seeds[1]
    obs, info = env.reset(seed=0, options={"world_seed": seed})
    assert info["world_seed"] == seed
    np.testing.assert_array_equal(obs, TreeChopEnv(cfg).generate_world(seed))
    # different seeds are different worlds (the view at spawn can be all grass in several)
    maps = set()
    for s in cfg.train_seeds:
        env.reset(options={"world_seed": s})
        maps.add(env._world._mat_map.tobytes())
    assert len(maps) == len(cfg.train_seeds)


def test_overlapping_train_and_heldout_worlds_are_refused() -> None:
    with pytest.raises(ValueError, match="overlap the held-out worlds"):
        TreeChopConfig(train_seed_start=100, train_worlds=50, heldout_seed_start=120)
    with pytest.raises(ValueError, match="overlap the held-out worlds"):
        TreeChopConfig(worlds="fixed", world_seed=1_000_003)
    TreeChopConfig(worlds="fixed", world_seed=2)  # the paper's world is not held out


def test_world_bank_caches_on_disk_and_regenerates_a_damaged_file(tmp_path) -> None:
    from dip_core.envs.treechop.worlds import WorldBank

    bank = WorldBank(tmp_path, peaceful=True)
    assert bank.ensure([5, 6], workers=1, progress=False) == 2
    assert bank.ensure([5, 6], progress=False) == 0  # already cached
    again = WorldBank(tmp_path, peaceful=True)  # another process would see the same files
    world, _ = again.load(5)
    assert again.generated == 0
    bank.path(6).write_bytes(b"not a world")
    third = WorldBank(tmp_path, peaceful=True)
    regenerated, _ = third.load(6)
    assert third.generated == 1
    fresh, _ = WorldBank(None, peaceful=True).load(6)
    np.testing.assert_array_equal(regenerated._mat_map, fresh._mat_map)
    assert not np.array_equal(world._mat_map, fresh._mat_map)
    assert not list(tmp_path.rglob("*.tmp"))


_CHILD = """
import hashlib, sys
import numpy as np
from dip_core.envs.treechop.env import TreeChopEnv
env = TreeChopEnv()
digest = hashlib.sha256()
obs, _ = env.reset(seed=4)
digest.update(obs.tobytes())
for a in np.random.default_rng(1).integers(0, 6, 400):
    obs, _, term, trunc, info = env.step(int(a))
    digest.update(obs.tobytes())
    if term or trunc:
        obs, _ = env.reset()
        digest.update(obs.tobytes())
print(digest.hexdigest())
"""


def test_identical_across_processes() -> None:
    digests = []
    for hash_seed in ("1", "2"):
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        out = subprocess.run(
            [sys.executable, "-c", _CHILD], capture_output=True, text=True, env=env, check=True
        )
        digests.append(out.stdout.strip())
    assert len(digests[0]) == 64
    assert digests[0] == digests[1]


def test_reward_hidden_and_task_reward_in_info() -> None:
    env = TreeChopEnv(semantic_info=True)
    expert = TreeChopExpert.for_env(env, rng=np.random.default_rng(0))
    obs, info = env.reset(seed=0)
    assert info["task_reward"] == 0.0 and info["logs"] == 0
    total = 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(expert.act(info))
        assert reward == 0.0
        total += info["task_reward"]
        assert info["logs"] == total
        if terminated or truncated:
            break
    assert terminated and info["logs"] == 4 and info["success"]


def test_peaceful_has_no_hostiles() -> None:
    from crafter import objects

    env = TreeChopEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        env.step(int(rng.integers(6)))
        hostile = [
            o for o in env._world.objects if isinstance(o, objects.Zombie | objects.Skeleton)
        ]
        assert not hostile
    assert env._player.inventory["food"] == 9


def test_expert_and_random_on_default_world() -> None:
    env = TreeChopEnv(semantic_info=True)
    rng = np.random.default_rng(0)
    expert = TreeChopExpert.for_env(env, noise=0.1, rng=rng)
    episodes = [rollout(env, expert, seed=i, rng=rng) for i in range(5)]
    assert all(ep.terminated and ep.logs == 4 for ep in episodes)
    random_success = [rollout(env, None, seed=100 + i, rng=rng).logs >= 4 for i in range(20)]
    assert sum(random_success) <= 6  # the benchmark measures the rate over many more episodes


def test_vector_env_sync() -> None:
    venv = make_vector_env(2, TreeChopConfig(max_steps=5), mode="sync")
    obs, info = venv.reset(seed=0)
    assert obs.shape == (2, 64, 64, 3)
    for _ in range(5):
        obs, rew, term, trunc, info = venv.step(np.zeros(2, np.int64))
    assert trunc.all() and (rew == 0).all()
    assert "task_reward" in info
    venv.close()


def test_digest_helper_is_sensitive() -> None:
    # guard for the cross-process test: different actions give different digests
    env = TreeChopEnv()
    a = _play(env, 0, np.full(30, 1))
    b = _play(env, 0, np.full(30, 2))
    ha = hashlib.sha256(b"".join(x.tobytes() for x in a)).hexdigest()
    hb = hashlib.sha256(b"".join(x.tobytes() for x in b)).hexdigest()
    assert ha != hb


def test_env_batch_workers_match_in_process_stepping() -> None:
    from dip_core.envs.vector import EnvBatch

    cfg = TreeChopConfig(max_steps=15)  # several same-step resets in 40 steps
    actions = np.random.default_rng(0).integers(0, len(ACTION_NAMES), (40, 4))
    runs = []
    for mode, workers in (("sync", 1), ("async", 1), ("async", 3)):
        envs = EnvBatch(cfg, 4, mode, workers=workers)
        try:
            trace = [envs.reset(seed=11)]
            for a in actions:
                envs.step_async(a)
                s = envs.step_wait()
                trace += [s.next_obs, s.obs, s.terminated, s.truncated, s.task_reward]
        finally:
            envs.close()
        runs.append(trace)
    ended = np.stack(runs[0][3::5]) | np.stack(runs[0][4::5])
    assert ended.sum() >= 8  # resets happened, in every env
    for other in runs[1:]:
        assert all(np.array_equal(x, y) for x, y in zip(runs[0], other, strict=True))


def test_env_batch_reports_a_worker_error() -> None:
    from dip_core.envs.vector import EnvBatch

    envs = EnvBatch(TreeChopConfig(), 2, "async", workers=2)
    try:
        envs.reset(seed=0)
        envs.step_async(np.array([0, 99]))  # 99 is no action: the second worker's env raises
        with pytest.raises(RuntimeError, match=r"env worker 1 failed:(.|\n)*not in Discrete"):
            envs.step_wait()
    finally:
        envs.close()


def test_a_worker_that_died_between_steps_is_reported_as_such() -> None:
    """A worker killed (e.g. by the SIGTERM that stops a run) before the next step is sent:
    step_async says which worker died, not a bare BrokenPipeError."""
    from dip_core.envs.vector import EnvBatch, EnvWorkerDied

    envs = EnvBatch(TreeChopConfig(), 2, "async", workers=2)
    try:
        envs.reset(seed=0)
        worker = envs._pool.procs[1]
        worker.kill()
        worker.join(timeout=30)
        with pytest.raises(EnvWorkerDied, match="env worker 1 died"):
            for _ in range(3):  # the first send may still fit in the dead pipe's buffer
                envs.step_async(np.array([0, 0]))
                envs.step_wait()
    finally:
        envs.close()


def test_world_cache_fills_even_when_workers_cannot_start(tmp_path) -> None:
    # a script read from stdin cannot be re-imported by spawned workers: the bank falls back
    script = (
        "from dip_core.envs.treechop.worlds import WorldBank\n"
        f"bank = WorldBank({str(tmp_path)!r}, peaceful=True)\n"
        "print(bank.ensure([7, 8, 9], workers=2, progress=False))\n"
    )
    done = subprocess.run(
        [sys.executable, "-"], input=script, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "3"
    assert len(list(tmp_path.rglob("world_*.pkl.z"))) == 3


def test_a_death_is_reported_apart_from_success() -> None:
    from dip_core.envs.local import LocalEnvs

    envs = LocalEnvs(TreeChopConfig(worlds="fixed"), 2)
    envs.reset(0)
    envs.venv.envs[0]._player.health = 0  # the agent dies on its next step
    _, rest = envs.step(np.array([0, 0]))
    assert rest["terminated"].tolist() == [True, False]
    assert rest["died"].tolist() == [True, False]
