"""Labeller names: what a person may call themselves (the id their answers are stored under)."""

from __future__ import annotations

import re

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.@-]{0,39}")
"""Labeler names: 1-40 characters, letters, digits and ``_.@-``, starting with a letter or digit."""


def check_name(value: object) -> str:
    """Return a valid labeler name or raise ``ValueError`` saying what is allowed."""
    if not isinstance(value, str) or not NAME_PATTERN.fullmatch(value) or value == "auto":
        raise ValueError(
            "a labeler name has 1-40 characters: letters, digits and _ . @ -, starting with a "
            f"letter or digit (and is not 'auto'); got {str(value)[:60]!r}"
        )
    return value
