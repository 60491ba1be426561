"""Worker processes end with the process that started them, even one killed with SIGKILL.

Each test starts a parent in its own session (its process group is its pid, and every process
it starts stays in that group), waits until its workers are busy, kills the parent with SIGKILL
and waits (a generous deadline, not a fixed sleep) until no process of the group is left.
Whatever is left when a test fails is killed, so a failure leaves no process behind either.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DEADLINE_S = 30.0
"""How long the workers may take to end after their parent (they take about a second)."""


def _group(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:  # ended while we looked
            continue
        state, _ppid, group = text.rsplit(")", 1)[1].split()[:3]
        if int(group) == pgid and state != "Z":
            pids.append(int(stat.parent.name))
    return pids


def _wait_for(condition: Callable[[], bool], seconds: float, what: str) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {seconds:.0f} s")
        time.sleep(0.1)


def _kill_parent_and_expect_no_child(
    code: str, cwd: Path, busy: Callable[[list[int]], bool], what: str
) -> None:
    """Run ``code`` (its output goes to ``cwd/stdout``, ``cwd/stderr``) until
    ``busy(its children)``, kill it with SIGKILL and wait until none of its processes is left."""
    with open(cwd / "stdout", "wb") as out, open(cwd / "stderr", "wb") as err:
        parent = subprocess.Popen(
            [sys.executable, "-c", code],
            cwd=cwd,
            env={**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"},
            start_new_session=True,
            stdout=out,
            stderr=err,
        )
    pgid = parent.pid

    def under_way() -> bool:
        if parent.poll() is not None:
            raise AssertionError(f"the parent ended first: {(cwd / 'stderr').read_text()}")
        return busy([p for p in _group(pgid) if p != pgid])

    try:
        _wait_for(under_way, 120, f"{what} under way")
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        _wait_for(lambda: not _group(pgid), DEADLINE_S, f"{what}: every process ended")
    finally:
        if _group(pgid):
            os.killpg(pgid, signal.SIGKILL)


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
def test_world_generation_workers_end_with_a_killed_parent(tmp_path: Path) -> None:
    cache = tmp_path / "worlds"
    code = (
        "from dip_core.envs.treechop.worlds import WorldBank\n"
        f"WorldBank({str(cache)!r}, peaceful=False).ensure(range(5000), workers=2,"
        " progress=False)\n"
    )

    def generating(children: list[int]) -> bool:  # two workers, and worlds coming back
        return len(children) >= 2 and any(cache.rglob("world_*.pkl.z"))

    _kill_parent_and_expect_no_child(code, tmp_path, generating, "world generation")


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
def test_env_workers_end_with_a_killed_parent(tmp_path: Path) -> None:
    ready = tmp_path / "ready"
    code = (
        "from pathlib import Path\n"
        "import numpy as np\n"
        "from dip_core.envs.treechop.env import TreeChopConfig\n"
        "from dip_core.envs.vector import EnvBatch\n"
        "envs = EnvBatch(TreeChopConfig(worlds='fixed'), 2, 'async', workers=2)\n"
        "envs.reset(0)\n"
        f"Path({str(ready)!r}).touch()\n"
        "while True:\n"
        "    envs.step_async(np.array([1, 2]))\n"
        "    envs.step_wait()\n"
    )

    def stepping(children: list[int]) -> bool:
        return len(children) >= 2 and ready.exists()

    _kill_parent_and_expect_no_child(code, tmp_path, stepping, "env worker")


def test_a_worker_whose_parent_is_gone_ends_at_once() -> None:
    """The parent may die before the worker asks for the signal: it is noticed at start."""
    code = (
        "import os\n"
        "from dip_core.run.lifeline import die_with_parent\n"
        "die_with_parent(os.getppid() + 1_000_000)\n"  # no such parent: not ours
        "print('still here')\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert done.returncode == 1 and "still here" not in done.stdout, done.stderr


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")
def test_the_labeler_leaves_no_process_behind(tmp_path: Path) -> None:
    """The labeler serves from threads of its own process (``dip-rl label``, or the training
    process with ``--labeler``): killed, nothing of it runs on."""
    from dip_core.store import PreferenceStore

    PreferenceStore.open(tmp_path / "store.sqlite").close()
    code = (
        "from dip_core.cli import main\n"
        f"main(['label', '--store', {str(tmp_path / 'store.sqlite')!r}, '--port', '0'])\n"
    )

    def serving(children: list[int]) -> bool:
        return b"labeler: open http://" in (tmp_path / "stdout").read_bytes()

    _kill_parent_and_expect_no_child(code, tmp_path, serving, "labeler")
