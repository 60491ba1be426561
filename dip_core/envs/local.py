"""Envs stepped in this process with same-step autoreset: what each env worker process, each
Ray actor and the ``sync`` mode of :class:`~dip_core.envs.vector.EnvBatch` run."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from dip_core.envs import EnvConfig

STEP_FIELDS = ("terminated", "truncated", "task_reward", "died")
"""The per-env arrays of a step besides the frames (``final_obs`` is a list)."""


class LocalEnvs:
    """``n`` envs in this process with same-step autoreset (what one worker runs)."""

    def __init__(self, cfg: EnvConfig, n: int) -> None:
        fns = [cfg.make for _ in range(n)]
        self.venv = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    def reset(self, seed: int) -> np.ndarray:
        obs, _ = self.venv.reset(seed=seed)
        return np.asarray(obs)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """The next observations (reset frames where an episode ended) and the rest of the step:
        ``terminated``, ``truncated``, ``task_reward`` and ``final_obs`` (frames of the ended
        episodes, in the order of their indices)."""
        obs, _, terminated, truncated, info = self.venv.step(actions)
        task_reward = np.asarray(info["task_reward"], np.float32).copy()
        ended = np.flatnonzero(np.asarray(terminated) | np.asarray(truncated))
        final_obs = []
        died = np.zeros(len(task_reward), bool)
        if ended.size:
            final: dict[str, Any] = info["final_info"]
            for i in ended:
                final_obs.append(np.asarray(info["final_obs"][i]))
                task_reward[i] = final["task_reward"][i]
                died[i] = "died" in final and bool(final["died"][i])
        rest = {
            "terminated": np.asarray(terminated, bool),
            "truncated": np.asarray(truncated, bool),
            "task_reward": task_reward,
            "died": died,
            "final_obs": final_obs,
        }
        return np.asarray(obs), rest

    def close(self) -> None:
        self.venv.close()
