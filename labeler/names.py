"""Labeller names: what a person may call themselves (the id their answers are stored under)."""

from __future__ import annotations

import re
import uuid

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.@-]{0,39}")
"""Labeler names: 1-40 characters, letters, digits and ``_.@-``, starting with a letter or digit."""
GENERATED_PREFIX = "unnamed-"
"""The prefix of the one-off id a tab has before its person gives a name
(:func:`generated_id`); no name may start with it, so no generated id ever becomes one."""


def generated_id() -> str:
    """A one-off ``unnamed-<random>`` id for a tab nobody named yet: it never labels, is never
    shown, and :func:`check_name` refuses it as a name."""
    return f"{GENERATED_PREFIX}{uuid.uuid4().hex[:12]}"


def check_name(value: object) -> str:
    """Return a valid labeler name or raise ``ValueError`` saying what is allowed."""
    if (
        not isinstance(value, str)
        or not NAME_PATTERN.fullmatch(value)
        or value == "auto"
        or value.lower().startswith(GENERATED_PREFIX)
    ):
        raise ValueError(
            "a labeler name has 1-40 characters: letters, digits and _ . @ -, starting with a "
            f"letter or digit (and is not 'auto' and does not start with '{GENERATED_PREFIX}');"
            f" got {str(value)[:60]!r}"
        )
    return value
