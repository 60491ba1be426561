"""The preference store: one SQLite file per run, the seam between the trainer and the labelers.

``core`` (:class:`PreferenceStore`: segments, pairs, clips, transactions), ``queue`` (who may be
given a pair, leases, labels, undo), ``meta`` (resume marks, the task record, summaries), ``invites`` (remote labellers' links),
``reads`` (the effective-label SQL and array reads), ``records`` (the records it hands out),
``rows`` and ``export`` (export/import folders), ``schema`` (tables and migrations). See
:mod:`dip_core.store.core` for the rules.
"""

from __future__ import annotations

from dip_core.pairs import PreferenceData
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
