"""MetricsLog's TensorBoard mirror: scalars go to ``<run>/tensorboard/`` event files."""

from __future__ import annotations

import importlib.util
import logging
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dip_core.run.runs import TENSORBOARD_DIR, MetricsLog

needs_tensorboard = pytest.mark.skipif(
    importlib.util.find_spec("tensorboard") is None, reason="the tensorboard extra"
)
TENSORBOARD_MODULES = (
    "tensorboard.compat.proto.event_pb2",
    "tensorboard.compat.proto.summary_pb2",
    "tensorboard.summary.writer.event_file_writer",
)


def _scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar tag's (step, value) points, as TensorBoard reads them."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / TENSORBOARD_DIR), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _served_scalars(run: Path, tag: str) -> list[tuple[int, float]]:
    """A tag's points as ``tensorboard --load_fast=false`` serves them (scalars as tensors)."""
    from tensorboard.backend.event_processing import plugin_event_accumulator
    from tensorboard.util import tensor_util

    acc = plugin_event_accumulator.EventAccumulator(
        str(run / TENSORBOARD_DIR), tensor_size_guidance={"scalars": 0}
    )
    acc.Reload()
    return [(e.step, float(tensor_util.make_ndarray(e.tensor_proto))) for e in acc.Tensors(tag)]


@needs_tensorboard
def test_scalars_reach_tensorboard(tmp_path: Path) -> None:
    log = MetricsLog(tmp_path / "metrics.jsonl")
    for step in (10, 20, 30):
        log.write(step, {"episode/return": step / 10, "episode/length": np.int64(step * 2)})
    log.write(30, {"reward/holdout_acc": np.float32(0.75), "reward/refit": True})
    log.close()
    assert any((tmp_path / TENSORBOARD_DIR).glob("events.out.tfevents.*"))
    scalars = _scalars(tmp_path)
    assert set(scalars) == {
        "episode/return", "episode/length", "reward/holdout_acc", "reward/refit",
    }  # fmt: skip
    assert scalars["episode/return"] == [(10, 1.0), (20, 2.0), (30, 3.0)]
    assert scalars["episode/length"] == [(10, 20.0), (20, 40.0), (30, 60.0)]
    assert scalars["reward/holdout_acc"] == [(30, 0.75)]
    assert scalars["reward/refit"] == [(30, 1.0)]
    # the JSONL is unchanged by it
    rows = MetricsLog.read(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in rows] == [10, 20, 30, 30]
    assert rows[-1]["reward/refit"] is True and rows[1]["episode/length"] == 40


def test_tensorboard_off_writes_no_event_files(tmp_path: Path) -> None:
    log = MetricsLog(tmp_path / "metrics.jsonl", tensorboard=False)
    log.write(1, {"episode/return": 1.0})
    log.close()
    assert not (tmp_path / TENSORBOARD_DIR).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.jsonl"]
    assert MetricsLog.read(tmp_path / "metrics.jsonl")[0]["episode/return"] == 1.0


@needs_tensorboard
def test_non_numeric_values_are_skipped(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    log = MetricsLog(tmp_path / "metrics.jsonl")
    values = {
        "run/phase": "evaluating",
        "run/note": None,
        "episode/logs_list": [1, 2, 3],
        "run/extra": {"a": 1},
        "losses/nan": float("nan"),
        "losses/inf": np.float64("inf"),
        "run/name": np.str_("x"),
        "run/huge": 10**400,
        "losses/q": 0.5,
    }
    with caplog.at_level(logging.WARNING, logger="dip_core.run.runs"):
        log.write(5, values)
        log.close()
    assert not caplog.records
    assert _scalars(tmp_path) == {"losses/q": [(5, 0.5)]}
    (row,) = MetricsLog.read(tmp_path / "metrics.jsonl")
    assert row["run/phase"] == "evaluating" and row["episode/logs_list"] == [1, 2, 3]


@needs_tensorboard
def test_resume_purges_redone_steps(tmp_path: Path) -> None:
    path = tmp_path / "metrics.jsonl"
    log = MetricsLog(path)
    for step in (1, 2, 3, 4):
        log.write(step, {"episode/return": float(step)})
    log.close()
    MetricsLog.truncate_after(path, 2)  # killed after step 4; the checkpoint is at step 2
    time.sleep(1.05)  # event file names sort by their whole-second timestamp first
    log = MetricsLog(path)
    for step in (3, 4):
        log.write(step, {"episode/return": 10.0 * step})
    log.close()
    redone = [(1, 1.0), (2, 2.0), (3, 30.0), (4, 40.0)]  # the killed run's 3 and 4 are gone
    assert _scalars(tmp_path)["episode/return"] == redone
    assert _served_scalars(tmp_path, "episode/return") == redone
    assert [r["episode/return"] for r in MetricsLog.read(path)] == [1.0, 2.0, 30.0, 40.0]


@needs_tensorboard
def test_a_failing_writer_warns_once_and_keeps_the_jsonl(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    log = MetricsLog(tmp_path / "metrics.jsonl")
    assert log._tb is not None

    def broken(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    log._tb.write = broken  # type: ignore[method-assign]
    with caplog.at_level(logging.WARNING, logger="dip_core.run.runs"):
        for step in (1, 2, 3):
            log.write(step, {"episode/return": float(step)})
        log.close()
    assert len(caplog.records) == 1 and "disk full" in caplog.records[0].getMessage()
    assert [r["step"] for r in MetricsLog.read(tmp_path / "metrics.jsonl")] == [1, 2, 3]


@needs_tensorboard
def test_unwritable_tensorboard_dir_does_not_fail_the_run(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    (tmp_path / TENSORBOARD_DIR).write_text("a file where the folder should be")
    with caplog.at_level(logging.WARNING, logger="dip_core.run.runs"):
        log = MetricsLog(tmp_path / "metrics.jsonl")
        log.write(1, {"episode/return": 1.0})
        log.close()
    assert len(caplog.records) == 1 and "TensorBoard logging is off" in caplog.records[0].message
    assert MetricsLog.read(tmp_path / "metrics.jsonl")[0]["episode/return"] == 1.0


@pytest.mark.parametrize("asked", [None, True])
def test_missing_tensorboard_costs_nothing(
    asked: bool | None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:  # fmt: skip
    for name in TENSORBOARD_MODULES:
        monkeypatch.setitem(sys.modules, name, None)  # importing it raises ImportError
    with caplog.at_level(logging.WARNING, logger="dip_core.run.runs"):
        log = MetricsLog(tmp_path / "metrics.jsonl", tensorboard=asked)
        log.write(1, {"episode/return": 1.0})
        log.close()
    assert not (tmp_path / TENSORBOARD_DIR).exists()
    assert MetricsLog.read(tmp_path / "metrics.jsonl")[0]["episode/return"] == 1.0
    # silent when TensorBoard was optional; a warning when it was asked for
    assert len(caplog.records) == (1 if asked else 0)
