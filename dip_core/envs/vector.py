"""A batch of envs (any task's env config) for the trainer, stepped in this process, in worker
processes or in Ray actors.

``step_async`` / ``step_wait`` let the trainer run its SAC updates while the envs step
(``mode="async"``). ``mode="sync"`` steps them in this process when ``step_wait`` is called (used
by tests that patch the env); ``mode="ray"`` steps them in Ray actors (``dip_core.envs.vector_ray``,
``pip install -e ".[ray]"``) as async does in worker processes. All give the same results for the
same seed.

In async mode the envs are split into ``workers`` contiguous chunks, one worker process each,
and a worker steps its chunk one env after the other. The default is one worker for all envs:
on a 2-core machine the learner keeps one core and the envs the other, instead of one process
per env waking up and pre-empting the learner at every step (measured in
``benchmarks/train_speed.py``). Frames come back through shared memory, the rest through a pipe.

Episodes reset in the same step they end (Gymnasium's same-step autoreset): a step result holds
the final observation of an ended episode and the first observation of the next one.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import signal
import traceback
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any, Literal

import numpy as np

from dip_core.envs import EnvConfig
from dip_core.envs.local import STEP_FIELDS, LocalEnvs
from dip_core.run.lifeline import die_with_parent, parent_death_signal_ok

VectorMode = Literal["sync", "async", "ray"]


class EnvWorkerDied(RuntimeError):
    """An env worker process ended without being asked to (killed, or out of memory)."""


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
    died: np.ndarray
    """The episode ended in the agent's death, bool (the env's ``info["died"]``, which the
    agent sees on screen; envs that do not report it never die)."""

    @property
    def ended(self) -> np.ndarray:
        return self.terminated | self.truncated


def _worker(
    conn: Connection,
    cfg: EnvConfig,
    n: int,
    shm_name: str,
    shape: tuple,
    parent: tuple[int, bool] | None = None,
) -> None:
    """Serve ``reset`` / ``step`` / ``close`` for a chunk of ``n`` envs; frames go to ``shm``.

    Ctrl-C in a terminal reaches every process of the group: the worker leaves it to the
    trainer, which finishes its step and checkpoints before it closes the workers. ``parent``:
    the trainer's pid and whether to ask for the parent-death signal; the worker ends with it
    (:func:`dip_core.run.lifeline.die_with_parent`), even killed while this waits on a step."""
    if parent is not None:
        die_with_parent(*parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    shm = SharedMemory(name=shm_name)
    frames = np.ndarray(shape, np.uint8, buffer=shm.buf)
    envs = None
    try:
        envs = LocalEnvs(cfg, n)
        conn.send(("ready", None))
        while True:
            cmd, arg = conn.recv()
            if cmd == "close":
                break
            if cmd == "reset":
                frames[:] = envs.reset(arg)
                conn.send(("ok", None))
            elif cmd == "step":
                obs, rest = envs.step(arg)
                frames[:] = obs
                conn.send(("ok", rest))
    except Exception:  # reported to the trainer, which raises it
        conn.send(("error", traceback.format_exc()))
    finally:
        if envs is not None:
            envs.close()
        del frames
        shm.close()
        conn.close()


class _WorkerPool:
    """Worker processes, each stepping a contiguous chunk of the envs."""

    def __init__(self, cfg: EnvConfig, num_envs: int, workers: int) -> None:
        self.chunks = [c for c in np.array_split(np.arange(num_envs), workers) if c.size]
        ctx = mp.get_context("spawn")  # no forked torch state in the workers
        self.procs, self.conns, self.shms, self.frames = [], [], [], []
        try:
            for chunk in self.chunks:
                shape = (chunk.size, *cfg.obs_shape)
                shm = SharedMemory(create=True, size=int(np.prod(shape)))
                self.shms.append(shm)
                self.frames.append(np.ndarray(shape, np.uint8, buffer=shm.buf))
                parent, child = ctx.Pipe()
                lifeline = (os.getpid(), parent_death_signal_ok())
                proc = ctx.Process(
                    target=_worker,
                    args=(child, cfg, chunk.size, shm.name, shape, lifeline),
                    daemon=True,
                )
                proc.start()
                child.close()
                self.procs.append(proc)
                self.conns.append(parent)
            for i in range(len(self.chunks)):
                self._receive(i)
        except BaseException:
            self.close()
            raise

    def _receive(self, i: int) -> Any:
        try:
            status, payload = self.conns[i].recv()
        except (EOFError, ConnectionResetError):  # reset: it died while its answer was on the way
            code = self.procs[i].exitcode
            raise EnvWorkerDied(f"env worker {i} died (exit code {code})") from None
        if status == "error":
            raise RuntimeError(f"env worker {i} failed:\n{payload}")
        return payload

    def reset(self, seed: int) -> np.ndarray:
        for conn, chunk in zip(self.conns, self.chunks, strict=True):
            conn.send(("reset", seed + int(chunk[0])))
        for i in range(len(self.chunks)):
            self._receive(i)
        return np.concatenate(self.frames)  # a copy: the workers overwrite their buffers

    def step_async(self, actions: np.ndarray) -> None:
        for i, (conn, chunk) in enumerate(zip(self.conns, self.chunks, strict=True)):
            try:
                conn.send(("step", actions[chunk]))
            except (BrokenPipeError, ConnectionResetError):  # it died before the step was sent
                self.procs[i].join(timeout=1)
                code = self.procs[i].exitcode
                raise EnvWorkerDied(f"env worker {i} died (exit code {code})") from None

    def step_wait(self) -> tuple[np.ndarray, dict[str, Any]]:
        parts = [self._receive(i) for i in range(len(self.chunks))]
        rest = {k: np.concatenate([p[k] for p in parts]) for k in STEP_FIELDS}
        rest["final_obs"] = [f for p in parts for f in p["final_obs"]]
        return np.concatenate(self.frames), rest

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
                proc.join()
        for conn in self.conns:
            conn.close()
        self.frames = []
        for shm in self.shms:
            shm.close()
            shm.unlink()
        self.procs, self.conns, self.shms = [], [], []


def _pool(cfg: EnvConfig, num_envs: int, mode: VectorMode, workers: int):
    """The envs' workers: processes (async), Ray actors (ray), none (sync)."""
    if mode == "async":
        return _WorkerPool(cfg, num_envs, workers)
    if mode == "ray":
        from dip_core.envs.vector_ray import RayPool  # imports Ray: only for this mode

        return RayPool(cfg, num_envs, workers)
    return None


