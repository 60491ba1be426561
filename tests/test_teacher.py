"""Tests of the simulated teacher: noise models, presets, selection, and labelling a real store."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from dip_core.reward.teacher import (
    PRESETS,
    SimulatedTeacher,
    TeacherConfig,
    answerable_pairs,
    choose,
    discounted_returns,
    make_teacher,
    preference_probability,
    scripted_labels,
)
from dip_core.store import PreferenceStore, SegmentIn

N = 5000


def sigmoid(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return 1.0 / (1.0 + np.exp(-x))


# ----------------------------------------------------------------------------- noise models


def _integer_returns(preset: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left returns, right returns, the preset's answers) for N pairs of 0-2 logs a side."""
    rng = np.random.default_rng(0)
    left = rng.integers(0, 3, N).astype(float)
    right = rng.integers(0, 3, N).astype(float)
    return left, right, scripted_labels(make_teacher(preset), left, right, rng)


def test_oracle_prefers_the_higher_return_and_answers_equal_on_ties():
    left, right, labels = _integer_returns("oracle")
    assert set(labels[left > right]) == {"left"}
    assert set(labels[left < right]) == {"right"}
    assert set(labels[left == right]) == {"equal"}


def test_the_coin_teacher_flips_a_coin_on_ties():
    left, right, labels = _integer_returns("coin")
    assert set(labels[left > right]) == {"left"}
    ties = labels[left == right]
    assert set(ties) == {"left", "right"}
    assert abs(np.mean(ties == "left") - 0.5) < 4 * math.sqrt(0.25 / ties.size)


@pytest.mark.parametrize("preset", ["noisy", "mistake"])
def test_mistake_flips_about_ten_percent(preset):
    rng = np.random.default_rng(1)
    right = rng.standard_normal(N)
    left = right + rng.uniform(0.1, 3.0, N)  # left always better
    labels = scripted_labels(make_teacher(preset), left, right, rng)
    flipped = np.mean(labels == "right")
    assert abs(flipped - 0.1) < 4 * math.sqrt(0.1 * 0.9 / N), flipped
    assert set(labels) == {"left", "right"}


@pytest.mark.parametrize("beta", [0.5, 1.0, 3.0])
def test_boltzmann_matches_sigmoid_probabilities(beta):
    rng = np.random.default_rng(2)
    cfg = TeacherConfig(beta=beta)
    for diff in (-2.0, -0.5, 0.0, 0.7, 2.0):
        right = rng.standard_normal(N)
        labels = scripted_labels(cfg, right + diff, right, rng)
        expected = sigmoid(beta * diff)
        tolerance = 4 * math.sqrt(expected * (1 - expected) / N) + 1e-9
        assert abs(np.mean(labels == "left") - expected) < tolerance, (beta, diff)


def test_preference_probability_is_a_stable_sigmoid():
    diff = np.array([-1e6, -3.0, 0.0, 2.0, 1e6])
    np.testing.assert_allclose(preference_probability(diff, 1.0), sigmoid(diff), atol=1e-12)
    np.testing.assert_array_equal(preference_probability(diff, math.inf), [0, 0, 0.5, 1, 1])


def test_equal_and_skip_thresholds_hit_exactly_the_expected_pairs():
    rng = np.random.default_rng(3)
    left = rng.integers(-1, 4, N) * 0.5
    right = rng.integers(-1, 4, N) * 0.5
    cfg = TeacherConfig(equal_threshold=0.5, skip_threshold=0.0)
    labels = scripted_labels(cfg, left, right, rng)
    skip = np.maximum(left, right) <= 0.0
    equal = (np.abs(left - right) <= 0.5) & ~skip
    np.testing.assert_array_equal(labels == "skip", skip)
    np.testing.assert_array_equal(labels == "equal", equal)
    rest = ~skip & ~equal
    np.testing.assert_array_equal(labels[rest] == "left", left[rest] > right[rest])


