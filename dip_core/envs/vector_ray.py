"""``EnvBatch(mode="ray")``: the envs step in Ray actors instead of worker processes.

The envs are split into ``workers`` contiguous chunks as in async mode, one actor each; a step
sends each actor its chunk's actions and ``step_wait`` gathers the results, so the trainer's
SAC updates run while the envs step, and the results are those of ``sync`` for the same seed.
The actors reserve no CPU (``num_cpus=0``), like the async worker processes: a run that is
itself a sweep's Ray task of one CPU still gets its envs on a full cluster. Ray is started
(``connect``: a local instance, or the cluster at ``RAY_ADDRESS``) unless it is running already,
and stopped again on ``close``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dip_core.envs import EnvConfig
from dip_core.envs.local import STEP_FIELDS, LocalEnvs
from dip_core.run.ray_init import connect, import_ray

ray = import_ray()


@ray.remote(num_cpus=0)
class _EnvActor:
    """A chunk of envs (what one async worker process steps), in a Ray actor."""

    def __init__(self, cfg: EnvConfig, n: int) -> None:
        self.envs = LocalEnvs(cfg, n)

    def reset(self, seed: int) -> np.ndarray:
        return self.envs.reset(seed)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        return self.envs.step(actions)

    def close(self) -> None:
        self.envs.close()


class RayPool:
    """``workers`` env actors, each stepping a contiguous chunk of the envs (the interface of
    ``vector``'s worker pool: ``reset``, ``step_async``, ``step_wait``, ``close``)."""

    def __init__(self, cfg: EnvConfig, num_envs: int, workers: int) -> None:
        self.started = not ray.is_initialized()
        if self.started:
            connect()
        self.chunks = [c for c in np.array_split(np.arange(num_envs), workers) if c.size]
        self.actors = [_EnvActor.remote(cfg, int(c.size)) for c in self.chunks]
        self._refs: list = []

    def _gather(self, refs: list) -> list:
        out = []
        for i, ref in enumerate(refs):
            try:
                out.append(ray.get(ref))
            except ray.exceptions.RayError as exc:  # the env raised, or its actor died
                raise RuntimeError(f"env actor {i} failed:\n{exc}") from None
        return out

    def reset(self, seed: int) -> np.ndarray:
        refs = [
            a.reset.remote(seed + int(c[0])) for a, c in zip(self.actors, self.chunks, strict=True)
        ]
        return np.concatenate(self._gather(refs))  # a copy: Ray's arrays are read-only

    def step_async(self, actions: np.ndarray) -> None:
        self._refs = [
            a.step.remote(actions[c]) for a, c in zip(self.actors, self.chunks, strict=True)
        ]

    def step_wait(self) -> tuple[np.ndarray, dict[str, Any]]:
        parts = self._gather(self._refs)
        self._refs = []
        rest = {k: np.concatenate([p[k] for _, p in parts]) for k in STEP_FIELDS}
        rest["final_obs"] = [f for _, p in parts for f in p["final_obs"]]
        return np.concatenate([obs for obs, _ in parts]), rest

    def close(self) -> None:
        for actor in self.actors:
            try:
                ray.get(actor.close.remote())
            except ray.exceptions.RayError:
                pass  # died already; killed below all the same
            ray.kill(actor)
        self.actors = []
        if self.started:
            ray.shutdown()
            self.started = False