class EnvBatch:
    """``num_envs`` envs with same-step autoreset (``workers`` processes in async mode, ``workers``
    Ray actors in ray mode)."""

    def __init__(
        self,
        cfg: EnvConfig,
        num_envs: int,
        mode: VectorMode = "async",
        *,
        workers: int = 1,
    ) -> None:
        if num_envs < 1 or workers < 1:
            raise ValueError(f"need num_envs >= 1 and workers >= 1, got {num_envs=}, {workers=}")
        self.num_envs = num_envs
        self.mode = mode
        self._pool = _pool(cfg, num_envs, mode, workers)
        self._local = LocalEnvs(cfg, num_envs) if mode == "sync" else None
        self._pending: np.ndarray | None = None

    def reset(self, seed: int) -> np.ndarray:
        """Reset every env (env ``i`` with seed ``seed + i``); returns (N, H, W, 3)."""
        if self._pool is not None:
            return self._pool.reset(seed)
        assert self._local is not None
        return self._local.reset(seed)

    def step_async(self, actions: np.ndarray) -> None:
        self._pending = np.asarray(actions, np.int64)
        if self._pool is not None:
            self._pool.step_async(self._pending)

    def step_wait(self) -> BatchStep:
        if self._pending is None:
            raise RuntimeError("step_wait called without step_async")
        if self._pool is not None:
            obs, rest = self._pool.step_wait()
        else:
            assert self._local is not None
            obs, rest = self._local.step(self._pending)
        self._pending = None
        next_obs = obs.copy()
        for i, frame in zip(np.flatnonzero(rest["terminated"] | rest["truncated"]),
                            rest["final_obs"], strict=True):  # fmt: skip
            next_obs[i] = frame
        return BatchStep(
            next_obs=next_obs,
            obs=obs,
            terminated=rest["terminated"],
            truncated=rest["truncated"],
            task_reward=rest["task_reward"],
            died=rest["died"],
        )

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
        if self._local is not None:
            self._local.close()
