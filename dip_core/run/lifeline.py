"""Worker processes that end with the process that started them.

A ``dip-rl train`` killed with SIGKILL (or by the out-of-memory killer) runs no clean-up, so its
worker processes would go on without it: world generation workers wait on their task queue, of
which each holds both ends, for ever. Every worker the project starts (world generation, env
workers) calls :func:`die_with_parent` first thing, with the pid of the process that started it:

- on Linux, ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` has the kernel kill the worker the moment its
  parent's starting thread ends; asked only where that thread is the parent's main thread (whose
  end is the process's), since a pool started from a thread that ends first would lose its
  workers with it;
- everywhere, a daemon thread checks every :data:`POLL_S` seconds that the parent is still the
  worker's parent (an orphan is given to another process) and ends the worker if not.

A parent that died before the worker got this far is noticed at once.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1
"""``prctl`` option: the signal the kernel sends this process when its parent ends (Linux)."""
POLL_S = 0.5
"""How often the watching thread checks that the parent is alive."""


def parent_death_signal_ok() -> bool:
    """Whether a worker started from the calling thread may ask for the parent-death signal:
    only from the main thread (the signal follows the starting thread, not the process)."""
    return threading.current_thread() is threading.main_thread()


def _set_parent_death_signal() -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
    except (OSError, AttributeError):  # no libc, or no prctl in it
        return False


def die_with_parent(parent_pid: int, death_signal: bool = True) -> None:
    """End this process when ``parent_pid`` (the process that started it) ends: the kernel's
    parent-death signal (Linux, with ``death_signal``) and a thread that watches the parent.
    Call it first thing in a worker process."""
    if death_signal:
        _set_parent_death_signal()
    if os.getppid() != parent_pid:  # the parent was gone before the signal was asked for
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


__all__ = ["POLL_S", "die_with_parent", "parent_death_signal_ok"]
