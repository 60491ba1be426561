"""The preference store: one SQLite file per run (or a PostgreSQL database for labellers on many
hosts), the seam between the trainer and the labelers.

``core`` (:class:`PreferenceStore`: segments, pairs, clips, transactions), ``queue`` (who may be
given a pair, leases, labels, undo), ``meta`` (resume marks, restore, the task record,
summaries), ``invites`` (remote labellers' links), ``reads`` (the effective-label SQL and array
reads), ``records`` (the records it hands out), ``rows`` and ``export`` (export/import folders),
``schema`` (SQLite tables and migrations), ``pg`` (the PostgreSQL dialect, connection, schema and
migrations), ``pgcluster`` (a throwaway local PostgreSQL server for tests and benchmarks). See
:mod:`dip_core.store.core` for the rules.
"""

from __future__ import annotations

from dip_core.reward.pairs import PreferenceData
from dip_core.store.core import DEFAULT_CLIP_CAP_BYTES, PreferenceStore
from dip_core.store.invites import InviteRecord
from dip_core.store.records import (
    LabelRecord,
    PairRecord,
    PersonCounts,
    Query,
    Segment,
    SegmentIn,
    StoreError,
    StoreStats,
)

__all__ = [
    "DEFAULT_CLIP_CAP_BYTES",
    "InviteRecord",
    "LabelRecord",
    "PairRecord",
    "PersonCounts",
    "PreferenceData",
    "PreferenceStore",
    "Query",
    "Segment",
    "SegmentIn",
    "StoreError",
    "StoreStats",
]
