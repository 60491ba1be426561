"""The labeler's status panel text, from the store's figures (``PreferenceStore.stats`` and
``person_counts``) and the training run's metrics; every rate is shown with its count.

:func:`status_markdown` is what a labeller needs (their answers, everyone's, whether and when
the run uses them); :func:`researcher_markdown` the reward model's figures, shown folded."""

from __future__ import annotations

import time

from dip_core.store import PersonCounts, StoreStats
from labeler.metrics import TrainingStatus


def _ago(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s ago"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min ago"
    return f"{seconds / 3600:.1f} h ago"


_PHASE_NOTES = {
    "last_round_done": "**The run has had its last reward round.** Answers are still stored "
    "(for the next run or an export), but this run will not train on them.",
    "evaluating": "**The run is in its final evaluation.** Answers are still stored (for the "
    "next run or an export), but this run will not train on them.",
    "finished": "**The run has finished.** Answers are still stored for the next run or an "
    "export (`dip-rl export`).",
}


def _rate(value: float | None, n: int | None, what: str) -> str:
    """``78% of 18 pairs``; ``no pairs yet`` where there is nothing to rate."""
    if value is None or not n:
        return f"no {what} yet"
    return f"{value:.0%} of {n} {what}"


def status_markdown(
    labeler_id: str | None,
    person: PersonCounts,
    stats: StoreStats,
    training: TrainingStatus | None,
    now: float | None = None,
) -> str:
    """The status panel's text (markdown): every rate with the count it rests on.
    ``labeler_id`` is ``None`` until the person says who they are."""
    now = time.time() if now is None else now
    pace = "" if person.seconds_per_label is None else f", {person.seconds_per_label:.1f} s each"
    skips = f" ({person.skips} skipped)" if person.skips else ""
    lines = []
    if training is not None and training.phase in _PHASE_NOTES:
        lines.append(_PHASE_NOTES[training.phase])
    mine = (
        "**Your answers:** none yet (say who is labelling to start)"
        if labeler_id is None
        else f"**Your answers ({labeler_id}):** {person.labels}{skips}{pace}"
    )
    lines += [
        mine,
        f"**All people's answers:** {person.team_labels} by {person.people} "
        f"{'person' if person.people == 1 else 'people'}",
        _waiting_line(stats),
    ]
    if training is None:
        lines.append("*No training run attached: answers are stored for a later run.*")
        return "  \n".join(lines)
    if training.retrained_at is None:
        lines.append("**Your answers last used:** not yet (at the run's next reward round)")
    else:
        stamp = time.strftime("%H:%M:%S", time.localtime(training.retrained_at))
        used = training.answers_trained
        lines.append(
            "**Your answers last used:** the reward model retrained at "
            f"{stamp} ({_ago(max(0.0, now - training.retrained_at))})"
            + ("" if used is None else f", on {used} answers from people")
        )
    return "  \n".join(lines)


def _waiting_line(stats: StoreStats) -> str:
    """How many pairs wait for a person, by what they ask: the queue serves agent-vs-agent
    queries first, then demo-vs-agent pairs to review (auto-labelled, still open to people)."""
    waiting = stats.waiting_for_people
    queries = waiting.get("query", 0) + waiting.get("added", 0)
    reviews = waiting.get("auto", 0)
    return (
        f"**Pairs waiting for a person:** {queries + reviews} ({queries} agent vs agent to "
        f"answer, {reviews} demo vs agent to review)"
    )


def researcher_markdown(stats: StoreStats, training: TrainingStatus | None) -> str:
    """The reward model's figures for the researcher (markdown), each rate with its count."""
    lines = [
        f"**People agree with the auto label:** "
        f"{_rate(stats.agreement, stats.agreement_pairs, 'reviewed demo-vs-agent pairs')}",
    ]
    if training is None:
        return "  \n".join(lines)
    lines.append(
        "**The reward model agrees with people:** "
        f"{_rate(training.acc_human, training.human_pairs, 'answered pairs it trained on')}; "
        f"{_rate(training.acc_human_holdout, training.n_human_holdout, 'held-out answers')}"
    )
    lines.append(_diagnostics_line(training))
    if training.step is not None:
        lines.append(f"**Training step:** {training.step}")
    return "  \n".join(lines)


def _diagnostics_line(training: TrainingStatus) -> str:
    """The last reward round's held-out checks, each with its count."""
    segments = training.n_segments
    if training.spearman is None or not segments:
        ranking = "no held-out agent segments yet"
    else:
        ranking = (
            f"rank agreement with logs collected {training.spearman:.2f} over {segments} "
            "held-out agent segments"
        )
    return (
        "**Reward checks on held-out data:** agrees with the auto label on "
        f"{_rate(training.acc_auto_holdout, training.n_auto_holdout, 'pairs')}; {ranking}"
    )
