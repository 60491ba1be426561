"""Numbers for the labeler's status panel, and a small read-only adapter to the store file.

:class:`LabelerCounts` reads per-labeler counts straight from the store's SQLite file, through its
own read-only connection, because :class:`dip_core.store.PreferenceStore` offers totals
(``stats()``) but no per-labeler figures. It reads only the ``labels`` table and the
``live_labels`` view of schema version 1 (see :mod:`dip_core.store_schema`).
"""

from __future__ import annotations

import dataclasses
import sqlite3
import threading
import time
from pathlib import Path

from dip_core.store import StoreStats
from labeler.metrics import TrainingStatus

_PER_LABELER_SQL = """
SELECT count(*), sum(choice = 'skip'), avg(answered_at - shown_at)
FROM live_labels
WHERE labeler = ? AND source = 'human' AND shown_at IS NOT NULL
"""
_TEAM_SQL = """
SELECT count(*), count(DISTINCT labeler) FROM live_labels WHERE source = 'human'
"""


@dataclasses.dataclass(frozen=True)
class PersonCounts:
    """One labeler's live (not undone) human labels."""

    labels: int
    """Live human labels by this labeler (skips included; undone ones not)."""
    seconds_per_label: float | None
    """Mean of ``answered_at - shown_at`` over them."""
    skips: int = 0
    """How many of ``labels`` are skips."""
    team_labels: int = 0
    """Live human labels by everyone (undone ones not counted)."""
    people: int = 0
    """Labelers with at least one live label."""


class LabelerCounts:
    """Per-labeler counts from the store file (a read-only connection of its own)."""

    def __init__(self, store_path: str | Path) -> None:
        uri = f"file:{Path(store_path).resolve()}?mode=ro"
        self._conn = sqlite3.connect(uri, uri=True, check_same_thread=False, timeout=2.0)
        self._lock = threading.Lock()

    def person(self, labeler_id: str) -> PersonCounts:
        """Counts for ``labeler_id``."""
        with self._lock:
            n, skips, mean = self._conn.execute(_PER_LABELER_SQL, (labeler_id,)).fetchone()
            team, people = self._conn.execute(_TEAM_SQL).fetchone()
        return PersonCounts(
            labels=int(n),
            seconds_per_label=None if mean is None else float(mean),
            skips=int(skips or 0),
            team_labels=int(team),
            people=int(people),
        )

    def close(self) -> None:
        """Close the connection."""
        with self._lock:
            self._conn.close()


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
    labeler_id: str,
    person: PersonCounts,
    stats: StoreStats,
    training: TrainingStatus | None,
    now: float | None = None,
) -> str:
    """The status panel's text (markdown): every rate with the count it rests on."""
    now = time.time() if now is None else now
    pace = "" if person.seconds_per_label is None else f", {person.seconds_per_label:.1f} s each"
    skips = f" ({person.skips} skipped)" if person.skips else ""
    lines = []
    if training is not None and training.phase in _PHASE_NOTES:
        lines.append(_PHASE_NOTES[training.phase])
    lines += [
        f"**Your answers ({labeler_id}):** {person.labels}{skips}{pace}",
        f"**All people's answers:** {person.team_labels} by {person.people} "
        f"{'person' if person.people == 1 else 'people'} &nbsp; **pairs without a label:** "
        f"{stats.unlabelled_pairs}",
        f"**People agree with the auto label:** "
        f"{_rate(stats.agreement, stats.agreement_pairs, 'reviewed demo-vs-agent pairs')}",
    ]
    if training is None:
        lines.append("*No training run attached (no metrics file).*")
        return "  \n".join(lines)
    lines.append(
        "**The reward model agrees with people:** "
        f"{_rate(training.acc_human, training.human_pairs, 'answered pairs it trained on')}; "
        f"{_rate(training.acc_human_holdout, training.n_human_holdout, 'held-out answers')}"
    )
    if training.retrained_at is None:
        lines.append("**Reward model retrained:** not yet")
    else:
        stamp = time.strftime("%H:%M:%S", time.localtime(training.retrained_at))
        lines.append(
            f"**Reward model retrained:** {stamp} ({_ago(max(0.0, now - training.retrained_at))})"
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
