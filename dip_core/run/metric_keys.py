"""The keys of ``metrics.jsonl`` that other programs read: the one declaration of that contract.

The trainer writes one JSON object per line (``MetricsLog``); the labeler's status panel and the
benchmarks read the keys below. Writers name them through these constants, readers build their
tables from them, and ``tests/test_trainer.py`` checks that a DIP-RL run writes them.
"""

from __future__ import annotations

STEP = "step"
"""Env step of the line (int); every line has it."""
RUN_PHASE = "run/phase"
"""``last_round_done`` (no further reward round will use new answers), ``evaluating`` (the final
evaluation), ``finished``."""
PHASES = ("last_round_done", "evaluating", "finished")


def episode_key(metric: str) -> str:
    """The task metric of a finished training episode: ``episode/logs`` on TreeChop,
    ``episode/return`` where the metric is the env's return (the task record names it)."""
    return f"episode/{metric}"


ACC_HUMAN = "reward/acc_human"
"""Reward-model accuracy on the pairs people (or a teacher) labelled, in [0, 1]."""
HUMAN_PAIRS = "reward/human_pairs"
"""How many pairs ``reward/acc_human`` rests on."""
ANSWERS_TRAINED = "reward/answers_trained"
"""How many answers of people (or a teacher) the last refit trained on (all of them: they are
never held out)."""
RETRAINED_AT = "reward/retrained_at"
"""Unix seconds when the reward model last finished retraining."""
HOLDOUT_ACC = "reward/holdout_acc"
"""Accuracy on the fit's own early-stopping hold-out."""
DIAGNOSTICS = (
    "acc_auto_holdout", "acc_human_holdout", "spearman", "auc_has_log", "agent_preferred",
    "n_auto_holdout", "n_human_holdout", "n_segments",
)  # fmt: skip
"""Fields of ``dip_core.reward.diagnostics.RewardDiagnostics``, each written as ``reward/<field>``:
the last round's checks on held-out data, and how many pairs or segments each rests on."""


def diagnostic_key(field: str) -> str:
    return f"reward/{field}"


STATUS_KEYS: dict[str, tuple[str, type]] = {
    ACC_HUMAN: ("acc_human", float),
    RETRAINED_AT: ("retrained_at", float),
    HOLDOUT_ACC: ("holdout_acc", float),
    HUMAN_PAIRS: ("human_pairs", int),
    ANSWERS_TRAINED: ("answers_trained", int),
    **{diagnostic_key(f): (f, int if f.startswith("n_") else float) for f in DIAGNOSTICS},
}
"""What the labeler's status panel reads: metrics key -> (``TrainingStatus`` field, type)."""
