"""The shortcut probes: each finds the cue it is built for, and only that one."""

from __future__ import annotations

import numpy as np

from dip_core.reward.pairs import PreferenceData
from dip_core.reward.shortcuts import shortcut_metrics

N, L, D, A = 600, 10, 20, 6


def _pairs(rng: np.random.Generator, *, style: bool, layout: bool) -> PreferenceData:
    demo_emb = rng.normal(size=(N, L, D)).astype(np.float32)
    agent_emb = rng.normal(size=(N, L, D)).astype(np.float32)
    demo_act, agent_act = rng.integers(0, A, (N, L)), rng.integers(0, A, (N, L))
    if style:  # the demonstrator takes action 5 every other step
        demo_act[:, ::2] = 5
    if layout:  # demo worlds look different at the segment's first step only
        demo_emb[:, 0, 3] += 3.0
    left_is_demo = rng.random(N) < 0.5
    pick = left_is_demo[:, None, None]
    return PreferenceData(
        left_emb=np.where(pick, demo_emb, agent_emb),
        left_act=np.where(left_is_demo[:, None], demo_act, agent_act),
        right_emb=np.where(pick, agent_emb, demo_emb),
        right_act=np.where(left_is_demo[:, None], agent_act, demo_act),
        target=left_is_demo.astype(np.float32),
        weight=np.ones(N, np.float32),
        pair_ids=np.arange(N),
        label_source=np.array(["auto"] * N),
    )


def _probe(data: PreferenceData) -> dict[str, float]:
    held = np.arange(N) % 5 == 0
    return shortcut_metrics(
        data, held, n_actions=A, state_dims=np.arange(D), rng=np.random.default_rng(1)
    )


def test_an_action_style_is_found_by_the_actions_probe_alone() -> None:
    m = _probe(_pairs(np.random.default_rng(0), style=True, layout=False))
    assert m["reward/shortcut_actions_acc"] > 0.9
    assert m["reward/shortcut_first_step_acc"] < 0.65


def test_a_layout_cue_is_found_by_the_first_step_probe_alone() -> None:
    m = _probe(_pairs(np.random.default_rng(0), style=False, layout=True))
    assert m["reward/shortcut_first_step_acc"] > 0.9
    assert m["reward/shortcut_actions_acc"] < 0.65


def test_no_cue_reads_as_chance_and_human_pairs_are_not_probed() -> None:
    data = _pairs(np.random.default_rng(0), style=False, layout=False)
    m = _probe(data)
    assert 0.35 < m["reward/shortcut_actions_acc"] < 0.65
    assert 0.35 < m["reward/shortcut_first_step_acc"] < 0.65
    people = PreferenceData(**{**data.__dict__, "label_source": np.array(["human"] * N)})
    assert _probe(people) == {}, "only demo-vs-agent auto pairs have a demo side to probe"
