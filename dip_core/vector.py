"""A batch of TreeChop envs for the trainer, stepped in this process or in worker processes.

``step_async`` / ``step_wait`` let the trainer run its SAC updates while the workers step the envs
(``mode="async"``: one process per env, Gymnasium's ``AsyncVectorEnv``). ``mode="sync"`` steps
them in this process when ``step_wait`` is called (used by tests that patch the env).
Episodes reset in the same step they end (Gymnasium's same-step autoreset): a step result holds
the final observation of an ended episode and the first observation of the next one.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from dip_core.env import TreeChopConfig, TreeChopEnv

VectorMode = Literal["sync", "async"]


@dataclasses.dataclass(frozen=True)
class BatchStep:
    """One step of every env, shapes (N, ...)."""

    next_obs: np.ndarray
    """The observation each action led to; for an ended episode its final observation."""
    obs: np.ndarray
    """The observation to act on next: ``next_obs``, or the reset frame where an episode ended."""
    terminated: np.ndarray
    truncated: np.ndarray
    task_reward: np.ndarray
    """Task reward of the step, float32 (evaluation, the SAC baseline and the teacher only)."""
    logs: np.ndarray
    """Logs collected so far in the episode the step belongs to, int64."""

    @property
    def ended(self) -> np.ndarray:
        return self.terminated | self.truncated


class _TreeChopFactory:
    """A picklable env constructor (worker processes are spawned)."""

    def __init__(self, cfg: TreeChopConfig) -> None:
        self.cfg = cfg

    def __call__(self) -> TreeChopEnv:
        return TreeChopEnv(self.cfg)


class EnvBatch:
    """``num_envs`` TreeChop envs with same-step autoreset."""

    def __init__(self, cfg: TreeChopConfig, num_envs: int, mode: VectorMode = "async") -> None:
        fns = [_TreeChopFactory(cfg) for _ in range(num_envs)]
        reset = gym.vector.AutoresetMode.SAME_STEP
        if mode == "async":
            self._venv: gym.vector.VectorEnv = gym.vector.AsyncVectorEnv(
                fns, context="spawn", autoreset_mode=reset
            )
        else:
            self._venv = gym.vector.SyncVectorEnv(fns, autoreset_mode=reset)
        self.num_envs = num_envs

    def reset(self, seed: int) -> np.ndarray:
        """Reset every env (env ``i`` with seed ``seed + i``); returns (N, H, W, 3)."""
        obs, _ = self._venv.reset(seed=seed)
        return np.asarray(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._pending = np.asarray(actions, np.int64)
        if isinstance(self._venv, gym.vector.AsyncVectorEnv):
            self._venv.step_async(self._pending)

    def step_wait(self) -> BatchStep:
        if isinstance(self._venv, gym.vector.AsyncVectorEnv):
            obs, _, terminated, truncated, info = self._venv.step_wait()
        else:
            obs, _, terminated, truncated, info = self._venv.step(self._pending)
        obs = np.asarray(obs)
        next_obs = obs.copy()
        task_reward = np.asarray(info["task_reward"], np.float32).copy()
        logs = np.asarray(info["logs"], np.int64).copy()
        ended = np.flatnonzero(np.asarray(terminated) | np.asarray(truncated))
        if ended.size:
            final: dict[str, Any] = info["final_info"]
            for i in ended:
                next_obs[i] = info["final_obs"][i]
                task_reward[i] = final["task_reward"][i]
                logs[i] = final["logs"][i]
        return BatchStep(
            next_obs=next_obs,
            obs=obs,
            terminated=np.asarray(terminated, bool),
            truncated=np.asarray(truncated, bool),
            task_reward=task_reward,
            logs=logs,
        )

    def close(self) -> None:
        self._venv.close()
