"""Tests of the reward diagnostics: held-out only, Spearman with ties, AUC, agent preference."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from dip_core.reward.diagnostics import (
    HeldOutSegments,
    RewardDiagnostics,
    average_ranks,
    holdout_agent_segments,
    holdout_mask,
    reward_diagnostics,
    roc_auc,
    spearman,
)
from dip_core.store import PreferenceStore, SegmentIn

# ----------------------------------------------------------------------------- statistics


def brute_force_ranks(x: np.ndarray) -> np.ndarray:
    """1 + number smaller + half of the other equal ones: average ranks by definition."""
    less = (x[None, :] < x[:, None]).sum(1)
    equal = (x[None, :] == x[:, None]).sum(1) - 1
    return 1.0 + less + equal / 2.0


def brute_force_spearman(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.corrcoef(brute_force_ranks(x), brute_force_ranks(y))[0, 1])


def brute_force_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    pos, neg = scores[positive], scores[~positive]
    wins = (pos[:, None] > neg[None, :]) + 0.5 * (pos[:, None] == neg[None, :])
    return float(wins.mean())


@pytest.mark.parametrize("seed", range(5))
def test_average_ranks_and_spearman_with_heavy_ties_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    logs = (rng.random(300) < 0.1) * rng.integers(1, 3, 300)  # ~90% zeros
    learned = np.round(rng.standard_normal(300) + logs, 1)  # some ties too
    np.testing.assert_allclose(average_ranks(logs), brute_force_ranks(logs))
    np.testing.assert_allclose(average_ranks(learned), brute_force_ranks(learned))
    assert spearman(learned, logs) == pytest.approx(brute_force_spearman(learned, logs), abs=1e-12)


def test_spearman_known_values():
    assert spearman(np.array([1, 2, 3, 4]), np.array([10, 20, 30, 40])) == pytest.approx(1.0)
    assert spearman(np.array([1, 2, 3, 4]), np.array([4, 3, 2, 1])) == pytest.approx(-1.0)
    # ranks x: 1, 2, 3, 4; y (ties): 1.5, 1.5, 3, 4 -> r = 0.9486832980505138
    assert spearman(np.array([1, 2, 3, 4]), np.array([0, 0, 1, 2])) == pytest.approx(
        0.9486832980505138
    )
    assert math.isnan(spearman(np.array([1.0, 2.0]), np.zeros(2)))


def test_spearman_matches_scipy_if_installed():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 3, 200), rng.integers(0, 5, 200)
    assert spearman(x, y) == pytest.approx(stats.spearmanr(x, y).statistic)


def test_auc_toy_cases():
    positive = np.array([False, False, True, True])
    assert roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), positive) == pytest.approx(0.75)
    assert roc_auc(np.array([0.0, 0.0, 0.0, 0.0]), positive) == pytest.approx(0.5)
    assert roc_auc(np.array([0.0, 0.0, 1.0, 2.0]), positive) == pytest.approx(1.0)
    assert math.isnan(roc_auc(np.array([1.0, 2.0]), np.array([True, True])))
    rng = np.random.default_rng(1)
    scores, labels = np.round(rng.standard_normal(200), 1), rng.random(200) < 0.1
    assert roc_auc(scores, labels) == pytest.approx(brute_force_auc(scores, labels))


# ----------------------------------------------------------------------------- diagnostics


@dataclasses.dataclass(frozen=True)
class FakeData:
    left_emb: np.ndarray
    left_act: np.ndarray
    right_emb: np.ndarray
    right_act: np.ndarray
    target: np.ndarray
    pair_ids: np.ndarray
    label_source: np.ndarray


def sum_first_feature(emb: np.ndarray, act: np.ndarray) -> np.ndarray:
    """A stand-in reward model: the segment return is the sum of feature 0."""
    return emb[..., 0].sum(-1)


def make_data(left_value: list[float], right_value: list[float], target, source) -> FakeData:
    n, length = len(left_value), 3
    left = np.zeros((n, length, 2), np.float32)
    right = np.zeros((n, length, 2), np.float32)
    left[:, 0, 0], right[:, 0, 0] = left_value, right_value
    return FakeData(
        left_emb=left,
        left_act=np.zeros((n, length), np.int64),
        right_emb=right,
        right_act=np.zeros((n, length), np.int64),
        target=np.asarray(target, np.float32),
        pair_ids=np.arange(1, n + 1),
        label_source=np.asarray(source),
    )


def test_accuracy_by_label_source_and_agent_preferred():
    data = make_data(
        left_value=[1.0, 1.0, 0.0, -1.0, 2.0, 0.0, 1.0],
        right_value=[0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        target=[1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.5],
        source=["auto", "auto", "auto", "auto", "human", "teacher", "human"],
    )
    diag = reward_diagnostics(data, np.ones(7, bool), sum_first_feature)
    assert diag.acc_auto_holdout == pytest.approx(0.5)  # rows 0, 2 right; 1, 3 wrong
    assert diag.n_auto_holdout == 4
    assert diag.acc_human_holdout == pytest.approx(0.25)  # row 4 wrong, row 5 a tie; 6 equal
    assert diag.n_human_holdout == 2
    assert diag.agent_preferred == pytest.approx(0.5)  # the agent wins rows 1 and 3
    sides = ["left", "left", "right", "left", "right", None, None]
    with_sides = reward_diagnostics(data, np.ones(7, bool), sum_first_feature, demo_side=sides)
    assert with_sides.agent_preferred == pytest.approx(0.6)  # row 4's agent (left) wins too


def test_only_held_out_rows_count():
    rng = np.random.default_rng(0)
    n = 40
    data = make_data(
        list(rng.standard_normal(n)),
        list(rng.standard_normal(n)),
        rng.integers(0, 2, n).astype(float),
        rng.choice(["auto", "human"], n),
    )
    holdout = holdout_mask(data.pair_ids, 0.3)
    seen_rows: list[int] = []

    def model(emb: np.ndarray, act: np.ndarray) -> np.ndarray:
        seen_rows.append(emb.shape[0])
        return sum_first_feature(emb, act)

    base = reward_diagnostics(data, holdout, model)
    assert max(seen_rows) == holdout.sum()
    train = ~holdout
    scrambled = dataclasses.replace(
        data,
        left_emb=np.where(
            train[:, None, None], rng.standard_normal(data.left_emb.shape), data.left_emb
        ),
        target=np.where(train, 1 - data.target, data.target),
        label_source=np.where(train, "teacher", data.label_source),
    )
    assert reward_diagnostics(scrambled, holdout, model) == base
    rows = np.flatnonzero(holdout)
    assert reward_diagnostics(data, rows, model) == base


def test_segment_metrics_and_metric_keys():
    logs = np.array([0, 0, 0, 0, 1, 2, 0, 0], float)
    learned = np.array([0.1, 0.3, 0.2, 0.0, 0.5, 0.9, 0.6, 0.1])
    emb = np.zeros((8, 1, 1), np.float32)
    emb[:, 0, 0] = learned
    segments = HeldOutSegments(emb, np.zeros((8, 1), np.int64), logs)
    data = make_data([1.0], [0.0], [1.0], ["auto"])
    diag = reward_diagnostics(data, np.array([0]), sum_first_feature, segments=segments)
    assert diag.spearman == pytest.approx(brute_force_spearman(learned.astype(np.float32), logs))
    assert diag.auc_has_log == pytest.approx(brute_force_auc(learned, logs > 0))
    assert diag.auc_has_log == pytest.approx(11 / 12)  # only 0.6 (no log) beats the 0.5 log
    metrics = diag.to_metrics()
    assert metrics["reward/acc_auto_holdout"] == 1.0
    assert "reward/acc_human_holdout" not in metrics  # no human labels: left out, not NaN
    assert set(metrics) >= {"reward/spearman", "reward/auc_has_log", "reward/agent_preferred"}
    assert all(key.startswith("reward/") for key in metrics)
    assert all(isinstance(v, float) and not math.isnan(v) for v in metrics.values())


def test_works_with_the_torch_reward_model():
    """Each pair appears twice, sides swapped, "left better" both times: whatever the untrained
    model scores, exactly one of the two is right, so the accuracy is 1/2 exactly."""
    pytest.importorskip("torch")
    from dip_core.reward.model import RewardConfig, RewardModel

    model = RewardModel(4, 6, RewardConfig(hidden=8, ensemble_size=2), seed=0)
    rng = np.random.default_rng(0)
    a, b = (rng.standard_normal((3, 3, 4)).astype(np.float32) for _ in range(2))
    data = make_data([0.0] * 6, [0.0] * 6, [1.0] * 6, ["auto"] * 6)
    data = dataclasses.replace(
        data, left_emb=np.concatenate([a, b]), right_emb=np.concatenate([b, a])
    )
    diag = reward_diagnostics(data, np.ones(6, bool), model.segment_returns)
    assert diag.n_auto_holdout == 6 and diag.acc_auto_holdout == 0.5
    flipped = dataclasses.replace(data, target=np.array([1, 1, 1, 0, 0, 0], np.float32))
    acc = reward_diagnostics(flipped, np.ones(6, bool), model.segment_returns).acc_auto_holdout
    assert acc in (0.0, 1 / 3, 2 / 3, 1.0)  # the same 3 comparisons, each right or wrong twice


def test_holdout_mask_is_stable_and_near_the_fraction():
    ids = np.arange(1, 20_001)
    mask = holdout_mask(ids, 0.1)
    assert abs(mask.mean() - 0.1) < 0.01
    np.testing.assert_array_equal(holdout_mask(ids[::7], 0.1), mask[::7])  # per id, not per row
    assert (holdout_mask(ids, 0.1, salt=1) != mask).any()
    assert not holdout_mask(ids, 0.0).any() and holdout_mask(ids, 1.0).all()


def test_holdout_agent_segments_skips_demos_and_trained_segments(tmp_path: Path):
    rng = np.random.default_rng(0)

    def seg(source: str, task_return: float) -> SegmentIn:
        return SegmentIn(
            source, "ep", 0, rng.standard_normal((3, 2)), np.zeros(3, int), task_return
        )

    with PreferenceStore.open(tmp_path / "run.db") as store:
        demo, a, b, c = store.add_segments(
            [seg("demo", 1), seg("agent", 0), seg("agent", 2), seg("agent", 1)]
        )
        held, shared, train = store.add_pairs([(demo, a), (b, c), (c, a)], "query")
        segments = holdout_agent_segments(store, [held, shared], [train])
        np.testing.assert_array_equal(segments.task_return, [2.0])  # b only: a and c are trained
        assert segments.embeddings.shape == (1, 3, 2)
        np.testing.assert_allclose(segments.embeddings[0], store.segment(b).embeddings)
        assert holdout_agent_segments(store, [], []).task_return.size == 0


def test_holdout_by_origin_keeps_whole_demo_episodes_and_replay_ranges_out(tmp_path: Path):
    from dip_core.reward.diagnostics import (
        REPLAY_BLOCK,
        _group_held,
        holdout_by_origin,
        origin_groups,
    )

    rng = np.random.default_rng(1)

    def seg(source: str, episode: str, start: int) -> SegmentIn:
        return SegmentIn(source, episode, start, rng.standard_normal((10, 2)), np.zeros(10, int))

    with PreferenceStore.open(tmp_path / "run.db") as store:
        demos = [seg("demo", f"demo-{i % 25}", int(rng.integers(0, 8))) for i in range(400)]
        agents = [seg("agent", f"replay-env{i % 4}", int(rng.integers(0, 40_000)))
                  for i in range(400)]  # fmt: skip
        first = store.add_auto_pairs(demos[:200], agents[:200])
        held = holdout_by_origin(store, first, 0.1)
        assert 0.05 < held.mean() < 0.5
        # no training pair holds a segment of a held-out demo episode or replay range
        pairs = store.pairs(first)
        origins = store.segment_origins([s for p in pairs for s in (p.left_id, p.right_id)])

        def units(pair_list):
            return {g for p in pair_list for s in (p.left_id, p.right_id)
                    for g in origin_groups(*origins[s])}  # fmt: skip

        train_units = units([p for p, h in zip(pairs, held, strict=True) if not h])
        held_units = {g for g in units(pairs) if _group_held(g, 0.1, 0)}
        assert any(g.startswith("demo-") for g in held_units)  # whole demo episodes held out
        assert any(g.startswith("replay-") for g in held_units)  # and whole replay ranges
        assert not held_units & train_units  # none of their steps is in a training pair
        # stable across rounds: a pair held out once stays held out as pairs are added
        more = store.add_auto_pairs(demos[200:], agents[200:])
        both = holdout_by_origin(store, first + more, 0.1)
        np.testing.assert_array_equal(both[: len(first)], held)
        # a segment across a range boundary touches both ranges
        assert origin_groups("agent", "replay-env0", REPLAY_BLOCK - 3, 10) == [
            "replay-env0@0", "replay-env0@1"]  # fmt: skip
        assert not holdout_by_origin(store, first, 0.0).any()


def test_diagnostics_record_is_frozen():
    diag = RewardDiagnostics(*(math.nan,) * 5, 0, 0, 0)
    assert diag.to_metrics() == {
        "reward/n_auto_holdout": 0.0,
        "reward/n_human_holdout": 0.0,
        "reward/n_segments": 0.0,
    }
    with pytest.raises(dataclasses.FrozenInstanceError):
        diag.spearman = 1.0  # type: ignore[misc]


def test_replay_ranges_of_different_envs_are_held_out_independently():
    from dip_core.reward.diagnostics import _group_held

    for salt in (0, 1):
        held = np.array(
            [[_group_held(f"replay-env{e}@{b}", 0.1, salt) for e in range(8)] for b in range(300)]
        )
        assert abs(held.mean() - 0.1) < 0.03
        # names one character apart are not held out together (CRC32 held all 8 or none)
        per_block = held.sum(1)
        assert ((per_block > 0) & (per_block < 8)).mean() > 0.3