def test_equal_and_skip_presets_on_log_counts():
    logs_left = np.array([0.0, 0.0, 1.0, 2.0, 1.0])
    logs_right = np.array([0.0, 1.0, 1.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    equal = scripted_labels(make_teacher("equal"), logs_left, logs_right, rng)
    assert list(equal) == ["equal", "right", "equal", "left", "left"]
    skip = scripted_labels(make_teacher("skip"), logs_left, logs_right, rng)
    assert [skip[i] for i in (0, 1, 3, 4)] == ["skip", "right", "left", "left"]
    assert skip[2] in ("left", "right")  # a tie with logs is answered (coin), not skipped


def test_myopic_weights_later_steps_more():
    length = 5
    np.testing.assert_allclose(
        discounted_returns(np.eye(length), 0.9), 0.9 ** np.arange(length - 1, -1, -1)
    )
    late = np.zeros((N, length))
    late[:, -1] = 1.0  # the log comes at the end
    early = np.zeros((N, length))
    early[:, 0] = 1.0  # the log comes first: same return
    rng = np.random.default_rng(4)
    assert set(scripted_labels(make_teacher("myopic"), late, early, rng)) == {"left"}
    assert set(scripted_labels(make_teacher("myopic"), early, late, rng)) == {"right"}
    undiscounted = scripted_labels(make_teacher("oracle"), late, early, rng)
    assert set(undiscounted) == {"equal"}  # a tie without myopia


def test_myopic_needs_per_step_rewards():
    with pytest.raises(ValueError, match="per-step rewards"):
        scripted_labels(make_teacher("myopic"), np.ones(3), np.zeros(3), np.random.default_rng())
    with pytest.raises(ValueError, match="step_rewards"):
        SimulatedTeacher(make_teacher("myopic"), np.random.default_rng())


# ----------------------------------------------------------------------------- config


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name):
    cfg = make_teacher(name)
    assert cfg.name == name and cfg.labeler_id == f"teacher-{name}"
    assert TeacherConfig.model_validate_json(cfg.model_dump_json()) == cfg


def test_preset_values_follow_b_pref():
    assert make_teacher("oracle").beta == math.inf
    assert make_teacher("stoch").beta == 1.0
    assert make_teacher("noisy").mistake == 0.1
    assert make_teacher("myopic").gamma == 0.9
    assert make_teacher("noisy", budget=7).budget == 7


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="unknown teacher preset 'wise'"):
        make_teacher("wise")
    with pytest.raises(ValueError, match="mistake"):
        TeacherConfig(mistake=1.5)
    with pytest.raises(ValueError, match="frozen"):
        make_teacher("oracle").budget = 3  # type: ignore[misc]


# ----------------------------------------------------------------------------- selection


def test_choose_uniform_is_a_random_permutation():
    ids = np.arange(10, 30)
    orders = [choose(ids, None, np.random.default_rng(seed)) for seed in range(5)]
    for order in orders:
        assert sorted(order) == list(ids)
    assert len({tuple(o) for o in orders}) == 5
    assert len(choose(ids, None, np.random.default_rng(0), k=3)) == 3


def test_choose_disagreement_takes_highest_scores_with_random_ties():
    ids = np.array([1, 2, 3, 4, 5])
    scores = np.array([0.1, 0.9, 0.5, 0.9, np.nan])
    firsts = set()
    for seed in range(20):
        order = choose(ids, scores, np.random.default_rng(seed), selection="disagreement")
        assert set(order[:2]) == {2, 4} and list(order[2:]) == [3, 1, 5]
        firsts.add(int(order[0]))
    assert firsts == {2, 4}
    with pytest.raises(ValueError, match="one score per candidate"):
        choose(ids, None, np.random.default_rng(), selection="disagreement")


# ----------------------------------------------------------------------------- store


def segment(rng: np.random.Generator, task_return: float | None, source: str = "agent"):
    return SegmentIn(
        source=source,
        episode=f"ep{rng.integers(1_000_000)}",
        start=0,
        embeddings=rng.standard_normal((4, 3)),
        actions=rng.integers(0, 6, 4),
        task_return=task_return,
    )


def add_queries(store: PreferenceStore, returns: list[tuple[float, float]]) -> list[int]:
    rng = np.random.default_rng(len(returns))
    seg_ids = store.add_segments([segment(rng, r) for pair in returns for r in pair])
    return store.add_pairs(list(zip(seg_ids[0::2], seg_ids[1::2], strict=True)), "query")


@pytest.fixture
def store(new_store):
    """A new store, on SQLite and on PostgreSQL (conftest)."""
    with PreferenceStore.open(new_store()) as st:
        yield st


def teacher_labels(store: PreferenceStore, pair_id: int) -> list[str]:
    return [r.choice for r in store.history(pair_id) if r.source == "teacher"]


