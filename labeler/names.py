"""Labeller names: what a person may call themselves (the id their answers are stored under),
and what a tab's browser remembers of who it is."""

from __future__ import annotations

import logging
import re
import uuid

import viser

from labeler.page_script import INVITE_STORAGE_KEY, NAME_STORAGE_KEY

logger = logging.getLogger(__name__)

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


RECALL_TIMEOUT_S = 5.0
"""How long a new tab's session waits for the browser to say whom it remembers."""


def saved_identity(client: viser.ClientHandle, invites: bool) -> str | None:
    """The name (or, invite-only, the invite token) a tab's browser keeps for this labeler;
    ``None`` for a first visit, a tab that left or blocked storage."""
    key = INVITE_STORAGE_KEY if invites else NAME_STORAGE_KEY
    try:
        return client.local_storage.get_item(key, timeout=RECALL_TIMEOUT_S)
    except (RuntimeError, TimeoutError) as exc:
        logger.info("labeler: no saved identity for a new tab (%s)", exc)
        return None
