"""Identity sessions of X.509 users: opened on the word of the OPC UA gateway, bounded here.

Only the OPC UA gateway sees a certificate user's token signature (it is made over that
gateway's secure channel), so only it can verify one; it asks for a session through
`CertificateSessions`, which it alone holds. What it can vouch for is bounded here: never a name
of an account of the identity store (so never an operator, supervisor or admin, and never a
person who could log in at the console), never a role beyond `mes` or `viewer`. The sessions live
in this process's memory, by the hash of their token, with the same inactivity and absolute
expiry as a password session; a restart of the approval service ends them (the gateway's
re-check then closes the OPC UA session, and the client's next activation opens a new one).
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

from cell._approvaltypes import Role, Session
from cell._clock import Clock

CERTIFICATE_ROLES = frozenset({Role.MES, Role.VIEWER})
TOKEN_PREFIX = "x509-"


@dataclass
class _Row:
    name: str
    role: Role
    thumbprint: str
    terminal: str
    created_at_ns: int
    last_seen_ns: int


def _key(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


class CertificateSessionBook:
    """The open sessions of certificate users, and the role each name was last vouched for."""

    def __init__(self, clock: Clock, inactivity_s: float, absolute_s: float) -> None:
        self._clock = clock
        self._inactivity_ns = round(inactivity_s * 1e9)
        self._absolute_ns = round(absolute_s * 1e9)
        self._rows: dict[str, _Row] = {}
        # A job waiting for its turn asks for approval after its MES session may have ended;
        # the requester's role is then the one the gateway last vouched for.
        self._vouched: dict[str, Role] = {}

    def __len__(self) -> int:
        return len(self._rows)

    def open(self, name: str, role: Role, thumbprint: str, terminal: str) -> Session:
        """A new session for `name` (already checked by the identity service)."""
        token = TOKEN_PREFIX + secrets.token_urlsafe(32)
        now_ns = self._clock.wall_ns()
        self._rows[_key(token)] = _Row(name, role, thumbprint, terminal, now_ns, now_ns)
        self._vouched[name] = role
        return Session(name, frozenset({role}), token, self._expiry(now_ns, now_ns))

    def find(self, token: str, touch: bool) -> Session | None:
        """The live session behind `token`, refreshed when `touch`; None when there is none."""
        if not token.startswith(TOKEN_PREFIX):
            return None
        key = _key(token)
        row = self._rows.get(key)
        if row is None:
            return None
        now_ns = self._clock.wall_ns()
        if now_ns >= self._expiry(row.created_at_ns, row.last_seen_ns):
            del self._rows[key]
            return None
        if touch:
            row.last_seen_ns = now_ns
        return Session(
            row.name,
            frozenset({row.role}),
            token,
            self._expiry(row.created_at_ns, row.last_seen_ns),
        )

    def end(self, token: str) -> str:
        """End the session behind `token`; the user's name, or "" when there was none."""
        row = self._rows.pop(_key(token), None) if token.startswith(TOKEN_PREFIX) else None
        return row.name if row is not None else ""

    def vouched_role(self, name: str) -> Role | None:
        """The role the gateway last vouched for `name`; None if it never did."""
        return self._vouched.get(name)

    def end_expired(self) -> int:
        """Drop sessions past either expiry; how many."""
        now_ns = self._clock.wall_ns()
        keys = [
            key
            for key, row in self._rows.items()
            if now_ns >= self._expiry(row.created_at_ns, row.last_seen_ns)
        ]
        for key in keys:
            del self._rows[key]
        return len(keys)

    def _expiry(self, created_ns: int, last_seen_ns: int) -> int:
        return min(last_seen_ns + self._inactivity_ns, created_ns + self._absolute_ns)
