"""Reading a versioned JSON file: parse, check ``schema_version``, validate into a model.

Run configs (``config.json``), autoencoder folders (``config.json``) and dataset manifests
(``manifest.json``) are all read this way, so every one of them reports a bad file the same way:
the file, the field, and what to do.
"""

from __future__ import annotations

import json
from collections.abc import Collection
from pathlib import Path
from typing import Any, TypeVar

import pydantic

from dip_core.validation import describe

M = TypeVar("M", bound=pydantic.BaseModel)


def read_versioned(
    path: Path,
    versions: Collection[int],
    *,
    fix: str,
    error: type[ValueError] = ValueError,
) -> tuple[dict[str, Any], int]:
    """The JSON object in ``path`` and its ``schema_version`` (one of ``versions``).

    ``fix`` finishes every message (what the user should do); errors are ``error``.
    """
    try:
        raw = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc}); {fix}") from exc
    version = raw.get("schema_version") if isinstance(raw, dict) else None
    if version not in versions:
        want = " or ".join(str(v) for v in sorted(versions))
        raise error(f"{path}: field 'schema_version' is {version!r}, expected {want}; {fix}")
    return raw, int(version)


def validate(
    model: type[M], data: Any, path: Path, *, where: str = "", error: type[ValueError] = ValueError
) -> M:
    """``model`` from ``data``; one line per bad field, each naming ``path`` (and ``where``)."""
    if where and not isinstance(data, dict):
        raise error(f"{path}: field {where!r} is missing or not an object")
    try:
        return model.model_validate(data)
    except pydantic.ValidationError as exc:
        prefix = f"{path}: {where}" if where else str(path)
        raise error(describe(exc, prefix, model)) from exc
