"""Replay of embedded transitions, and the demonstration buffer with the same interface.

Layout (one ring per env stream, ``slots_per_env = capacity // num_envs`` slots each). Slot ``s``
of env ``e`` holds the observation embedding ``z_s``; when it also holds an action it is the start
of a transition whose next embedding is slot ``s + 1`` (mod ring size) of the same env. The next
embedding is therefore stored once: ``add`` writes ``z_next`` into the following slot, and the
next ``add`` of that env overwrites it with the same ``z`` plus its action. When an episode ends
(terminated or truncated) the final observation stays in its slot as an action-less "tail" slot
and the next episode starts one slot later. If an ``add`` brings a ``z`` that differs from the
stored ``z_next`` (say, the envs were reset on resume), the previous step is marked truncated and
a new episode starts, so a transition never points at a foreign next embedding.

Per slot: ``emb`` float16 (D,), ``act`` uint8, ``valid`` / ``terminated`` / ``truncated`` /
``died`` (the termination was the agent's death) bool,
``env_reward`` float32 (the task reward; only the SAC baseline reads it) and ``model_reward``
float32 (the current reward model's reward of the transition, for DIP-RL; derived data, not
saved: :func:`dip_core.learner.mixing.refresh_rewards` rebuilds it). That is ``2 * D + 12`` bytes per
slot, plus one tail slot per episode: with D = 50 about **113 bytes per transition, ~113 MB per
million** (``BYTES_PER_TRANSITION_D50``); with the default step inputs of TreeChop (D = 655:
648 patch codes and 7 extra dims) ~1.3 GB per million. Frames are never stored.

``done`` in sampled batches is ``terminated`` only: the target bootstraps through truncation
(time limits), not through termination.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

REPLAY_SCHEMA_VERSION = 1
BYTES_PER_TRANSITION_D50 = 2 * 50 + 13
_ARRAYS = ("emb", "act", "valid", "terminated", "truncated", "died", "env_reward")
_OPTIONAL = {"died"}
"""Arrays a buffer file written before they existed lacks (read as zeros)."""


def as_float32(x: np.ndarray) -> np.ndarray:
    """A float16 array as float32: exact (every float16 is a float32), converted by torch with the
    CPU's half-precision instructions. numpy's ``astype`` converts one element at a time: for a
    batch of 256 655-d embeddings 0.45 ms against torch's 0.02 ms on this project's 2-core
    machine, and a SAC update converts four such arrays."""
    if x.dtype != np.float16:
        raise TypeError(f"as_float32 converts float16 arrays, got {x.dtype}")
    return torch.from_numpy(np.ascontiguousarray(x)).float().numpy()


@dataclasses.dataclass(frozen=True)
class Batch:
    """A uniformly sampled batch of transitions (numpy, ready for ``torch.from_numpy``)."""

    z: np.ndarray
    """Embeddings, float32 (B, D)."""
    a: np.ndarray
    """Actions, int64 (B,)."""
    z_next: np.ndarray
    """Next embeddings (same env stream, same episode), float32 (B, D)."""
    done: np.ndarray
    """1.0 where the transition terminated the episode (no bootstrap), else 0.0; float32 (B,)."""
    died: np.ndarray
    """1.0 where that termination was the agent's death, float32 (B,)."""
    env_reward: np.ndarray
    """Task reward recorded with the transition, float32 (B,). Only the SAC baseline uses it."""
    model_reward: np.ndarray
    """The reward model's reward stored with the transition, float32 (B,) (DIP-RL)."""
    indices: np.ndarray
    """Flat slot indices ``env * slots_per_env + slot``, int64 (B,)."""


def _window_sums(x: np.ndarray, width: int) -> np.ndarray:
    """Sums of ``x`` over windows ``[s, s + width)`` along axis 1 (for every valid ``s``)."""
    cs = np.concatenate([np.zeros((x.shape[0], 1), np.int64), np.cumsum(x, axis=1)], axis=1)
    return cs[:, width:] - cs[:, :-width]