def test_teacher_goes_through_the_queue_like_a_person(store):
    pairs = add_queries(store, [(3.0, 1.0), (2.0, 0.0), (0.0, 1.0), (1.0, 2.0), (0.0, 0.0)])
    lease = store.next_query("bob")  # a person looking at the first pair right now
    assert lease is not None and lease.pair_id == pairs[0]
    human = dict(source="human", labeler_id="alice", require_lease=False)
    store.submit_label(pairs[1], "right", shown_at=time.time(), **human)
    store.submit_label(pairs[2], "skip", shown_at=time.time(), **human)
    store.submit_label(pairs[4], "left", shown_at=time.time(), **human)
    assert store.undo_last("alice") is not None  # undone: pairs[4] is open again
    store.release("alice")
    cfg = make_teacher("oracle", labels_per_1000_steps=1000)
    teacher = SimulatedTeacher(cfg, np.random.default_rng())
    label_ids = teacher.maybe_label(store, env_step=100)
    assert teacher_labels(store, pairs[0]) == []  # leased to bob: the queue does not give it
    assert teacher_labels(store, pairs[1]) == []  # alice answered it
    # alice skipped pairs[2]: as for any other person, the queue gives it to the teacher.
    assert teacher_labels(store, pairs[2]) == ["right"]
    assert teacher_labels(store, pairs[3]) == ["right"]
    assert teacher_labels(store, pairs[4]) == ["equal"]  # a tie
    assert len(label_ids) == 3
    assert store.pair(pairs[1]).effective.source == "human"
    assert answerable_pairs(store, teacher.labeler_id) == []  # pairs[0] is still bob's
    assert store.answerable("carol") == [], "the teacher's answers close the pairs to people"
    store.release("bob")
    assert [p.id for p in answerable_pairs(store, teacher.labeler_id)] == [pairs[0]]
    assert store.next_query("bob").pair_id == pairs[0], "queue and teacher see one rule"


def test_teacher_answers_only_pending_pairs(store):
    rng = np.random.default_rng(0)
    demo, agent = segment(rng, 1.0, "demo"), segment(rng, 0.0)
    (auto,) = store.add_auto_pairs([demo], [agent])
    teacher = SimulatedTeacher(make_teacher("oracle", labels_per_1000_steps=1000), rng)
    assert teacher.maybe_label(store, env_step=1000) == []
    assert teacher_labels(store, auto) == []


def test_rate_and_budget_are_respected(store):
    pairs = add_queries(store, [(float(i % 3), 1.0) for i in range(12)])
    cfg = make_teacher("oracle", labels_per_1000_steps=10, budget=5)
    teacher = SimulatedTeacher(cfg, np.random.default_rng(0))
    assert teacher.maybe_label(store, env_step=99) == []
    assert len(teacher.maybe_label(store, env_step=250)) == 2
    assert teacher.maybe_label(store, env_step=250) == []
    assert len(teacher.maybe_label(store, env_step=1000)) == 3  # 10 allowed, budget 5
    assert teacher.maybe_label(store, env_step=100_000) == []
    assert sum(len(teacher_labels(store, p)) for p in pairs) == 5
    resumed = SimulatedTeacher(cfg, np.random.default_rng(1))
    assert resumed.answered(store) == 5 and resumed.maybe_label(store, 100_000) == []


def test_teacher_labels_match_task_returns(store):
    returns = [(2.0, 0.0), (0.0, 1.0), (1.0, 1.0), (0.0, 0.0)]
    pairs = add_queries(store, returns)
    cfg = make_teacher("skip", labels_per_1000_steps=1000)
    SimulatedTeacher(cfg, np.random.default_rng(0)).maybe_label(store, env_step=1000)
    got = [teacher_labels(store, p) for p in pairs]
    assert got[0] == ["left"] and got[1] == ["right"] and got[3] == ["skip"]
    assert got[2] in (["left"], ["right"])
    assert store.stats().labels_by_source == {"teacher": 4}


def test_disagreement_selection_answers_highest_scores_first(store):
    pairs = add_queries(store, [(1.0, 0.0)] * 6)
    cfg = make_teacher("oracle", labels_per_1000_steps=2, selection="disagreement")
    teacher = SimulatedTeacher(cfg, np.random.default_rng(0))
    scores = {pairs[4]: 3.0, pairs[1]: 2.0, pairs[0]: 0.1}
    teacher.maybe_label(store, env_step=1000, scores=scores)
    assert [p for p in pairs if teacher_labels(store, p)] == [pairs[1], pairs[4]]
    store.set_priorities([pairs[5], pairs[2]], [9.0, 5.0])  # no scores: store priority
    teacher.maybe_label(store, env_step=2000)
    assert {p for p in pairs if teacher_labels(store, p)} == {pairs[i] for i in (1, 2, 4, 5)}


def test_uniform_selection_does_not_follow_queue_order(tmp_path):
    firsts = set()
    for seed in range(6):
        with PreferenceStore.open(tmp_path / f"run{seed}.db") as store:
            pairs = add_queries(store, [(1.0, 0.0)] * 8)
            cfg = make_teacher("oracle", labels_per_1000_steps=1)
            SimulatedTeacher(cfg, np.random.default_rng(seed)).maybe_label(store, 1000)
            firsts.update(pairs.index(p) for p in pairs if teacher_labels(store, p))
    assert len(firsts) >= 3


