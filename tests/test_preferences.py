"""Reward rounds: the training targets of auto labels (soft labels, catch-up ties)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dip_core.reward.preferences import PreferenceRounds
from dip_core.run.config import DipConfig, TrainConfig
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
    from dip_core.run.trainer import round_offset

    assert [round_offset(k, 2500, 1.0) for k in range(4)] == [0, 2500, 5000, 7500]
    grown = [round_offset(k, 2500, 1.5) for k in range(5)]
    assert grown == [0, 2500, 6250, 11875, 20312]
    gaps = [b - a for a, b in zip(grown, grown[1:], strict=False)]
    assert all(abs(g2 / g1 - 1.5) < 0.01 for g1, g2 in zip(gaps, gaps[1:], strict=False))


def test_early_stopping_can_hold_out_whole_demo_episodes(tmp_path) -> None:
    from dip_core.reward.diagnostics import _group_held
    from dip_core.store import PreferenceStore, SegmentIn

    rng = np.random.default_rng(0)

    def seg(source: str, episode: str, start: int) -> SegmentIn:
        return SegmentIn(source, episode, start, rng.standard_normal((4, 2)), np.zeros(4, int))

    with PreferenceStore.open(tmp_path / "run.db") as store:
        demos = [seg("demo", f"demo-{i % 25}", i % 5) for i in range(500)]
        agents = [seg("agent", "replay-env0", 3) for _ in range(500)]  # one range, not held
        assert not _group_held("replay-env0@0", 0.1, 1)
        ids = np.array(store.add_auto_pairs(demos, agents))
        episode = np.array([f"demo-{i % 25}" for i in range(500)])
        held_episode = np.array([_group_held(e, 0.1, 1) for e in episode])
        assert held_episode.any()

        def stopping(**dip) -> np.ndarray:
            rounds = PreferenceRounds(TrainConfig(dip=DipConfig(**dip)), store, None, None, [],
                                      np.random.default_rng(0))  # fmt: skip
            return rounds._stopping_holdout(ids)

        # by episode: exactly the pairs of the held-out demo episodes
        np.testing.assert_array_equal(stopping(stopping_holdout="episodes"), held_episode)
        # by pair id (the default): every episode lands in training and in the hold-out
        by_pair = stopping()
        assert 0.05 < by_pair.mean() < 0.2
        assert all(by_pair[episode == e].any() and not by_pair[episode == e].all()
                   for e in ("demo-0", "demo-1", "demo-2"))  # fmt: skip


def test_reward_ema_serves_an_average_while_the_fit_keeps_its_own_parameters() -> None:
    from dip_core.reward.model import RewardConfig, RewardModel
    from dip_core.reward.pairs import PreferencePairs

    model = RewardModel(2, 3, RewardConfig(hidden=4, ensemble_size=2), seed=0)
    rounds = PreferenceRounds(TrainConfig(dip=DipConfig(reward_ema=0.75)), None, model, None,
                              [], np.random.default_rng(0))  # fmt: skip
    g = np.random.default_rng(1)
    rows = PreferencePairs(
        left_emb=g.standard_normal((6, 4, 2)).astype(np.float32), left_act=g.integers(0, 3, (6, 4)),
        right_emb=g.standard_normal((6, 4, 2)).astype(np.float32), right_act=g.integers(0, 3, (6, 4)),
        target=np.ones(6, np.float32), weight=np.ones(6, np.float32),
    )  # fmt: skip

    def params() -> dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in model.net.state_dict().items()}

    def fit(shift: float) -> dict[str, torch.Tensor]:
        """What a refit does: move the parameters the fit started from."""
        with torch.no_grad():
            for p in model.net.parameters():
                p.add_(shift)
        return params()

    assert rounds._start_fit() is None  # round 1: nothing to average with
    first = fit(1.0)
    rounds._serve(None, rows, np.ones(6, bool))
    assert all(torch.equal(v, first[k]) for k, v in params().items())
    served = rounds._start_fit()
    assert all(torch.equal(v, first[k]) for k, v in params().items())  # the fit's own start
    second = fit(2.0)
    rounds._serve(served, rows, np.ones(6, bool))
    for k, v in params().items():  # the agent's reward: 0.75 of the old, 0.25 of the new
        torch.testing.assert_close(v, 0.75 * first[k] + 0.25 * second[k])
    z = torch.from_numpy(np.concatenate([rows.left_emb, rows.right_emb]).reshape(-1, 2))
    a = torch.from_numpy(np.concatenate([rows.left_act, rows.right_act]).reshape(-1))
    raw = model.raw_members(z, a).mean(0)
    torch.testing.assert_close(model.norm_mean, raw.mean())  # standardised for what it serves
    rounds._start_fit()
    assert all(torch.equal(v, second[k]) for k, v in params().items())  # the next fit: its own


def test_same_step_pairing_draws_agent_windows_at_the_demo_segments_steps() -> None:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_replay import fill

    from dip_core.learner.replay import EmbeddingReplay

    rb = EmbeddingReplay(capacity=400, emb_dim=3, num_envs=2)
    fill(rb, [[12, 9], [15]], steps=150)  # the embedding holds (env, episode, step) exactly
    steps = rb.episode_steps()
    np.testing.assert_array_equal(steps[rb.valid], rb.emb[rb.valid][:, 2].astype(int))
    rounds = _rounds(pairing="same_step", segment_length=4)
    wanted = [0, 3, 5, 8, 30]  # no 4-step window starts at step 30 here: the nearest one (11)
    refs = rounds._same_step_refs(rb, wanted, 4)
    emb, _ = rb.segments_at(refs, 4)
    np.testing.assert_array_equal(emb[:, 0, 2], [0, 3, 5, 8, 11])
    assert np.all(np.diff(emb[:, :, 2], axis=1) == 1), "each window within one episode"


HUMAN_WEIGHT = 20.0
"""40 answers at 20 outweigh the 270 auto pairs that train (at 0.01 the auto labels win)."""


def test_every_answer_people_give_trains_and_moves_the_reward_their_way(tmp_path) -> None:
    """Auto pairs say "demo better", and their demo sides have feature 1 low; a handful of
    people's answers on pairs whose two agent sides differ only in feature 1 say it is better high. Their answers are never held
    out, and the fitted reward follows them: this fails if the answers are dropped, held out or
    weighted 0."""
    from dip_core.reward.model import RewardConfig, RewardModel, train_reward
    from dip_core.store import PreferenceStore, SegmentIn

    rng = np.random.default_rng(0)

    def seg(source: str, episode: str, start: int, f0: float, f1: float) -> SegmentIn:
        emb = rng.normal(0, 0.1, (4, 3)).astype(np.float32)
        emb[:, 0] += f0
        emb[:, 1] += f1
        return SegmentIn(source, episode, start, emb, np.zeros(4, np.int64))

    with PreferenceStore.open(tmp_path / "run.db") as store:
        # the demos differ from the agent only in feature 1, lower: auto labels price it down
        demos = [seg("demo", f"demo-{i % 25}", i % 6, 0.0, -0.5) for i in range(300)]
        agents = [seg("agent", f"replay-env{i % 8}", (i * 37) % 900, 0.0, 0.5) for i in range(300)]
        store.add_auto_pairs(demos, agents)
        # people: of two agent segments, the one with feature 1 high is better, in 40 pairs
        ids = store.add_segments(
            [seg("agent", f"replay-env{i % 8}", 1000 + i, 0.0, 0.5 if i % 2 else -0.5)
             for i in range(80)]
        )  # fmt: skip
        queries = store.add_pairs(list(zip(ids[0::2], ids[1::2], strict=True)), "query")
        for q in queries:  # the right side has feature 1 high
            store.submit_label(q, "right", source="human", labeler_id="ann", shown_at=1.0,
                               require_lease=False)  # fmt: skip
        cfg = TrainConfig(dip=DipConfig(human_weight=HUMAN_WEIGHT))
        rounds = PreferenceRounds(cfg, store, None, None, [], np.random.default_rng(0))
        data = store.preference_data(human_weight=cfg.dip.human_weight)
        held, stopping = rounds.fit_masks(data, store.pairs(data.pair_ids))
        people = data.label_source == "human"
        assert people.sum() == 40 and not (held | stopping)[people].any()
        assert held[~people].any() and stopping[~people].any(), "auto labels are still held out"
        model = RewardModel(3, 1, RewardConfig(max_iters=300, ensemble_size=1), seed=0)
        train_reward(model, data, model.cfg, np.random.default_rng(0), holdout=stopping,
                     exclude=held)  # fmt: skip
        probe = np.zeros((2, 4, 3), np.float32)
        probe[0, :, 1], probe[1, :, 1] = -0.5, 0.5  # the same agent segment, feature 1 low / high
        low, high = model.segment_returns(probe, np.zeros((2, 4), np.int64)).tolist()
        assert high > low + 1.0, (low, high)


@pytest.mark.parametrize(("agent_better", "want"), [(True, (20 * 0.5 + 30) / 50), (False, 10 / 50)])
def test_reviews_of_demo_vs_agent_pairs_move_the_prior_of_every_auto_label(
    tmp_path, agent_better: bool, want: float
) -> None:
    """30 reviewed demo-vs-agent pairs, all saying the agent was better (or all the demo): the
    prior moves from 0.5 (counted as 20 reviews) towards what people said; a skip counts for
    nothing; without reviews, or with ``prior_from_reviews=0``, it stays."""
    from dip_core.store import PreferenceStore, SegmentIn

    rng = np.random.default_rng(0)

    def seg(source: str, i: int) -> SegmentIn:
        emb = rng.normal(0, 1, (4, 3)).astype(np.float32)
        return SegmentIn(source, f"{source}-{i % 7}", i, emb, np.zeros(4, np.int64))

    with PreferenceStore.open(tmp_path / "run.db") as store:
        sides = ["left" if i % 2 else "right" for i in range(40)]
        auto = store.add_auto_pairs([seg("demo", i) for i in range(40)],
                                    [seg("agent", i) for i in range(40)], demo_side=sides)  # fmt: skip
        cfg = TrainConfig()
        rounds = PreferenceRounds(cfg, store, None, None, [], np.random.default_rng(0))

        def prior(config: TrainConfig = cfg) -> tuple[float, int]:
            data = store.preference_data()
            rounds.cfg = config
            return rounds.pu_prior(data, store.pairs(data.pair_ids))

        assert prior() == (0.5, 0)
        for pair_id, side in zip(auto[:30], sides[:30], strict=True):
            agent_side = "right" if side == "left" else "left"
            store.submit_label(pair_id, agent_side if agent_better else side, source="teacher",
                               labeler_id="teacher-oracle", shown_at=1.0, require_lease=False)  # fmt: skip
        store.submit_label(auto[30], "skip", source="human", labeler_id="ann", shown_at=1.0,
                           require_lease=False)  # fmt: skip
        assert prior() == (pytest.approx(want), 30)
        still = cfg.model_copy(update={"dip": DipConfig(prior_from_reviews=0)})
        assert prior(still) == (0.5, 30)


def test_auto_segments_are_ten_steps_or_short_enough_for_three_quarters_of_the_demos() -> None:
    from dip_core.learner.replay import DemoBuffer
    from dip_core.reward.schedule import auto_segment_length

    assert auto_segment_length([15, 16, 17, 30]) == 10  # long demos: the usual 10 steps
    short = [4, 5, 6, 6, 7, 8, 8, 9, 11, 13]  # MultiRoom-like demos
    length = auto_segment_length(short)
    assert length == 6 and np.mean(np.array(short) >= length) >= 0.75
    assert auto_segment_length([1, 1, 1]) == 2  # never a one-step segment
    lengths = [4, 7, 3]
    demos = DemoBuffer.from_episodes(
        [np.zeros((t + 1, 2), np.float32) for t in lengths],
        [np.zeros(t, np.int64) for t in lengths],
    )
    np.testing.assert_array_equal(demos.episode_lengths, lengths)
    cfg = TrainConfig()
    assert cfg.dip.segment_length == "auto"
    rounds = PreferenceRounds(cfg, None, None, demos, [], np.random.default_rng(0))
    assert rounds.segment_length == 3  # the 25th percentile of 3, 4, 7
    fixed = TrainConfig(dip=DipConfig(segment_length=5))
    assert (
        PreferenceRounds(fixed, None, None, demos, [], np.random.default_rng(0)).segment_length == 5
    )
