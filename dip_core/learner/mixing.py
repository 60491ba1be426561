"""Mixed replay + demo batches and reward relabelling: where rewards reach the agent.

``relabel`` is the single place where a reward enters an RL batch (PEBBLE-style: every sampled
batch is relabelled with the current reward model, so nothing stale stays in the replay). The
methods differ only in the reward function passed to it:

- DIP-RL: ``model_reward`` (the current reward model's reward, stored beside each transition:
  the trainer computes it for new transitions and :func:`refresh_rewards` recomputes the whole
  replay and demo buffer when a retrained model is swapped in, as PEBBLE relabels its buffer;
  ``learned_reward(model)`` computes the same values per batch),
- SQIL: ``sqil_reward`` (demo transitions 1, agent transitions 0),
- SAC baseline: ``env_reward`` (the task reward recorded in the buffers).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

import numpy as np
import torch

from dip_core.learner.replay import Batch, as_float32


class _Sampler(Protocol):
    def sample_slots(self, batch_size: int, rng: np.random.Generator) -> np.ndarray: ...

    def gather(self, idx: np.ndarray, *, half: bool = False) -> Batch: ...


@dataclasses.dataclass(frozen=True)
class MixedBatch:
    """A batch drawn from replay and demos (numpy)."""

    batch: Batch
    """The transitions, replay rows first, then demo rows."""
    is_demo: np.ndarray
    """True for rows drawn from the demonstrations, bool (B,)."""


@dataclasses.dataclass(frozen=True)
class TrainBatch:
    """A relabelled batch as torch tensors: what ``DiscreteSAC.update`` consumes."""

    z: torch.Tensor
    """Embeddings, float32 (B, D)."""
    a: torch.Tensor
    """Actions, int64 (B,)."""
    r: torch.Tensor
    """Rewards from the reward function, float32 (B,)."""
    z_next: torch.Tensor
    """Next embeddings, float32 (B, D)."""
    done: torch.Tensor
    """1.0 where the transition terminated (no bootstrap), float32 (B,)."""
    died: torch.Tensor
    """1.0 where that termination was the agent's death, float32 (B,)."""
    is_demo: torch.Tensor
    """1.0 for demo rows, float32 (B,)."""
    env_reward: torch.Tensor
    """Task reward stored with the transition, float32 (B,)."""
    model_reward: torch.Tensor
    """Reward model's reward stored with the transition, float32 (B,)."""


RewardFn = Callable[[TrainBatch], torch.Tensor]
"""Maps a batch (its ``r`` field is zeros) to rewards (B,)."""


def sample_mixed(
    replay: _Sampler | None,
    demos: _Sampler | None,
    batch_size: int,
    demo_fraction: float,
    rng: np.random.Generator,
) -> MixedBatch:
    """Sample ``round(batch_size * demo_fraction)`` demo rows and the rest from ``replay``.

    Either source may be ``None`` when its share is 0 (e.g. the SAC baseline has no demos).
    """
    if not 0.0 <= demo_fraction <= 1.0:
        raise ValueError(f"demo_fraction must be in [0, 1], got {demo_fraction}")
    n_demo = int(round(batch_size * demo_fraction))
    n_agent = batch_size - n_demo
    parts: list[Batch] = []
    for source, n, name in ((replay, n_agent, "replay"), (demos, n_demo, "demos")):
        if n > 0:
            if source is None:
                raise ValueError(f"{n} rows requested from {name}, but no {name} buffer given")
            parts.append(source.gather(source.sample_slots(n, rng), half=True))
    # merged as stored (float16 embeddings), then widened once: one float32 copy, not two
    fields = [f.name for f in dataclasses.fields(Batch)]
    merged = Batch(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in fields})
    merged = dataclasses.replace(merged, z=as_float32(merged.z), z_next=as_float32(merged.z_next))
    is_demo = np.concatenate([np.zeros(n_agent, bool), np.ones(n_demo, bool)])
    return MixedBatch(batch=merged, is_demo=is_demo)


