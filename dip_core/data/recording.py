"""Recording demonstrations (the task's scripted expert) and diverse non-task frames for the
autoencoder, for any env config (``dip_core.envs``)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from dip_core.data.demos import (
    MANIFEST_NAME,
    DatasetError,
    DemoWriter,
    Episode,
    EpisodeEntry,
    demo_score,
    load_manifest,
)
from dip_core.envs import EnvConfig
from dip_core.envs.treechop.env import CrafterConfig, TreeChopConfig

logger = logging.getLogger(__name__)

DiversePolicy = Literal["random", "noisy-expert"]
DEMO_EPISODES = 25
"""Demos recorded by default (the paper's 25 human demos)."""
MIN_DEMO_SUCCESS = 0.5
"""Least share of recorded demos that must reach the task's goal: an expert that fails on
most episodes (e.g. a family's scripted expert on a layout it cannot solve) records demos
that teach the learner to fail, so :func:`record_demos` refuses them unless told to keep
them."""


class FailingDemosError(DatasetError):
    """The scripted expert reached the goal on too few of the episodes it recorded."""


DIVERSE_WORLDS = 40
"""Diverse-frame episodes recorded by default for the autoencoder, each in a new world."""


def rollout(
    env: gym.Env,
    policy: Any | None,
    *,
    seed: int,
    rng: np.random.Generator,
    world_seed: int | None = None,
    max_steps: int | None = None,
) -> Episode:
    """Play one episode (in world ``world_seed``, else the env's draw); ``policy`` is an expert
    (``act(info) -> int``), ``None`` acts uniformly at random. With ``max_steps``, the episode
    is cut (truncated) after that many steps."""
    obs, info = env.reset(seed=seed, options={"world_seed": world_seed})
    frames, actions, rewards = [obs], [], []
    n_actions = int(env.action_space.n)
    while True:
        action = int(rng.integers(n_actions)) if policy is None else int(policy.act(info))
        obs, _, terminated, truncated, info = env.step(action)
        frames.append(obs)
        actions.append(action)
        rewards.append(info["task_reward"])
        if max_steps is not None and len(actions) >= max_steps:
            truncated = True
        if terminated or truncated:
            break
    return Episode(
        frames=np.stack(frames),
        actions=np.asarray(actions, np.int64),
        task_reward=np.asarray(rewards, np.float32),
        terminated=bool(terminated),
        truncated=bool(truncated),
    )


def distinct_worlds(cfg: EnvConfig, count: int, seed: int) -> list[int]:
    """``count`` training worlds, all different while the pool lasts (a seeded permutation)."""
    pool = cfg.train_seeds
    order = np.random.default_rng([seed, 23]).permutation(len(pool))
    return [pool[int(order[i % len(pool)])] for i in range(count)]


def episodes_to_record(root: str | Path, default: int) -> int | None:
    """How many episodes a dataset recorded into ``root`` should hold: ``default`` where there is
    none, its planned count where a recording stopped early (recording again resumes it), None
    where a dataset is complete or was imported (it is used as it is)."""
    if not (Path(root) / MANIFEST_NAME).is_file():
        return default
    manifest = load_manifest(root)
    if not manifest.unfinished:
        return None
    logger.info(
        "%s: the recording stopped at %d of %d episodes; recording the rest",
        root, len(manifest.episodes), manifest.planned,
    )  # fmt: skip
    return manifest.planned


def _writer(
    out: Path, kind: Literal["task", "diverse"], cfg: EnvConfig, overwrite: bool, planned: int
) -> DemoWriter:
    return DemoWriter(
        out,
        kind=kind,
        env_id=cfg.id,
        # the settings as given, with what they resolve to (the family's frames) over them
        env_config=cfg.model_dump(mode="json") | cfg.demo_identity(),
        obs_shape=cfg.obs_shape,
        action_names=cfg.task().action_names,
        overwrite=overwrite,
        planned=planned,
    )


def record_demos(
    out: str | Path,
    *,
    episodes: int = DEMO_EPISODES,
    config: EnvConfig | None = None,
    noise: float = 0.1,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
    min_success: float = MIN_DEMO_SUCCESS,
) -> list[EpisodeEntry]:
    """Record expert demonstrations of the task into ``out`` (appends to a matching dataset).

    Procedural worlds: each episode is played in its own training world (never a held-out one),
    and the manifest records it. Episode ``i`` uses env seed ``seed + i`` and its own noise
    generator, so a dataset is reproducible and an interrupted recording resumes where it stopped.

    ``min_success``: the share of the ``episodes`` that must reach the task's goal. Once that
    can no longer happen the recording stops and raises :class:`FailingDemosError`, removing
    the dataset if this call started it (an earlier one's is left as it was); 0 keeps any.
    """
    cfg = config or TreeChopConfig()
    task = cfg.task()
    env = cfg.make(expert=True)
    cfg.make_expert(env, noise=noise, rng=np.random.default_rng(0))  # no expert: fail here,
    started = not (Path(out) / MANIFEST_NAME).is_file() or overwrite
    writer = _writer(Path(out), "task", cfg, overwrite, episodes)  # before a folder exists
    worlds = distinct_worlds(cfg, episodes, seed)
    entries: list[EpisodeEntry] = []
    bar = tqdm(total=episodes, initial=len(writer), desc="demos", unit="ep", disable=not progress)

    def hopeless() -> bool:  # even if every episode left succeeded, too few would
        score = demo_score(writer.manifest, task)
        wins = round(score["success"] * len(writer))
        return wins + episodes - len(writer) < min_success * episodes

    try:
        while len(writer) < episodes and not hopeless():
            i = len(writer)
            rng = np.random.default_rng([seed, i])
            expert = cfg.make_expert(env, noise=noise, rng=rng)
            episode = rollout(env, expert, seed=seed + i, rng=rng, world_seed=worlds[i])
            source = "noisy-expert" if noise > 0 else "expert"
            entries.append(writer.append(episode, source=source, world_seed=worlds[i]))
            bar.update(1)
            bar.set_postfix({"steps": episode.length, task.metric: f"{episode.ret:.2f}"})
    finally:
        bar.close()
        env.close()
    score = demo_score(writer.manifest, task)
    logger.info("%s: %s", out, success_line(score, task))
    if score["episodes"] and score["success"] < min_success:
        if started:
            shutil.rmtree(out, ignore_errors=True)
        kept = "nothing was kept" if started else "the dataset is left as it was"
        stopped = len(writer) < episodes
        raise FailingDemosError(
            f"{out}: {success_line(score, task)}"
            + (f" (stopped there, out of {episodes} planned)" if stopped else "")
            + f", and at least {min_success:.0%} must: demos"
            f" that fail teach the learner to fail ({kept}). The scripted expert of"
            f" {task.env_id} cannot do this task here; check the env and its settings (and"
            f" --noise, {noise:g}), or keep them anyway: dip-rl demos record --keep-failing"
        )
    return entries


def success_line(score: dict[str, float | int], task: Any) -> str:
    """``the demos reach the goal (logs >= 4) in 23 of 25 episodes (92%)``."""
    n = int(score["episodes"])
    wins = round(float(score["success"]) * n)
    return (
        f"the demos reach the goal ({task.metric} >= {task.success_threshold:g}) in {wins} of"
        f" {n} episodes ({100 * float(score['success']):.0f}%)"
    )


def record_diverse(
    out: str | Path,
    *,
    worlds: int = DIVERSE_WORLDS,
    config: EnvConfig | None = None,
    max_steps: int | None = None,
    seed: int = 1000,
    overwrite: bool = False,
    progress: bool = True,
) -> list[EpisodeEntry]:
    """Record non-task play on many training worlds (one each), for autoencoder pre-training.

    Even episodes act uniformly at random; odd ones follow a very noisy expert (noise 0.5), so
    frames show the task's objects in many states (TreeChop: longer episodes that go on to 9
    logs, WoodPickaxe: on after the pickaxe, ``config.diverse()``; ``max_steps`` replaces a
    Crafter task's time limit). Held-out worlds are never
    recorded: the encoder is judged on frames of worlds it has not seen.
    """
    cfg = (config or TreeChopConfig()).diverse()
    if max_steps is not None and isinstance(cfg, CrafterConfig):
        cfg = cfg.model_copy(update={"max_steps": max_steps})
    writer = _writer(Path(out), "diverse", cfg, overwrite, worlds)
    env = cfg.make(expert=True)
    has_expert = cfg.task().expert is not None
    world_seeds = distinct_worlds(cfg, worlds, seed)
    entries: list[EpisodeEntry] = []
    bar = tqdm(
        total=worlds, initial=len(writer), desc="diverse", unit="world", disable=not progress
    )
    while len(writer) < worlds:
        i = len(writer)
        rng = np.random.default_rng([seed, i])
        noisy = has_expert and i % 2 == 1
        policy = cfg.make_expert(env, noise=0.5, rng=rng) if noisy else None
        episode = rollout(env, policy, seed=seed + i, rng=rng, world_seed=world_seeds[i])
        source = "random" if policy is None else "noisy-expert"
        entries.append(writer.append(episode, source=source, world_seed=world_seeds[i]))
        bar.update(1)
    bar.close()
    env.close()
    return entries