class _StepRings:
    """Storage and sampling shared by ``EmbeddingReplay`` and ``DemoBuffer``."""

    def __init__(self, slots_per_env: int, emb_dim: int, num_envs: int):
        if slots_per_env < 2 or emb_dim < 1 or num_envs < 1:
            raise ValueError(
                f"need slots_per_env >= 2, emb_dim >= 1, num_envs >= 1; got "
                f"{slots_per_env=}, {emb_dim=}, {num_envs=}"
            )
        self.slots_per_env = slots_per_env
        self.emb_dim = emb_dim
        self.num_envs = num_envs
        shape = (num_envs, slots_per_env)
        self.emb = np.zeros((*shape, emb_dim), dtype=np.float16)
        self.act = np.zeros(shape, dtype=np.uint8)
        self.valid = np.zeros(shape, dtype=bool)
        self.terminated = np.zeros(shape, dtype=bool)
        self.truncated = np.zeros(shape, dtype=bool)
        self.died = np.zeros(shape, dtype=bool)
        self.env_reward = np.zeros(shape, dtype=np.float32)
        self.model_reward = np.zeros(shape, dtype=np.float32)

    def __len__(self) -> int:
        """Number of sampleable transitions."""
        return int(self.valid.sum())

    @property
    def nbytes(self) -> int:
        """Bytes held by the storage arrays."""
        return int(sum(getattr(self, name).nbytes for name in _ARRAYS)) + self.model_reward.nbytes

    def _split(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return flat // self.slots_per_env, flat % self.slots_per_env

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """Sample ``batch_size`` transitions uniformly (with replacement) among valid slots."""
        return self.gather(self.sample_slots(batch_size, rng))

    def sample_slots(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """Flat indices, int64 (B,), of ``batch_size`` transitions drawn uniformly (with
        replacement) among valid slots: what :meth:`sample` gathers."""
        flat_valid = self.valid.reshape(-1)
        if not flat_valid.any():  # not len(self): counting every slot cost 0.2 ms a batch
            raise ValueError("cannot sample from an empty buffer: add transitions first")
        picked: list[np.ndarray] = []
        need = batch_size
        for _ in range(8):  # rejection sampling: invalid slots are rare (one tail per episode)
            cand = rng.integers(0, flat_valid.size, size=2 * need + 8)
            cand = cand[flat_valid[cand]][:need]
            picked.append(cand)
            need -= cand.size
            if need == 0:
                break
        if need > 0:  # sparse buffer: sample from the explicit index list
            picked.append(rng.choice(np.flatnonzero(flat_valid), size=need))
        return np.concatenate(picked).astype(np.int64)

    def gather(self, idx: np.ndarray, *, half: bool = False) -> Batch:
        """The transitions at flat slots ``idx``. With ``half`` the embeddings stay float16, as
        stored (:func:`dip_core.learner.mixing.sample_mixed` merges two sources before converting)."""
        # Rows taken by flat index from the (env * slot)-flattened arrays: the same values as
        # indexing with (env, slot), in about half the time.
        env, slot = self._split(idx)
        nxt = env * self.slots_per_env + (slot + 1) % self.slots_per_env
        emb = self.emb.reshape(-1, self.emb_dim)
        wide = (lambda x: x) if half else as_float32

        def take(a: np.ndarray) -> np.ndarray:
            return a.reshape(-1).take(idx)

        return Batch(
            z=wide(emb.take(idx, axis=0)),
            a=take(self.act).astype(np.int64),
            z_next=wide(emb.take(nxt, axis=0)),
            done=take(self.terminated).astype(np.float32),
            died=take(self.died).astype(np.float32),
            env_reward=take(self.env_reward),
            model_reward=take(self.model_reward),
            indices=idx,
        )

    def segment_starts(self, length: int) -> np.ndarray:
        """Flat indices of slots that start ``length`` consecutive steps of one episode."""
        if length < 1:
            raise ValueError(f"segment length must be >= 1, got {length}")
        # A window [s, s + length) is good when every slot starts a transition and no step but
        # the last ends the episode. Wrap-around is handled by appending the first columns.
        n = self.slots_per_env
        if length > n:
            return np.zeros(0, dtype=np.int64)
        ext = np.concatenate
        invalid = ext([~self.valid, ~self.valid[:, : length - 1]], axis=1)
        ends = self.terminated | self.truncated
        ends = ext([ends, ends[:, : length - 1]], axis=1)
        n_invalid = _window_sums(invalid, length)[:, :n]
        n_ends = _window_sums(ends, length - 1)[:, :n] if length > 1 else 0
        ok = (n_invalid == 0) & (n_ends == 0)
        env, slot = np.nonzero(ok)
        return (env * n + slot).astype(np.int64)

    def sample_segments(
        self, n: int, length: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sample ``n`` segments of ``length`` consecutive steps, each within one episode.

        Returns ``(emb (n, L, D) float32, act (n, L) int64, refs (n,) int64)`` where ``refs`` are
        the flat start indices (``env * slots_per_env + slot``).
        """
        starts = self.segment_starts(length)
        if starts.size == 0:
            raise ValueError(
                f"no segment of {length} steps within one episode is stored "
                f"({len(self)} transitions): collect longer episodes or shorten the segments"
            )
        refs = rng.choice(starts, size=n)
        return (*self.segments_at(refs, length), refs)

    def segments_at(self, refs: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Embeddings (n, L, D) float32 and actions (n, L) int64 of the segments starting at flat
        indices ``refs`` (each a start :meth:`segment_starts` gives)."""
        rows, slots = self._windows(refs, length)
        return as_float32(self.emb[rows, slots]), self.act[rows, slots].astype(np.int64)

    def _windows(self, refs: np.ndarray, length: int) -> tuple[np.ndarray, np.ndarray]:
        """Index arrays (env (n, 1), slot (n, L)) of the segments starting at flat ``refs``."""
        env, slot = self._split(np.asarray(refs, np.int64))
        return env[:, None], (slot[:, None] + np.arange(length)[None, :]) % self.slots_per_env

    def env_rewards(self, refs: np.ndarray, length: int) -> np.ndarray:
        """Task rewards (n, L) of the segments starting at flat indices ``refs`` (as returned by
        :meth:`sample_segments`). EVALUATION ONLY: never part of a learner's batch."""
        return self.env_reward[self._windows(refs, length)]

    def _meta(self) -> dict:
        return {
            "schema_version": REPLAY_SCHEMA_VERSION,
            "kind": type(self).__name__,
            "slots_per_env": self.slots_per_env,
            "emb_dim": self.emb_dim,
            "num_envs": self.num_envs,
        }

    def save(self, path: str | Path, extra: dict[str, np.ndarray] | None = None) -> Path:
        """Write the buffer to ``path`` (``.npz``, no pickle) and return the path."""
        path = Path(path)
        arrays = {name: getattr(self, name) for name in _ARRAYS} | (extra or {})
        meta = np.array(json.dumps(self._meta()))
        np.savez(path, meta=meta, **arrays)
        return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")

    @staticmethod
    def _read(path: str | Path, kind: str) -> tuple[dict, dict[str, np.ndarray]]:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"replay file {path} does not exist")
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        if "meta" not in arrays:
            raise ValueError(f"{path}: missing 'meta' entry: not a dip-rl buffer file")
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("schema_version") != REPLAY_SCHEMA_VERSION or meta.get("kind") != kind:
            raise ValueError(
                f"{path}: field 'schema_version'/'kind' is {meta.get('schema_version')}/"
                f"{meta.get('kind')}, expected {REPLAY_SCHEMA_VERSION}/{kind}"
            )
        return meta, arrays

    def _fill(self, path: Path | str, arrays: dict[str, np.ndarray]) -> None:
        for name in _ARRAYS:
            have = getattr(self, name)
            if name in _OPTIONAL and name not in arrays:
                continue  # written before the array existed: it stays zeros
            if name not in arrays or arrays[name].shape != have.shape:
                got = arrays[name].shape if name in arrays else "missing"
                raise ValueError(f"{path}: array '{name}' is {got}, expected {have.shape}")
            have[...] = arrays[name]


class EmbeddingReplay(_StepRings):
    """Ring replay of embedded transitions from ``num_envs`` parallel env streams.

    Example:
        >>> rb = EmbeddingReplay(capacity=100, emb_dim=4, num_envs=2)
        >>> z = np.zeros((2, 4), np.float32)
        >>> rb.add(z, np.array([1, 2]), z + 1, np.array([False, True]), np.array([False, False]))
        >>> len(rb)
        2
    """

    def __init__(self, capacity: int, emb_dim: int, num_envs: int = 1):
        super().__init__(capacity // max(num_envs, 1), emb_dim, num_envs)
        self.capacity = capacity
        self.head = np.zeros(num_envs, dtype=np.int64)
        """Per env: the slot of the current observation (the next transition's start)."""
        self.pending = np.zeros(num_envs, dtype=bool)
        """Per env: the head slot holds the previous step's ``z_next`` (the episode goes on)."""
        self.steps_added = 0

    def add(
        self,
        z: np.ndarray,
        a: np.ndarray,
        z_next: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        env_reward: np.ndarray | None = None,
        model_reward: np.ndarray | None = None,
        died: np.ndarray | None = None,
    ) -> None:
        """Add one step of every env: ``z``/``z_next`` (num_envs, D), the rest (num_envs,).

        ``z_next`` is the observation the action led to (for an ending episode: the final
        observation, not the reset observation of the next episode).
        """
        e = np.arange(self.num_envs)
        n = self.slots_per_env
        self._break_streams(np.asarray(z))
        h = self.head
        nxt = (h + 1) % n
        self.emb[e, h] = z
        self.act[e, h] = a
        self.valid[e, h] = True
        self.terminated[e, h] = terminated
        self.truncated[e, h] = truncated
        self.died[e, h] = False if died is None else np.asarray(died, bool) & terminated
        self.env_reward[e, h] = 0.0 if env_reward is None else env_reward
        self.model_reward[e, h] = 0.0 if model_reward is None else model_reward
        self.emb[e, nxt] = z_next
        self._clear(e, nxt)
        ended = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        self.head = np.where(ended, (h + 2) % n, nxt)
        self._clear(e[ended], self.head[ended])  # the next episode's first slot
        self.pending = ~ended
        self.steps_added += 1

    def episode_steps(self) -> np.ndarray:
        """Per slot (num_envs, slots_per_env), int64: which step of its episode the slot's
        transition is (0: the first), or -1 for a slot without a transition and for the steps of
        an episode whose start the ring has overwritten."""
        n = self.slots_per_env
        out = np.full((self.num_envs, n), -1, np.int64)
        idx = np.arange(n)
        for e in range(self.num_envs):
            order = (self.head[e] + 1 + idx) % n  # oldest slot first
            valid = self.valid[e, order]
            ended = (self.terminated | self.truncated)[e, order]
            # an episode starts at a valid slot after an empty or an episode-ending slot; a valid
            # run at the very start of the order began before the oldest slot kept
            starts = valid & np.concatenate([[False], ~valid[:-1] | ended[:-1]])
            last = np.maximum.accumulate(np.where(starts, idx, -1))
            out[e, order] = np.where(valid & (last >= 0), idx - last, -1)
        return out

    def _break_streams(self, z: np.ndarray) -> None:
        """Where ``z`` is not the ``z_next`` stored by the previous ``add`` (e.g. the envs were
        reset on resume), end the previous episode there as truncated and start a new one."""
        e = np.flatnonzero(self.pending)
        h = self.head[e]
        broken = e[np.any(self.emb[e, h] != z[e].astype(np.float16), axis=-1)]
        if broken.size == 0:
            return
        prev = (self.head[broken] - 1) % self.slots_per_env
        self.truncated[broken, prev] = True
        self.head[broken] = (self.head[broken] + 1) % self.slots_per_env
        self._clear(broken, self.head[broken])

    def _clear(self, env: np.ndarray, slot: np.ndarray) -> None:
        self.valid[env, slot] = False
        self.terminated[env, slot] = False
        self.truncated[env, slot] = False
        self.died[env, slot] = False

    def _meta(self) -> dict:
        return super()._meta() | {"capacity": self.capacity, "steps_added": self.steps_added}

    def save(self, path: str | Path, extra: dict[str, np.ndarray] | None = None) -> Path:
        return super().save(path, {"head": self.head, "pending": self.pending} | (extra or {}))

    @classmethod
    def load(cls, path: str | Path) -> EmbeddingReplay:
        """Read a buffer written by ``save``."""
        meta, arrays = cls._read(path, cls.__name__)
        rb = cls(meta["capacity"], meta["emb_dim"], meta["num_envs"])
        rb._fill(path, arrays)
        rb.head[...] = arrays["head"]
        rb.pending[...] = arrays["pending"]
        rb.steps_added = int(meta["steps_added"])
        return rb


class DemoBuffer(_StepRings):
    """Demonstration episodes with the replay's ``sample`` / ``sample_segments`` interface."""

    def __init__(self, total_slots: int, emb_dim: int):
        super().__init__(max(total_slots, 2), emb_dim, num_envs=1)
        self.episode_starts = np.zeros(0, dtype=np.int64)
        """Slot index where each episode starts, int64 (n_episodes,)."""

    @classmethod
    def from_episodes(
        cls,
        embeddings: Sequence[np.ndarray],
        actions: Sequence[np.ndarray],
        terminated: Sequence[bool] | bool = True,
        env_rewards: Sequence[np.ndarray] | None = None,
    ) -> DemoBuffer:
        """Build from episodes: ``embeddings[i]`` (T_i + 1, D), ``actions[i]`` (T_i,).

        ``terminated`` (per episode or one value) says whether the last step ended the episode
        for good (no bootstrap) or was cut off (bootstrap through it).
        """
        if len(embeddings) != len(actions) or not embeddings:
            raise ValueError(
                f"need >= 1 episode and as many action arrays as embedding arrays, "
                f"got {len(embeddings)} and {len(actions)}"
            )
        term = [terminated] * len(actions) if isinstance(terminated, bool) else list(terminated)
        dim = int(embeddings[0].shape[1])
        buf = cls(sum(len(x) for x in embeddings), dim)
        starts, pos = [], 0
        for i, (z, a) in enumerate(zip(embeddings, actions, strict=True)):
            t = len(a)
            if z.shape != (t + 1, dim) or t < 1:
                raise ValueError(
                    f"episode {i}: embeddings {z.shape} must be (T+1, {dim}) for "
                    f"actions of length T = {t} >= 1"
                )
            buf.emb[0, pos : pos + t + 1] = z
            buf.act[0, pos : pos + t] = a
            buf.valid[0, pos : pos + t] = True
            buf.terminated[0, pos + t - 1] = bool(term[i])
            buf.truncated[0, pos + t - 1] = not term[i]
            if env_rewards is not None:
                buf.env_reward[0, pos : pos + t] = env_rewards[i]
            starts.append(pos)
            pos += t + 1
        buf.episode_starts = np.asarray(starts, dtype=np.int64)
        return buf

    @property
    def episode_lengths(self) -> np.ndarray:
        """Actions of each episode, int64 (n_episodes,) (an episode holds ``T + 1`` slots)."""
        ends = np.append(self.episode_starts[1:], int(self.valid.sum()) + len(self.episode_starts))
        return (ends - self.episode_starts - 1).astype(np.int64)

    def save(self, path: str | Path, extra: dict[str, np.ndarray] | None = None) -> Path:
        return super().save(path, {"episode_starts": self.episode_starts} | (extra or {}))

    @classmethod
    def load(cls, path: str | Path) -> DemoBuffer:
        """Read a buffer written by ``save``."""
        meta, arrays = cls._read(path, cls.__name__)
        buf = cls(meta["slots_per_env"], meta["emb_dim"])
        buf._fill(path, arrays)
        buf.episode_starts = arrays["episode_starts"].astype(np.int64)
        return buf