def relabel(
    mixed: MixedBatch, reward_fn: RewardFn, device: str | torch.device = "cpu"
) -> TrainBatch:
    """Move ``mixed`` to ``device`` and label its rewards with ``reward_fn``."""
    b = mixed.batch

    def t(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x)).to(device)

    unlabelled = TrainBatch(
        z=t(b.z),
        a=t(b.a),
        r=torch.zeros(len(b.a), device=device),
        z_next=t(b.z_next),
        done=t(b.done),
        died=t(b.died),
        is_demo=t(mixed.is_demo.astype(np.float32)),
        env_reward=t(b.env_reward),
        model_reward=t(b.model_reward),
    )
    with torch.no_grad():
        r = reward_fn(unlabelled).detach().to(device=device, dtype=torch.float32).reshape(-1)
    if r.shape != unlabelled.r.shape:
        raise ValueError(f"reward_fn returned shape {tuple(r.shape)}, expected ({len(b.a)},)")
    return dataclasses.replace(unlabelled, r=r)


def through_terminal(batch: TrainBatch, death: str, gamma: float) -> TrainBatch:
    """An imitation method's batch: the target bootstraps through every termination (a 4-log
    success must not end a positive reward), except, with ``death="absorbing"``, a death: it
    leads to an absorbing state paying the batch's lowest reward at every step forever, i.e.
    the target is ``r + gamma * min(r) / (1 - gamma)`` (DAC's absorbing state, with its reward
    set pessimistically rather than learnt). With a learnt reward below zero a plain terminal
    death would pay (it ends the negative rewards); this one never does."""
    if death == "bootstrap" or not bool(batch.died.any()):
        return dataclasses.replace(batch, done=torch.zeros_like(batch.done))
    floor = batch.r.min()
    r = batch.r + batch.died * (gamma * floor / (1.0 - gamma))
    return dataclasses.replace(batch, r=r, done=batch.died.clone())


def sqil_reward(batch: TrainBatch) -> torch.Tensor:
    """SQIL: reward 1 on demo transitions, 0 on agent transitions."""
    return batch.is_demo


def env_reward(batch: TrainBatch) -> torch.Tensor:
    """The task reward recorded in the buffers (SAC baseline only)."""
    return batch.env_reward


def model_reward(batch: TrainBatch) -> torch.Tensor:
    """DIP-RL: the reward model's reward stored with each transition (kept current)."""
    return batch.model_reward


class _Rewarder(Protocol):
    def reward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor: ...


def learned_reward(model: _Rewarder) -> RewardFn:
    """The reward model's (normalised, ensemble-mean) reward of ``(z, a)``, computed per batch."""

    def fn(batch: TrainBatch) -> torch.Tensor:
        return model.reward(batch.z, batch.a)

    return fn


class _Buffer(Protocol):
    valid: np.ndarray
    emb: np.ndarray
    act: np.ndarray
    model_reward: np.ndarray


def rewards_of(model: _Rewarder, z: np.ndarray, a: np.ndarray) -> np.ndarray:
    """``model``'s rewards, float32 (N,), of embeddings ``z`` (N, D) as the replay stores them
    (rounded to float16, so a stored reward equals one computed from a sampled batch)."""
    zt = torch.from_numpy(as_float32(np.asarray(z, np.float16)))
    at = torch.from_numpy(np.asarray(a, np.int64))
    with torch.no_grad():
        return model.reward(zt, at).numpy().astype(np.float32)


def refresh_rewards(buffer: _Buffer, model: _Rewarder, chunk: int = 16384) -> int:
    """Recompute ``buffer.model_reward`` for every valid slot with ``model``; slots done."""
    env, slot = np.nonzero(buffer.valid)
    for i in range(0, env.size, chunk):
        e, s = env[i : i + chunk], slot[i : i + chunk]
        buffer.model_reward[e, s] = rewards_of(model, buffer.emb[e, s], buffer.act[e, s])
    return int(env.size)
