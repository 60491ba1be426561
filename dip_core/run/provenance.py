"""Which code made a run: a digest of the package's sources, and the git commit when there is one.

A sweep reuses a finished run only when the same code made it (``code_digest`` equal): a table
labelled with the current code must not be filled by runs of an older one. The digest covers
every ``.py`` file of ``dip_core`` (sorted paths and contents), so it also tells apart two runs
made from one commit with different uncommitted changes, and it needs no git.
"""

from __future__ import annotations

import functools
import hashlib
import subprocess
from pathlib import Path
from typing import Any

PACKAGE = Path(__file__).resolve().parent


@functools.lru_cache(maxsize=1)
def code_record() -> dict[str, Any]:
    """``{"code_digest": ..., "commit": ... or None, "dirty": ... or None}``."""
    h = hashlib.blake2b(digest_size=16)
    for path in sorted(PACKAGE.rglob("*.py")):
        h.update(str(path.relative_to(PACKAGE)).encode() + b"\0" + path.read_bytes() + b"\0")
    return {"code_digest": h.hexdigest()} | _git(PACKAGE.parent)


def _git(root: Path) -> dict[str, Any]:
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10
        )
        if commit.returncode != 0:
            return {"commit": None, "dirty": None}
        status = subprocess.run(
            ["git", "status", "--porcelain", "--", "dip_core"], cwd=root, capture_output=True,
            text=True, timeout=10,
        )  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return {"commit": None, "dirty": None}
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}
