"""What each labeler was shown: a JSONL log kept next to the store, for position/source bias.

The labeler randomises, per shown query, whether the pair is displayed as stored or mirrored, so a
person's taste for one screen side cannot line up with the demo side. The store's labels are always
in the store's own left/right terms; this log records, per committed label, how the pair was
displayed. One JSON object per line (see :class:`ViewRecord` for the fields); the file is
``<store file>.views.jsonl``. For a PostgreSQL store it is ``<database>.views.jsonl`` in the folder
the labeler runs in: each labeler host keeps the log of the pairs it showed.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from pathlib import Path
from typing import Literal

from dip_core.store.urls import database_name, is_url

Side = Literal["left", "right"]


def views_path(store_path: str | Path) -> Path:
    """The view log belonging to a store file (or a PostgreSQL store's URL)."""
    if is_url(store_path):
        return Path(f"{database_name(str(store_path))}.views.jsonl")
    store_path = Path(store_path)
    return store_path.with_name(store_path.name + ".views.jsonl")


@dataclasses.dataclass(frozen=True)
class ViewRecord:
    """How one labelled pair was shown."""

    label_id: int
    """The label row in the store."""
    pair_id: int
    """The pair."""
    labeler: str
    """Who answered."""
    kind: str
    """Pair kind (``auto`` / ``query`` / ``added``)."""
    flipped: bool
    """True if the store's right segment was displayed on the left."""
    demo_shown: Side | None
    """Screen side the demo segment was displayed on (``None``: no demo in the pair)."""
    choice_shown: str
    """The button pressed, in screen terms (``left``/``right``/``equal``/``skip``)."""
    choice: str
    """The label written to the store, in store terms."""
    auto_revealed: bool
    """Whether the person clicked "show auto label" before answering."""
    shown_at: float
    """Unix seconds when the pair appeared."""
    answered_at: float
    """Unix seconds of the click."""


class ViewLog:
    """Appends :class:`ViewRecord` lines (thread-safe)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()

    def append(self, record: ViewRecord) -> None:
        """Write one line and flush it."""
        line = json.dumps(dataclasses.asdict(record), sort_keys=True) + "\n"
        with self._lock, self.path.open("a", encoding="utf-8") as f:
            f.write(line)

    def read(self) -> list[ViewRecord]:
        """All records so far (lines that do not parse are skipped)."""
        if not self.path.exists():
            return []
        out = []
        for raw in self.path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(ViewRecord(**json.loads(raw)))
            except (ValueError, TypeError):
                continue
        return out
