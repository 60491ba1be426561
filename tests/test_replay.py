"""Replay and demo buffers: next-embedding bookkeeping, episode ends, segments, persistence."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dip_core.learner.mixing import env_reward, relabel, sample_mixed, sqil_reward
from dip_core.learner.replay import (
    BYTES_PER_TRANSITION_D50,
    DemoBuffer,
    EmbeddingReplay,
    as_float32,
)

torch.set_num_threads(1)
D = 3


def obs(env: int, episode: int, t: int) -> np.ndarray:
    """An embedding that encodes (env, episode, step) exactly in float16."""
    return np.array([env, episode, t], dtype=np.float32)


def fill(rb: EmbeddingReplay, lengths: list[list[int]], steps: int | None = None) -> None:
    """Run ``num_envs`` streams; env e plays episodes of lengths ``lengths[e]`` in turn.

    Even-numbered episodes terminate, odd ones are truncated. ``steps`` defaults to the longest
    total length.
    Actions are ``t % 6``; env reward is ``t``.
    """
    n_envs = rb.num_envs
    ep = [0] * n_envs
    t = [0] * n_envs
    steps = steps or max(sum(x) for x in lengths)
    for _ in range(steps):
        z, zn, a, term, trunc, rew = [], [], [], [], [], []
        for e in range(n_envs):
            length = lengths[e][ep[e] % len(lengths[e])]
            z.append(obs(e, ep[e], t[e]))
            zn.append(obs(e, ep[e], t[e] + 1))
            a.append(t[e] % 6)
            rew.append(t[e])
            end = t[e] + 1 == length
            term.append(end and ep[e] % 2 == 0)
            trunc.append(end and ep[e] % 2 == 1)
            t[e] += 1
            if end:
                ep[e] += 1
                t[e] = 0
        rb.add(
            np.stack(z),
            np.array(a),
            np.stack(zn),
            np.array(term),
            np.array(trunc),
            np.array(rew, np.float32),
        )


def check_transitions(rb: EmbeddingReplay, batch) -> None:
    env, ep, t = batch.z.T
    env_n, ep_n, t_n = batch.z_next.T
    assert np.array_equal(env, env_n) and np.array_equal(ep, ep_n), "z_next left its episode"
    assert np.array_equal(t_n, t + 1), "z_next is not the next step"
    assert np.array_equal(batch.a, t.astype(np.int64) % 6)
    assert np.array_equal(batch.env_reward, t)


def test_next_embedding_across_episode_ends_and_wrap() -> None:
    rb = EmbeddingReplay(capacity=2 * 23, emb_dim=D, num_envs=2)
    fill(rb, [[5, 7, 3], [4, 9]], steps=40)  # 40 steps + tails in 23 slots per env: wraps
    assert rb.steps_added == 40
    batch = rb.sample(500, np.random.default_rng(0))
    check_transitions(rb, batch)
    assert 2 * 15 < len(rb) < 2 * 23, "the rings should hold almost all slots after wrapping"


def test_terminated_vs_truncated() -> None:
    rb = EmbeddingReplay(capacity=200, emb_dim=D, num_envs=1)
    fill(rb, [[4, 4, 4, 4]])  # episodes 0 and 2 terminate, 1 and 3 are truncated
    batch = rb.sample(400, np.random.default_rng(1))
    _, ep, t = batch.z.T
    last = t == 3
    assert np.all(batch.done[last & (ep % 2 == 0)] == 1.0)
    assert np.all(batch.done[last & (ep % 2 == 1)] == 0.0), "truncation must bootstrap"
    assert np.all(batch.done[~last] == 0.0)
    # the final observation of an episode is its z_next, not the next reset frame
    assert np.all(batch.z_next[last][:, 2] == 4)


def test_segments_stay_within_one_episode() -> None:
    rb = EmbeddingReplay(capacity=2 * 31, emb_dim=D, num_envs=2)
    fill(rb, [[6, 11, 8], [9, 13]])
    emb, act, refs = rb.sample_segments(300, 5, np.random.default_rng(2))
    assert emb.shape == (300, 5, D) and act.shape == (300, 5) and refs.shape == (300,)
    assert emb.dtype == np.float32 and act.dtype == np.int64
    env, ep, t = emb[..., 0], emb[..., 1], emb[..., 2]
    assert np.all(env == env[:, :1]) and np.all(ep == ep[:, :1])
    assert np.all(np.diff(t, axis=1) == 1)
    assert np.array_equal(act, t.astype(np.int64) % 6)
    # the vectorised start search agrees with a brute-force walk over the rings
    n = rb.slots_per_env
    ended = rb.terminated | rb.truncated
    brute = {
        e * n + s
        for e in range(rb.num_envs)
        for s in range(n)
        if all(rb.valid[e, (s + j) % n] for j in range(5))
        and not any(ended[e, (s + j) % n] for j in range(4))
    }
    assert set(rb.segment_starts(5).tolist()) == brute and len(brute) > 10
    with pytest.raises(ValueError, match="no segment of 14 steps"):
        rb.sample_segments(1, 14, np.random.default_rng(0))


def test_save_load_round_trip(tmp_path) -> None:
    rb = EmbeddingReplay(capacity=60, emb_dim=D, num_envs=3)
    fill(rb, [[5], [7, 2], [4]])
    path = rb.save(tmp_path / "replay.npz")
    back = EmbeddingReplay.load(path)
    names = ("emb", "act", "valid", "terminated", "truncated", "env_reward", "head", "pending")
    for name in names:
        assert np.array_equal(getattr(rb, name), getattr(back, name)), name
    # a resumed run restarts its envs mid-episode: the buffer cuts the open episodes there
    fill(back, [[5], [7, 2], [4]])
    check_transitions(back, back.sample(200, np.random.default_rng(3)))
    with pytest.raises(ValueError, match="kind"):
        DemoBuffer.load(path)


def test_memory_per_million_transitions() -> None:
    rb = EmbeddingReplay(capacity=10_000, emb_dim=50, num_envs=4)
    per_transition = rb.nbytes / rb.capacity
    assert per_transition == BYTES_PER_TRANSITION_D50
    assert per_transition * 1_000_000 < 300e6


def demo_buffer() -> DemoBuffer:
    eps = [np.stack([obs(0, i, t) for t in range(n + 1)]) for i, n in enumerate([6, 3, 8])]
    acts = [np.arange(len(e) - 1) % 6 for e in eps]
    return DemoBuffer.from_episodes(eps, acts, terminated=[True, False, True])


def test_demo_buffer_interface(tmp_path) -> None:
    demos = demo_buffer()
    assert len(demos) == 17
    batch = demos.sample(300, np.random.default_rng(4))
    _, ep, t = batch.z.T
    assert np.array_equal(batch.z_next[:, 2], t + 1)
    ends = {0: 5, 1: 2, 2: 7}
    last = t == np.vectorize(ends.get)(ep)
    assert np.array_equal(batch.done[last] == 1, ep[last] != 1)
    emb, _, _ = demos.sample_segments(100, 4, np.random.default_rng(5))
    assert np.all(emb[..., 1] == emb[:, :1, 1]) and np.all(np.diff(emb[..., 2], axis=1) == 1)
    back = DemoBuffer.load(demos.save(tmp_path / "demos.npz"))
    assert np.array_equal(back.emb, demos.emb) and np.array_equal(back.episode_starts, [0, 7, 11])


def test_mixed_batches_and_relabel() -> None:
    rb = EmbeddingReplay(capacity=100, emb_dim=D, num_envs=1)
    fill(rb, [[10]])
    mixed = sample_mixed(rb, demo_buffer(), 64, 0.25, np.random.default_rng(6))
    assert mixed.is_demo.sum() == 16 and mixed.batch.z.shape == (64, D)
    sqil = relabel(mixed, sqil_reward)
    assert torch.equal(sqil.r, torch.from_numpy(mixed.is_demo.astype(np.float32)))
    task = relabel(mixed, env_reward)
    assert torch.equal(task.r, torch.from_numpy(mixed.batch.env_reward))
    with pytest.raises(ValueError, match="no demos buffer"):
        sample_mixed(rb, None, 8, 0.5, np.random.default_rng(0))


def test_deaths_are_kept_apart_from_other_terminations(tmp_path) -> None:
    rb = EmbeddingReplay(capacity=40, emb_dim=D, num_envs=2)
    z = np.zeros((2, D), np.float32)
    # env 0 dies, env 1 reports a death flag without terminating (cut off by the time limit)
    rb.add(z, np.array([1, 2]), z + 1, np.array([True, False]), np.array([False, True]),
           died=np.array([True, True]))  # fmt: skip
    rb.add(z + 2, np.array([1, 2]), z + 3, np.array([True, False]), np.array([False, False]))
    assert rb.died[:, 0].tolist() == [True, False] and not rb.died[:, 2:].any()
    batch = rb.sample(64, np.random.default_rng(0))
    assert np.array_equal(batch.died, batch.done * (batch.z[:, 0] == 0))
    # a buffer file written before deaths were recorded reads with none
    path = rb.save(tmp_path / "replay.npz")
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files if k != "died"}
    np.savez(tmp_path / "old.npz", **arrays)
    old = EmbeddingReplay.load(tmp_path / "old.npz")
    assert not old.died.any() and np.array_equal(old.terminated, rb.terminated)
    assert np.array_equal(EmbeddingReplay.load(path).died, rb.died)


def test_an_imitation_target_bootstraps_through_success_not_through_death() -> None:
    from dip_core.learner.mixing import through_terminal

    rb = EmbeddingReplay(capacity=40, emb_dim=D, num_envs=3)
    z = np.arange(3, dtype=np.float32)[:, None] * np.ones((3, D), np.float32)
    # env 0 dies, env 1 succeeds (terminates), env 2 goes on
    rb.add(z, np.zeros(3), z + 10, np.array([True, True, False]), np.zeros(3, bool),
           model_reward=np.array([-2.0, 1.0, 0.5], np.float32),
           died=np.array([True, False, False]))  # fmt: skip
    idx = np.array([0, rb.slots_per_env, 2 * rb.slots_per_env])
    from dip_core.learner.mixing import MixedBatch, model_reward

    batch = relabel(MixedBatch(batch=rb.gather(idx), is_demo=np.zeros(3, bool)), model_reward)
    assert batch.done.tolist() == [1.0, 1.0, 0.0] and batch.died.tolist() == [1.0, 0.0, 0.0]
    kept = through_terminal(batch, "bootstrap", 0.9)
    assert kept.done.tolist() == [0.0, 0.0, 0.0] and torch.equal(kept.r, batch.r)
    absorbing = through_terminal(batch, "absorbing", 0.9)
    # death: its reward, then the batch's lowest reward (-2) forever: -2 + 0.9 * -2 / 0.1
    assert absorbing.done.tolist() == [1.0, 0.0, 0.0]
    np.testing.assert_allclose(absorbing.r.numpy(), [-2.0 - 18.0, 1.0, 0.5], rtol=1e-6)


def test_float16_to_float32_matches_numpy_for_every_half() -> None:
    every = np.arange(2**16, dtype=np.uint16).view(np.float16).reshape(256, 256)[:, ::3]
    ours, numpys = as_float32(every), every.astype(np.float32)
    assert ours.dtype == np.float32 and ours.shape == numpys.shape
    assert np.array_equal(ours, numpys, equal_nan=True)
    with pytest.raises(TypeError, match="float16"):
        as_float32(numpys)
