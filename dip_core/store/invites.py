"""Invites: the personal links through which remote labellers reach the labeler.

Each invite gives one person (its name) a secret token; the store keeps only the token's
SHA-256 digest, so a copy of the store gives no one access. A new invite for a name replaces the
old one (the old link stops working); a revoked invite admits nobody. The name a label carries
is the invite's, never one the person types.

:class:`StoreInvites` is a mixin of :class:`dip_core.store.PreferenceStore`, like
:class:`~dip_core.store.meta.StoreMeta`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import secrets
import time

from dip_core.store.records import StoreError

TOKEN_BYTES = 24
"""Random bytes per token (192 bits; 32 URL-safe characters)."""


def token_digest(token: str) -> str:
    """The SHA-256 hex digest a token is stored as."""
    return hashlib.sha256(token.encode()).hexdigest()


@dataclasses.dataclass(frozen=True)
class InviteRecord:
    """One invite as stored (never the token itself)."""

    name: str
    created_at: float
    revoked_at: float | None

    @property
    def active(self) -> bool:
        return self.revoked_at is None


class StoreInvites:
    """Invite methods of :class:`~dip_core.store.PreferenceStore`."""

    def invite(self, name: str) -> str:
        """A new token for ``name``, replacing any earlier one (whose link stops working).
        Returns the token: it is shown once and only its digest is stored."""
        if not isinstance(name, str) or not name or name == "auto":
            raise StoreError(
                f"invite: name must be a non-empty str other than 'auto', got {name!r}"
            )
        token = secrets.token_urlsafe(TOKEN_BYTES)
        self._write(
            lambda: self._conn.execute(
                "INSERT OR REPLACE INTO invites (name, token_sha256, created_at, revoked_at)"
                " VALUES (?, ?, ?, NULL)",
                (name, token_digest(token), time.time()),
            )
        )
        return token

    def revoke(self, name: str) -> bool:
        """Revoke ``name``'s invite; ``False`` if it had no active one. Its labels stay."""

        def txn() -> bool:
            cur = self._conn.execute(
                "UPDATE invites SET revoked_at = ? WHERE name = ? AND revoked_at IS NULL",
                (time.time(), name),
            )
            return cur.rowcount > 0

        return self._write(txn)

    def invites(self) -> list[InviteRecord]:
        """Every invite, by name (revoked ones too)."""
        rows = self._read(
            lambda: (
                self._db()
                .execute("SELECT name, created_at, revoked_at FROM invites ORDER BY name")
                .fetchall()
            )
        )
        return [InviteRecord(*r) for r in rows]

    def invitee(self, token: object) -> str | None:
        """The name of the active invite with this token, or ``None``."""
        if not isinstance(token, str) or not token or len(token) > 200:
            return None
        row = self._read(
            lambda: (
                self._db()
                .execute(
                    "SELECT name FROM invites WHERE token_sha256 = ? AND revoked_at IS NULL",
                    (token_digest(token),),
                )
                .fetchone()
            )
        )
        return None if row is None else str(row[0])
