"""``dip-rl report``: per-person figures, position bias from the view log, rounds from metrics."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dip_core.store import PreferenceStore, SegmentIn
from labeler.report import run_report
from labeler.viewlog import ViewLog, ViewRecord, views_path


def _seg(rng, source: str) -> SegmentIn:
    return SegmentIn(source, "ep", 0, rng.standard_normal((4, 3)), rng.integers(0, 6, 4))


def _answer(store, log, pair, who: str, demo_shown: str, pressed: str) -> None:
    """``who`` pressed ``pressed`` with the demo shown on ``demo_shown``."""
    flipped = demo_shown != pair.demo_side
    mirror = {"left": "right", "right": "left"}
    choice = mirror[pressed] if flipped else pressed
    label_id = store.submit_label(
        pair.id, choice, source="human", labeler_id=who, shown_at=10.0, answered_at=12.0,
        require_lease=False,
    )  # fmt: skip
    log.append(ViewRecord(label_id, pair.id, who, "auto", flipped, demo_shown, pressed, choice,
                          False, 10.0, 12.0))  # fmt: skip


@pytest.fixture
def store_path(new_store, tmp_path, monkeypatch):
    """A store on SQLite or PostgreSQL (whose view log sits in the folder the labeler and the
    report run in: here ``tmp_path``)."""
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(0)
    path = new_store("store")
    with PreferenceStore.open(path) as store:
        ids = store.add_auto_pairs([_seg(rng, "demo") for _ in range(8)],
                                   [_seg(rng, "agent") for _ in range(8)])  # fmt: skip
        pairs = store.pairs(ids)
        log = ViewLog(views_path(path))
        for i, pair in enumerate(pairs[:4]):  # alice presses left whatever is shown: side bias
            _answer(store, log, pair, "alice", "left" if i % 2 else "right", "left")
        for i, pair in enumerate(pairs[4:]):  # bob always picks the demo
            demo = "left" if i % 2 else "right"
            _answer(store, log, pair, "bob", demo, demo)
        _answer(store, log, pairs[0], "bob", "left", "left")  # one pair answered by both
        store.submit_label(pairs[7].id, "skip", source="human", labeler_id="carol",
                           shown_at=1.0, answered_at=2.0, require_lease=False)  # fmt: skip
        store.undo_last("carol")
    return path


def test_report_shows_position_bias_agreement_and_rounds(store_path, tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    rows = [{"step": 2500, "reward/round": 1}, {"step": 5000, "reward/round": 2,
            "reward/acc_human": 0.75, "reward/human_pairs": 8}]  # fmt: skip
    metrics.write_text("".join(json.dumps(r) + "\n" for r in rows))
    png = tmp_path / "report.png"
    text = run_report(store_path, metrics, png)
    by_person = {line.split()[0]: line.split() for line in text.splitlines()[3:6]}
    # person answers skips undos s/answer auto-reviewed agree left left|demoL left|demoR
    assert by_person["alice"][1:] == ["4", "0", "0", "2.0", "4", "50%", "100%", "100%", "100%"]
    assert by_person["bob"][1:] == ["5", "0", "0", "2.0", "5", "100%", "60%", "100%", "0%"]
    assert by_person["carol"][1:4] == ["0", "0", "1"]
    assert "pairs answered by 2+ people: 1, all agreeing: 0%" in text
    assert "    2    5000           75%       8" in text
    assert png.is_file() and png.stat().st_size > 1000


def test_cli_report_and_bad_paths(store_path, tmp_path):
    cmd = [sys.executable, "-m", "dip_core.cli", "report", str(store_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert "***" not in done.stdout and done.stdout.startswith(f"{store_path}: 3 people")
    assert "3 people" in done.stdout and "alice" in done.stdout
    missing = subprocess.run(
        [sys.executable, "-m", "dip_core.cli", "report", str(tmp_path / "none.sqlite")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert missing.returncode == 2 and "no preference store here" in missing.stderr
    assert not (tmp_path / "none.sqlite").exists()
