"""The security side's entries in the audit ledger.

Every call the MES security code makes to another service (a login, a logout, an account check,
a ledger entry) is bounded by `cell._waits.within` on the injected clock. `_Ledger` writes the
security events (sessions, refused logins, certificates) best-effort: a failure is logged and
counted, never a reason to refuse or to hang a client's request.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TypeVar

from cell import Clock
from cell._logging import bounded, cut
from cell._types import AuditEntryDraft
from cell._waits import within

log = logging.getLogger(__name__)

T = TypeVar("T")
Recorder = Callable[[AuditEntryDraft], Awaitable[int]]
LEDGER_TIMEOUT_S = 2.0
# The longest text of an entry's person or parameter (a subject, a name, an address).
PEER_FIELD_CHARS = 1_000


@dataclass
class _Ledger:
    """Best-effort entries in the audit ledger, bounded in time; a failure is logged."""

    record: Recorder | None
    clock: Clock
    failures: int = field(default=0)

    async def note(
        self,
        action: str,
        result: str,
        person: str = "",
        parameters: dict[str, object] | None = None,
    ) -> None:
        if self.record is None:
            return
        # What a peer sent (a certificate's subject, a user name) is cut before it is kept: the
        # ledger keeps every entry for years, and one 100 KB subject per attempt would fill it.
        kept = {key: bounded(value, PEER_FIELD_CHARS) for key, value in (parameters or {}).items()}
        draft = AuditEntryDraft(action, result, cut(person, PEER_FIELD_CHARS), kept)
        try:
            await within(self.clock, LEDGER_TIMEOUT_S, self.record(draft))
        except Exception as err:
            self.failures += 1
            log.error("the ledger did not take %s for %r: %s", action, person, err)
