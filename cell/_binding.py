"""Capabilities bound to their holder: who relays a call comes from the grant, never the caller.

The launcher mints each holder its own `jobOrders`, `approvalRequests`, `approvalDesk`,
`alarmActions` and `stop` through the issuer's minter (`cell._authority.MINTED`), and the issuer
binds the capability it mints to that holder's name (`HolderBinding`). A call whose
`Actor.service` names another service is forged: it is refused with a sentence that says so, and
the attempt goes to the issuer's ledger as `actor.forged`, naming the claimed and the real
service. An empty `Actor.service` is filled in with the holder.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Awaitable, Callable
from typing import Any

from cell._types import Actor, AuditEntryDraft

log = logging.getLogger(__name__)

FORGED_ACTION = "actor.forged"
HOLDER_MAX_CHARS = 64
_TEXT_MAX_CHARS = 128

Recorder = Callable[[AuditEntryDraft], Awaitable[int]]

# How the approval desk labels a request by the service it came through (`requested_via`).
VIA_OF_SERVICE = {"web": "web", "gateways.mes": "mes"}


def via_of(service: str) -> str:
    """The `via` of a request relayed by `service` (its own name when it has no label)."""
    return VIA_OF_SERVICE.get(service, service)


class HolderBinding:
    """The holder one minted capability was granted to, and the check every call goes through."""

    def __init__(
        self,
        capability: str,
        holder: str,
        record: Recorder,
        *,
        relays_for: frozenset[str] = frozenset(),
    ) -> None:
        if not holder or len(holder) > HOLDER_MAX_CHARS:
            raise ValueError(f"a {capability} must be bound to a service name, not {holder!r}")
        self.capability = capability
        self.holder = holder
        # Services the holder may name as the one it relays for (jobs asking for approval on
        # behalf of the web or the MES); every other name is forged.
        self.relays_for = relays_for
        self._record = record
        self.forgeries = 0

    def __repr__(self) -> str:
        return f"HolderBinding({self.capability} for {self.holder})"

    async def bind(self, actor: Actor, method: str) -> Actor | str:
        """The actor as the holder's (service filled in), or why the call is refused.

        A refusal is recorded in the ledger before it is returned; a ledger that cannot take
        it is logged, and the call is refused all the same."""
        claimed = actor.service
        if claimed in ("", self.holder):
            return dataclasses.replace(actor, service=self.holder)
        if claimed in self.relays_for:
            return actor
        return await self.forged(actor, method, claimed)

    async def correct(self, actor: Actor, method: str) -> Actor:
        """The actor as the holder's; a forged service is ledgered and replaced, not refused.

        For a stop, which is never refused: it is carried out under the real holder's name."""
        if actor.service in ("", self.holder) or actor.service in self.relays_for:
            return dataclasses.replace(actor, service=actor.service or self.holder)
        await self.forged(actor, method, actor.service, result=f"carried out as {self.holder}")
        return dataclasses.replace(actor, service=self.holder)

    async def forged(
        self, actor: Actor, method: str, claimed: str, *, result: str = "refused"
    ) -> str:
        """Record a call that claims `claimed` (a service, or what it said of one) as forged;
        the sentence that refuses it."""
        self.forgeries += 1
        claimed = claimed[:HOLDER_MAX_CHARS]
        reason = (
            f"refused: this {self.capability} capability was granted to {self.holder}, "
            f"but the call names {claimed!r} as the service it comes through; "
            "the attempt is recorded in the audit ledger"
        )
        log.warning(
            "forged actor refused",
            extra={
                "capability": self.capability,
                "method": method,
                "claimed_service": claimed,
                "real_service": self.holder,
            },
        )
        draft = AuditEntryDraft(
            action=FORGED_ACTION,
            result=result,
            person=actor.person[:HOLDER_MAX_CHARS],
            parameters={
                "capability": self.capability,
                "method": method,
                "claimed_service": claimed,
                "real_service": self.holder,
                "terminal": actor.terminal[:_TEXT_MAX_CHARS],
            },
        )
        try:
            await self._record(draft)
        except Exception as err:  # the refusal stands; only its record is missing
            log.error("the ledger did not take %s from %s: %s", FORGED_ACTION, self.holder, err)
        return reason


def minter_server(minter_interface: Any, mint: Callable[[str], Any]) -> Any:
    """A server of `minter_interface` (`forHolder(holder) -> (cap)`) that calls `mint(holder)`.

    Only the launcher holds a minter; `mint` builds the capability bound to that holder."""

    class _Minter(minter_interface.Server):  # type: ignore[misc]
        async def forHolder(self, holder: str, _context: Any, **_: Any) -> None:
            name = str(holder)
            if not name or len(name) > HOLDER_MAX_CHARS:
                raise ValueError(f"a holder is a service name of 1 to {HOLDER_MAX_CHARS} chars")
            _context.results.cap = mint(name)

    _Minter.__name__ = _Minter.__qualname__ = "Minter" + str(
        minter_interface.schema.node.displayName
    ).rsplit(":", 1)[-1].removesuffix("Minter")
    return _Minter()
