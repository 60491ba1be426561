"""``benchmarks/human_value.py``: the runs a sweep of budgets and teachers makes, and the
held-out-score-vs-answers figures it reports."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import human_value as hv  # noqa: E402

from dip_core.run.config import TrainConfig  # noqa: E402


def test_a_budget_sweep_with_other_teachers_makes_one_run_per_point() -> None:
    base = TrainConfig(total_steps=20_000)
    configs = hv.method_configs(
        base, [25, 200], 0.75, 2.0, "oracle", ("disagreement",), extra_teachers=("noisy",)
    )
    assert list(configs) == [
        "dip-auto", "dip-disagreement-b25", "dip-disagreement-b200",
        "dip-disagreement-b200-noisy", "sqil",
    ]  # fmt: skip
    assert configs["dip-auto"].teacher is None
    assert configs["dip-disagreement-b25"].teacher.budget == 25
    noisy = configs["dip-disagreement-b200-noisy"].teacher
    assert (noisy.name, noisy.budget, noisy.mistake) == ("noisy", 200, 0.1)
    # the teacher is the only difference between the DIP-RL runs
    plain = {k: v for k, v in configs["dip-auto"].model_dump().items() if k != "teacher"}
    for name in ("dip-disagreement-b25", "dip-disagreement-b200-noisy"):
        assert {k: v for k, v in configs[name].model_dump().items() if k != "teacher"} == plain
    assert [hv.method_budget(m) for m in configs] == [None, 25, 200, 200, None]
    assert [hv.method_teacher(m, "oracle") for m in configs] == [
        None, "oracle", "oracle", "noisy", None
    ]  # fmt: skip


def test_the_sac_row_sees_the_task_reward_in_the_settings_env_and_nothing_else_changes() -> None:
    base = hv.setting_config(hv.SETTINGS["poor-demonstrator"], {"total_steps": 20_000})
    configs = hv.method_configs(base, [200], 0.75, 2.0, "oracle", ("disagreement",), sac=True)
    assert list(configs)[-1] == "sac" and "sac" not in hv.method_configs(base, [200], 0.75, 2.0)
    sac = configs["sac"]
    assert (sac.method, sac.teacher) == ("sac", None)
    assert sac.env == configs["dip-auto"].env and sac.env.max_steps == 40  # the setting's env
    assert {k: v for k, v in sac.model_dump().items() if k != "method"} == {
        k: v for k, v in configs["sqil"].model_dump().items() if k != "method"
    }


def test_scores_by_answers_start_at_auto_only_and_keep_each_teacher_apart() -> None:
    def seeds(*values):
        return [{"sampled_mean": v, "answers_trained_on": 7} for v in values]

    per_seed = {
        "dip-auto": seeds(1.0, 1.2),
        "dip-uniform-b50": seeds(9.0, 9.0),  # another selection: not in this curve
        "dip-disagreement-b200": seeds(2.0, 2.4),
        "dip-disagreement-b50": seeds(1.5, 1.7),
        "dip-disagreement-b200-noisy": seeds(1.9, 2.1),
        "sqil": seeds(0.5, 0.5),
    }
    rows = hv.by_answers(per_seed, "oracle", "disagreement")
    assert [(r["budget"], r["teacher"]) for r in rows] == [
        (0, None), (50, "oracle"), (200, "noisy"), (200, "oracle")
    ]  # fmt: skip
    assert rows[0]["per_seed"] == [1.0, 1.2] and rows[-1]["per_seed"] == [2.0, 2.4]
    assert rows[1]["answers_trained_on"] == [7, 7]


@pytest.mark.parametrize("bad", ["dip-auto", "sqil", "dip-disagreement-bx"])
def test_names_without_a_budget_have_none(bad: str) -> None:
    assert hv.method_budget(bad) is None and hv.method_teacher(bad, "oracle") is None


def test_the_poor_demonstrator_setting_shows_the_reward_the_wood_count() -> None:
    poor = hv.setting_config(hv.SETTINGS["poor-demonstrator"], {})
    assert poor.env.max_steps == 40
    cells = {(r, c) for w in poor.reward.view for r in range(*w.rows) for c in range(*w.cols)}
    assert (7, 5) in cells and (3, 4) in cells, "poor demos: the player's 3x3 and the wood count"
    default = hv.setting_config(hv.SETTINGS["default"], {})
    assert all(w.rows[1] <= 7 for w in default.reward.view), "good demos: no inventory"


def test_the_woodpickaxe_setting_runs_that_task_and_reports_its_stages() -> None:
    base = hv.setting_config(hv.SETTINGS["woodpickaxe"], {"total_steps": 30_000})
    assert base.env.id == "dip_core/WoodPickaxe-v0" and base.total_steps == 30_000
    assert base.env.task().metric == "stages"
    seed = {
        "training_episodes": 10, "training_mean_stages": 1.5, "seconds": 5.0,
        "eval_heldout_sampled": {"mean_stages": 2.0}, "eval_heldout_greedy": {"mean_stages": 1.0},
        "spearman": None, "auc_has_log": None, "labels_by_source": None, "pairs_by_kind": None,
    }  # fmt: skip
    agg = hv.aggregate([seed, seed | {"eval_heldout_sampled": {"mean_stages": 3.0}}], "stages")
    assert agg["eval_sampled_mean_stages"] == 2.5 and agg["mean_stages"] == 1.5
    assert agg["eval_greedy_mean_stages"] == 1.0 and "eval_sampled_mean_logs" not in agg
