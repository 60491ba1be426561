"""Reward rounds: the training targets of auto labels (soft labels, catch-up ties)."""

from __future__ import annotations

import numpy as np
import torch

from dip_core.config import DipConfig, TrainConfig
from dip_core.preferences import PreferenceRounds
from dip_core.store import PreferenceData


def _data(left_score, right_score, target, source) -> PreferenceData:
    n = len(target)
    emb = np.zeros((n, 3, 2), np.float32)
    left, right = emb.copy(), emb.copy()
    left[:, 0, 0], right[:, 0, 0] = left_score, right_score
    act = np.zeros((n, 3), np.int64)
    return PreferenceData(
        left_emb=left, left_act=act, right_emb=right, right_act=act,
        target=np.asarray(target, np.float32), weight=np.ones(n, np.float32),
        pair_ids=np.arange(n), label_source=np.asarray(source),
    )  # fmt: skip


def _rounds(**dip) -> PreferenceRounds:
    cfg = TrainConfig(dip=DipConfig(**dip))
    rounds = PreferenceRounds(cfg, None, None, None, [], np.random.default_rng(0))
    # a stand-in model whose segment return is the first embedding value of the first step
    rounds._segment_returns = lambda emb, act: torch.from_numpy(emb[:, 0, 0].copy())
    return rounds


def test_auto_labels_are_soft_and_become_ties_once_the_agent_catches_up() -> None:
    # pairs: demo left / agent ahead; demo right / agent behind; demo left / agent behind;
    # a human label the rules never touch
    data = _data([1.0, 0.0, 3.0, 0.0], [2.0, 5.0, 1.0, 9.0], [1, 0, 1, 1],
                 ["auto", "auto", "auto", "human"])  # fmt: skip
    rounds = _rounds(auto_confidence=0.8, catch_up_ties=True)
    first, ties = rounds._auto_targets(data)  # no model before the first round: no ties
    np.testing.assert_allclose(first, [0.8, 0.2, 0.8, 1.0])
    assert ties == 0.0
    rounds.rounds = 1
    later, ties = rounds._auto_targets(data)
    np.testing.assert_allclose(later, [0.5, 0.2, 0.8, 1.0])  # pair 0: agent rated above demo
    assert ties == 1 / 3
    np.testing.assert_array_equal(data.target, [1, 0, 1, 1])  # the stored labels are unchanged
    paper_rule = _rounds()
    paper_rule.rounds = 1
    paper, ties = paper_rule._auto_targets(data)  # the paper's rule: hard labels, no ties
    np.testing.assert_array_equal(paper, data.target)
    assert ties == 0.0


def test_reward_round_schedule_even_or_growing() -> None:
    from dip_core.trainer import round_offset

    assert [round_offset(k, 2500, 1.0) for k in range(4)] == [0, 2500, 5000, 7500]
    grown = [round_offset(k, 2500, 1.5) for k in range(5)]
    assert grown == [0, 2500, 6250, 11875, 20312]
    gaps = [b - a for a, b in zip(grown, grown[1:], strict=False)]
    assert all(abs(g2 / g1 - 1.5) < 0.01 for g1, g2 in zip(gaps, gaps[1:], strict=False))
