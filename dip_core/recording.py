"""Recording demonstrations (scripted expert) and diverse non-task frames for the autoencoder."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from tqdm import tqdm

from dip_core.demos import DemoWriter, Episode, EpisodeEntry
from dip_core.env import ACTION_NAMES, TreeChopConfig, TreeChopEnv
from dip_core.expert import TreeChopExpert
from dip_core.registration import TREECHOP_ID

DiversePolicy = Literal["random", "noisy-expert"]


def rollout(
    env: TreeChopEnv,
    policy: TreeChopExpert | None,
    *,
    seed: int,
    rng: np.random.Generator,
    world_seed: int | None = None,
) -> Episode:
    """Play one episode (in world ``world_seed``, else the env's draw); ``policy=None`` acts
    uniformly at random."""
    obs, info = env.reset(seed=seed, options={"world_seed": world_seed})
    frames, actions, rewards = [obs], [], []
    while True:
        action = int(rng.integers(len(ACTION_NAMES))) if policy is None else policy.act(info)
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs)
        actions.append(action)
        rewards.append(info["task_reward"])
        if terminated or truncated:
            break
    return Episode(
        frames=np.stack(frames),
        actions=np.asarray(actions, np.int64),
        task_reward=np.asarray(rewards, np.float32),
        terminated=bool(terminated),
        truncated=bool(truncated),
    )


def distinct_worlds(cfg: TreeChopConfig, count: int, seed: int) -> list[int]:
    """``count`` training worlds, all different while the pool lasts (a seeded permutation)."""
    pool = cfg.train_seeds
    order = np.random.default_rng([seed, 23]).permutation(len(pool))
    return [pool[int(order[i % len(pool)])] for i in range(count)]


def _writer(out: Path, kind: Literal["task", "diverse"], cfg: TreeChopConfig, overwrite: bool):
    return DemoWriter(
        out,
        kind=kind,
        env_id=TREECHOP_ID,
        env_config=cfg.model_dump(),
        obs_shape=(cfg.size, cfg.size, 3),
        action_names=ACTION_NAMES,
        overwrite=overwrite,
    )


def record_demos(
    out: str | Path,
    *,
    episodes: int = 25,
    config: TreeChopConfig | None = None,
    noise: float = 0.1,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
) -> list[EpisodeEntry]:
    """Record expert demonstrations of the task into ``out`` (appends to a matching dataset).

    Procedural worlds: each episode is played in its own training world (never a held-out one),
    and the manifest records it. Episode ``i`` uses env seed ``seed + i`` and its own noise
    generator, so a dataset is reproducible and an interrupted recording resumes where it stopped.
    """
    cfg = config or TreeChopConfig()
    writer = _writer(Path(out), "task", cfg, overwrite)
    env = TreeChopEnv(cfg, semantic_info=True)
    worlds = distinct_worlds(cfg, episodes, seed)
    entries: list[EpisodeEntry] = []
    bar = tqdm(total=episodes, initial=len(writer), desc="demos", unit="ep", disable=not progress)
    while len(writer) < episodes:
        i = len(writer)
        rng = np.random.default_rng([seed, i])
        expert = TreeChopExpert.for_env(env, noise=noise, rng=rng)
        episode = rollout(env, expert, seed=seed + i, rng=rng, world_seed=worlds[i])
        source = "noisy-expert" if noise > 0 else "expert"
        entries.append(writer.append(episode, source=source, world_seed=env.current_world_seed))
        bar.update(1)
        bar.set_postfix(steps=episode.length, logs=episode.logs)
    bar.close()
    return entries


def record_diverse(
    out: str | Path,
    *,
    worlds: int = 40,
    max_steps: int = 200,
    size: Literal[64, 128] = 64,
    seed: int = 1000,
    overwrite: bool = False,
    progress: bool = True,
) -> list[EpisodeEntry]:
    """Record non-task play on many training worlds (one each), for autoencoder pre-training.

    Even episodes act uniformly at random; odd ones follow a very noisy expert (noise 0.5) that
    chops up to 9 logs, so frames show trees, chopped trees and wood in the inventory. Held-out
    worlds are never recorded: the encoder is judged on frames of worlds it has not seen.
    """
    cfg = TreeChopConfig(size=size, max_steps=max_steps, logs_target=9)
    writer = _writer(Path(out), "diverse", cfg, overwrite)
    env = TreeChopEnv(cfg, semantic_info=True)
    world_seeds = distinct_worlds(cfg, worlds, seed)
    entries: list[EpisodeEntry] = []
    bar = tqdm(
        total=worlds, initial=len(writer), desc="diverse", unit="world", disable=not progress
    )
    while len(writer) < worlds:
        i = len(writer)
        rng = np.random.default_rng([seed, i])
        policy = None if i % 2 == 0 else TreeChopExpert.for_env(env, noise=0.5, rng=rng)
        episode = rollout(env, policy, seed=seed + i, rng=rng, world_seed=world_seeds[i])
        source = "random" if policy is None else "noisy-expert"
        entries.append(writer.append(episode, source=source, world_seed=env.current_world_seed))
        bar.update(1)
    bar.close()
    return entries