def test_myopic_teacher_reads_step_rewards(store):
    pairs = add_queries(store, [(1.0, 1.0)])
    left_id = store.pair(pairs[0]).left_id

    def step_rewards(seg) -> np.ndarray:
        rewards = np.zeros(seg.length)
        rewards[-1 if seg.id == left_id else 0] = 1.0  # left's log comes last
        return rewards

    cfg = make_teacher("myopic", labels_per_1000_steps=1000)
    teacher = SimulatedTeacher(cfg, np.random.default_rng(0), step_rewards=step_rewards)
    teacher.maybe_label(store, 1000)
    assert teacher_labels(store, pairs[0]) == ["left"]


def test_missing_task_return_is_an_error(store):
    rng = np.random.default_rng(0)
    a, b = store.add_segments([segment(rng, None), segment(rng, 1.0)])
    store.add_pairs([(a, b)], "query")
    teacher = SimulatedTeacher(make_teacher("oracle"), rng)
    with pytest.raises(ValueError, match="has no task_return"):
        teacher.maybe_label(store, env_step=1000)


def test_a_reviewing_teacher_also_answers_demo_vs_agent_pairs(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)

    def seg(source: str, task_return: float) -> SegmentIn:
        emb = rng.standard_normal((4, 2)).astype(np.float32)
        return SegmentIn(source, f"{source}-0", 0, emb, np.zeros(4, int), task_return)

    with PreferenceStore.open(tmp_path / "run.db") as store:
        # the demo chopped twice, the first agent three times: the auto label is wrong there
        auto = store.add_auto_pairs([seg("demo", 2.0), seg("demo", 2.0)],
                                    [seg("agent", 3.0), seg("agent", 0.0)])  # fmt: skip
        ids = store.add_segments([seg("agent", 1.0), seg("agent", 0.0)])
        (query,) = store.add_pairs([(ids[0], ids[1])], "query")
        plain = SimulatedTeacher(make_teacher("oracle", labels_per_1000_steps=1000),
                                 np.random.default_rng(0))  # fmt: skip
        assert len(plain.maybe_label(store, 10)) == 1  # agent-vs-agent only
        assert {p for p, h in store.histories().items() if h[-1].source == "teacher"} == {query}
        reviewer = SimulatedTeacher(
            make_teacher("oracle", labels_per_1000_steps=1000, reviews=True).model_copy(
                update={"name": "reviewer"}
            ),
            np.random.default_rng(0),
        )
        # both auto pairs (the query has its answer already)
        assert len(reviewer.maybe_label(store, 10)) == 2
        mine = {p.id: p for p in store.pairs(auto)}
        for pair_id, agent_better in zip(auto, (True, False), strict=True):
            label = [h for h in store.histories()[pair_id] if h.labeler == "teacher-reviewer"][0]
            demo_side = mine[pair_id].demo_side
            assert (label.choice != demo_side) == agent_better


def test_rounds_ask_the_questions_a_teacher_budget_needs_or_train_says_why_not() -> None:
    from dip_core.cli.train import supply_shortfall
    from dip_core.reward.schedule import label_supply, queries_for_round, round_steps
    from dip_core.run.config import DipConfig, TrainConfig

    cfg = TrainConfig(total_steps=20_000, teacher=make_teacher("oracle", budget=200))
    assert round_steps(cfg) == [1000 + 2500 * k for k in range(8)]  # 1,000 ... 18,500
    # 10 answers per 1,000 steps: 35 by the second round, capped at half the 64-clip pool
    assert queries_for_round(cfg, 0, supplied=0) == 32
    assert queries_for_round(cfg, 1, supplied=32) == 60 - 32
    assert queries_for_round(cfg, 7, supplied=185) == 200 - 185  # the budget, by the run's end
    assert label_supply(cfg) == (200, 200) and supply_shortfall(cfg) is None
    # no teacher (people): the configured number each round
    assert queries_for_round(TrainConfig(), 3, supplied=0) == DipConfig().queries_per_round
    assert supply_shortfall(TrainConfig()) is None, "no teacher, nothing to warn about"
    rate_bound = cfg.model_copy(
        update={"teacher": make_teacher("oracle", budget=200, labels_per_1000_steps=1.0)}
    )
    assert label_supply(rate_bound) == (32, 20) and supply_shortfall(rate_bound) is None
    # 400 answers need 50 queries a round: more than half of the default pool
    big = cfg.model_copy(
        update={"teacher": make_teacher("oracle", budget=400, labels_per_1000_steps=30.0)}
    )
    short = supply_shortfall(big)
    assert label_supply(big) == (256, 400)
    assert short is not None and "can ask only 256" in short and "dip.clip_pool=100" in short
    wider = big.model_copy(update={"dip": DipConfig(clip_pool=100)})
    assert label_supply(wider) == (400, 400) and supply_shortfall(wider) is None
    late = cfg.model_copy(update={"total_steps": 900})
    assert "no reward round" in (supply_shortfall(late) or "")
