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
SELECT count(*), avg(answered_at - shown_at)
FROM live_labels
WHERE labeler = ? AND source = 'human' AND shown_at IS NOT NULL
"""


@dataclasses.dataclass(frozen=True)
class PersonCounts:
    """One labeler's live (not undone) human labels."""

    labels: int
    """Live human labels by this labeler (skips included)."""
    seconds_per_label: float | None
    """Mean of ``answered_at - shown_at`` over them."""


class LabelerCounts:
    """Per-labeler counts from the store file (a read-only connection of its own)."""

    def __init__(self, store_path: str | Path) -> None:
        uri = f"file:{Path(store_path).resolve()}?mode=ro"
        self._conn = sqlite3.connect(uri, uri=True, check_same_thread=False, timeout=2.0)
        self._lock = threading.Lock()

    def person(self, labeler_id: str) -> PersonCounts:
        """Counts for ``labeler_id``."""
        with self._lock:
            n, mean = self._conn.execute(_PER_LABELER_SQL, (labeler_id,)).fetchone()
        return PersonCounts(labels=int(n), seconds_per_label=None if mean is None else float(mean))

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


def status_markdown(
    labeler_id: str,
    person: PersonCounts,
    stats: StoreStats,
    training: TrainingStatus | None,
    now: float | None = None,
) -> str:
    """The status panel's text (markdown)."""
    now = time.time() if now is None else now
    pace = "-" if person.seconds_per_label is None else f"{person.seconds_per_label:.1f} s"
    agreement = (
        "-" if stats.agreement is None else f"{stats.agreement:.0%} of {stats.agreement_pairs}"
    )
    lines = [
        f"**Labels by {labeler_id}:** {person.labels} &nbsp; ({pace} per label)",
        f"**Human labels in total:** {stats.labels_by_source.get('human', 0)}"
        f" &nbsp; **unlabelled pairs:** {stats.unlabelled_pairs}",
        f"**People agree with auto labels:** {agreement}",
    ]
    if training is None:
        lines.append("*No training run attached (no metrics file).*")
        return "  \n".join(lines)
    acc = "-" if training.acc_human is None else f"{training.acc_human:.0%}"
    lines.append(f"**Reward model accuracy on human labels:** {acc}")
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
    """The last reward round's held-out diagnostics, "-" where the trainer logged none."""

    def pct(v: float | None) -> str:
        return "-" if v is None else f"{v:.0%}"

    def num(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    return (
        f"**Reward diagnostics (held out):** accuracy {pct(training.holdout_acc)},"
        f" on people {pct(training.acc_human_holdout)}, Spearman vs logs"
        f" {num(training.spearman)}, AUC {num(training.auc_has_log)},"
        f" prefers agent in {pct(training.agent_preferred)} of auto pairs"
    )
