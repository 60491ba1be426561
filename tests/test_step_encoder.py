"""The step encoder's ``changed`` dim: what it says, who reads it, and that it is off by default."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dip_core.encoding.autoencoder import AEConfig, FrozenEncoder, PatchEncoder
from dip_core.encoding.step_encoder import StepEncoder, as_step_encoder
from dip_core.reward.model import PatchWindow, RewardConfig, RewardModel

AE = AEConfig(patch_latent=3, num_filters=4)


def _encoder() -> FrozenEncoder:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return FrozenEncoder(PatchEncoder(AE), AE)


def _frames() -> np.ndarray:
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 256, size=(2, 64, 64, 3), dtype=np.uint8)
    return np.stack([a, a, b, b, a])


def test_changed_is_one_where_the_frame_changed_and_at_an_episode_start() -> None:
    enc = StepEncoder(_encoder(), changed_flag=True)
    frames = _frames()
    assert enc.latent_dim == AE.embedding_dim + 1
    z = enc.encode_episode(frames)
    assert z.shape == (5, AE.embedding_dim + 1)
    assert z[:, -1].tolist() == [1.0, 0.0, 1.0, 0.0, 1.0]
    np.testing.assert_array_equal(z[:, :-1], enc.inner.encode(frames))
    first = enc.encode(frames[:2])
    assert first[:, -1].tolist() == [1.0, 1.0]  # a first frame is always 'changed'
    step = enc.encode_next(frames[[1, 2]], prev=first)
    assert step[:, -1].tolist() == [0.0, 1.0]  # frame a after a; frame b after a
    np.testing.assert_array_equal(step, z[[1, 2]])


def test_without_the_flag_the_embedding_is_the_encoders() -> None:
    inner = _encoder()
    for enc in (StepEncoder(inner, changed_flag=False), as_step_encoder(inner)):
        frames = _frames()
        assert enc.latent_dim == AE.embedding_dim
        np.testing.assert_array_equal(enc.encode_episode(frames), inner.encode(frames))
        np.testing.assert_array_equal(enc.encode_next(frames, prev=None), inner.encode(frames))
    wrapped = StepEncoder(inner, changed_flag=True)
    assert as_step_encoder(wrapped) is wrapped


def test_the_reward_view_always_reads_the_changed_dim() -> None:
    view = (PatchWindow(rows=(3, 6), cols=(3, 6)),)
    cfg = RewardConfig(hidden=8, ensemble_size=2, view=view)
    grid = (AE.patches, AE.patch_latent)
    model = RewardModel(AE.embedding_dim + 1, 6, cfg, seed=0, patch_grid=grid)
    assert model.input_index.numel() == 9 * AE.patch_latent + 1
    assert int(model.input_index[-1]) == AE.embedding_dim
    z = torch.zeros(2, AE.embedding_dim + 1)
    z[1, -1] = 1.0
    r = model.reward(z, torch.zeros(2, dtype=torch.int64))
    assert float(r[0]) != float(r[1])  # the model's reward depends on the flag
    plain = RewardModel(AE.embedding_dim, 6, cfg, seed=0, patch_grid=grid)
    assert plain.input_index.numel() == 9 * AE.patch_latent


def test_previous_action_is_the_one_hot_of_the_action_that_led_to_the_frame() -> None:
    enc = StepEncoder(_encoder(), changed_flag=True, previous_action=4)
    d = AE.embedding_dim
    assert enc.latent_dim == d + 5
    frames, actions = _frames(), np.array([3, 0, 2, 1])
    z = enc.encode_episode(frames, actions)
    assert z[0, d : d + 4].tolist() == [0.0] * 4  # no action before the first frame
    assert z[1:, d : d + 4].argmax(1).tolist() == actions.tolist()
    assert z[:, d : d + 4].sum(1).tolist() == [0.0, 1.0, 1.0, 1.0, 1.0]
    assert z[:, -1].tolist() == [1.0, 0.0, 1.0, 0.0, 1.0]
    first = enc.encode(frames[:2])
    np.testing.assert_array_equal(enc.encode_next(frames[[1, 2]], first, actions[:2]), z[[1, 2]])
    with pytest.raises(ValueError, match="needs the actions taken"):
        enc.encode_next(frames[[1, 2]], first)
    with pytest.raises(ValueError, match="needs 4 actions"):
        enc.encode_episode(frames, actions[:2])


def test_a_run_saved_before_the_step_inputs_reads_frames_only(tmp_path) -> None:
    import json

    from dip_core.run.config import TrainConfig, load_config, save_config

    save_config(TrainConfig(), tmp_path)
    assert load_config(tmp_path).changed_flag and load_config(tmp_path).previous_action
    path = tmp_path / "config.json"
    saved = json.loads(path.read_text())
    for key in ("changed_flag", "previous_action", "revisits"):
        del saved["config"][key]  # as a run folder written before these fields existed
    path.write_text(json.dumps(saved))
    old = load_config(tmp_path)
    assert not old.changed_flag and not old.previous_action and not old.revisits


def test_revisits_count_the_episodes_earlier_showings_of_a_frame() -> None:
    from dip_core.encoding.step_encoder import REVISIT_CAP, Visits

    enc = StepEncoder(_encoder(), changed_flag=True, previous_action=4, revisits=True)
    d = AE.embedding_dim
    assert enc.latent_dim == d + 4 + 1 + 1
    frames, actions = _frames(), np.array([3, 0, 2, 1])  # frames a, a, b, b, a
    z = enc.encode_episode(frames, actions)
    assert (z[:, d + 4] * REVISIT_CAP).tolist() == [0.0, 1.0, 0.0, 1.0, 2.0]
    assert z[:, -1].tolist() == [1.0, 0.0, 1.0, 0.0, 1.0]  # 'changed' stays the last dim
    # step by step, two episodes side by side, each with its own memory
    visits = [Visits(), Visits()]
    first = enc.encode(frames[[0, 2]], visits)  # episode 0 shows a, episode 1 shows b
    again = enc.encode_next(frames[[1, 3]], first, actions[:2], visits)  # a again, b again
    assert (again[:, d + 4] * REVISIT_CAP).tolist() == [1.0, 1.0]
    np.testing.assert_array_equal(again[0], z[1])
    fresh = enc.encode(frames[[0]], [Visits()])  # a new episode forgets
    assert fresh[0, d + 4] == 0.0
    many = [Visits()]
    for _ in range(REVISIT_CAP + 3):
        last = enc.encode(frames[[0]], many)
    assert last[0, d + 4] == 1.0  # saturates at the cap
    with pytest.raises(ValueError, match="one Visits per frame"):
        enc.encode(frames[:2])


def test_evaluation_counts_revisits_per_episode() -> None:
    from dip_core.encoding.step_encoder import REVISIT_CAP, run_encoder
    from dip_core.envs.treechop.env import TreeChopConfig
    from dip_core.run.config import TrainConfig
    from dip_core.run.evaluate import evaluate

    cfg = TrainConfig(revisits=True)
    enc = run_encoder(_encoder(), cfg, 6)
    d = AE.embedding_dim
    assert enc.revisits and enc.latent_dim == d + 6 + 2

    class Still:
        """Always 'noop', checking each step's revisit input against its own count of the
        frames each episode showed before."""

        def __init__(self) -> None:
            self.history: list[list[np.ndarray]] = [[], []]
            self.seen: list[float] = []

        def act(self, z, *, greedy, rng):
            for row, past in zip(z, self.history, strict=True):
                before = sum(bool(np.abs(p - row[:d]).max() < 1e-6) for p in past)
                assert row[d + 6] == min(before, REVISIT_CAP) / REVISIT_CAP
                past.append(row[:d].copy())
                self.seen.append(float(row[d + 6]))
            return np.zeros(len(z), np.int64)

    policy = Still()
    result = evaluate(policy, enc, TreeChopConfig(max_steps=8), episodes=2, greedy=True, seed=0)
    assert result.lengths == (8, 8)
    assert max(policy.seen) > 0  # standing still shows a frame again


def test_evaluation_counts_the_episodes_that_ended_going_round_in_circles() -> None:
    from dip_core.envs.treechop.env import TreeChopConfig
    from dip_core.run.evaluate import STUCK_FRAMES, STUCK_WINDOW, evaluate

    enc = StepEncoder(_encoder(), changed_flag=True)
    d = AE.embedding_dim

    class Pace:
        """Episode 0 stands still ('noop'); episode 1 walks left and right, a two-frame loop
        once it is against nothing; both keep their own record of the frames they saw."""

        def __init__(self) -> None:
            self.frames: list[list[bytes]] = [[], []]
            self.t = 0

        def act(self, z, *, greedy, rng):
            for row, seen in zip(z, self.frames, strict=True):
                seen.append(np.round(row[:d].astype(np.float64) / 1e-3).astype(np.int64).tobytes())
            self.t += 1
            return np.array([0, 1 + self.t % 2], np.int64)  # noop; left, right, left, ...

    policy = Pace()
    steps = STUCK_WINDOW + 10
    result = evaluate(policy, enc, TreeChopConfig(max_steps=steps), episodes=2, greedy=True, seed=0)
    expected = tuple(len(set(seen[-STUCK_WINDOW:])) for seen in policy.frames)
    assert result.last_frames == expected
    assert result.stuck(threshold=4) == sum(n <= STUCK_FRAMES for n in expected)
    assert result.stuck(threshold=0) == 0  # every episode 'succeeded'


def test_evaluation_takes_an_encoder_that_hands_back_the_frames_themselves() -> None:
    """A policy on raw pixels (the PPO reference) goes through ``encode(frames)`` alone: the
    encoder has no ``latent_dim``, and frames, not embedding rows, tell revisits apart."""
    from dip_core.envs.treechop.env import TreeChopConfig
    from dip_core.run.evaluate import STUCK_WINDOW, evaluate

    class Pixels:
        def encode(self, frames: np.ndarray) -> np.ndarray:
            return frames

    class Still:
        """Always 'noop', keeping its own record of the frames each episode showed."""

        def __init__(self) -> None:
            self.shapes: set[tuple[int, ...]] = set()
            self.frames: list[list[bytes]] = [[], []]

        def act(self, frames, *, greedy, rng):
            self.shapes.add(frames.shape[1:])
            for frame, seen in zip(frames, self.frames, strict=True):
                seen.append(frame.tobytes())
            return np.zeros(len(frames), np.int64)

    policy = Still()
    steps = STUCK_WINDOW + 5
    result = evaluate(
        policy, Pixels(), TreeChopConfig(max_steps=steps), episodes=2, greedy=True, seed=0
    )
    assert result.lengths == (steps, steps)
    assert len(policy.shapes) == 1 and len(next(iter(policy.shapes))) == 3  # (H, W, C) frames
    expected = tuple(len(set(seen[-STUCK_WINDOW:])) for seen in policy.frames)
    assert result.last_frames == expected
    assert max(expected) < STUCK_WINDOW // 2  # standing still shows few frames (cows move)
