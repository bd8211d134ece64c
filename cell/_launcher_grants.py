"""The capability wrappers the launcher hands out, and their revocation when a service ends.

Each grant of the authority table goes over wrapped in a revocable membrane (`cell._membrane`).
A capability minted per holder (`cell._authority.MINTED`) is first minted for the holder by its
issuer's minter, which only the launcher holds, so the issuer knows who relays each call. When
a service dies or stops, every wrapper it held and every wrapper of what it served is cut,
and the surviving holders are told at once, so they fail closed before their next call.
What the launcher serves itself (the drill bench) is wrapped the same way, with the launcher as
its issuer, and cut when its holder ends.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import Any

from cell import _schema as schema
from cell._authority import LAUNCHER, MINTED, ServiceSpec
from cell._launcher_host import Instance
from cell._membrane import Revoker, revocable


@dataclass
class _Wrapper:
    revoker: Revoker
    issuer: str
    holder: str
    capability: str


async def _target(issuer: Instance, capability: str, holder: str) -> Any:
    """The issuer's capability for `holder`: minted for it when the table says so."""
    minter = MINTED.get(capability)
    if minter is None:
        return issuer.exports[capability]
    if minter == "auditMinter":
        return (await issuer.exports[minter].writerFor(holder)).writer
    return (await issuer.exports[minter].forHolder(holder)).cap


class GrantWrappers:
    """Every wrapper the launcher handed out that is not cut yet."""

    def __init__(
        self,
        table: tuple[ServiceSpec, ...],
        instances: dict[str, Instance],
        up: dict[str, asyncio.Event],
    ) -> None:
        self._table = table
        self._instances = instances
        self._up = up
        self._wrappers: list[_Wrapper] = []

    async def wrap(self, holder: str, capability: str, wait: bool = False) -> Any:
        """A fresh wrapper of `capability` for `holder`; `wait` waits until its issuer is up."""
        spec = next(s for s in self._table if s.name == holder)
        grant = next(g for g in spec.holds if g.capability == capability)
        if wait:
            await self._up[grant.issuer].wait()
        issuer = self._instances.get(grant.issuer)
        if issuer is None or not issuer.ready.is_set():
            raise LookupError(f"{grant.issuer} is not up; {capability} cannot be granted yet")
        target = await _target(issuer, capability, holder)
        interface = schema.CAPABILITY_INTERFACES[capability]
        label = f"{capability} from {grant.issuer} to {holder}"
        wrapper, revoker = revocable(interface, target, label)
        self._wrappers.append(_Wrapper(revoker, grant.issuer, holder, capability))
        return wrapper

    def issuer_of(self, holder: str, capability: str) -> str:
        """The issuer of one of `holder`'s grants, as the table says."""
        spec = next(s for s in self._table if s.name == holder)
        return next(g.issuer for g in spec.holds if g.capability == capability)

    def wrap_own(self, holder: str, capability: str, server: Any) -> Any:
        """A fresh wrapper for `holder` of a capability the launcher serves itself (`server`)."""
        interface = schema.CAPABILITY_INTERFACES[capability]
        target = interface._new_client(server)
        wrapper, revoker = revocable(interface, target, f"{capability} from {LAUNCHER} to {holder}")
        self._wrappers.append(_Wrapper(revoker, LAUNCHER, holder, capability))
        return wrapper

    def not_yet(self, holder: str, capability: str, issuer: str) -> Any:
        """A wrapper that is revoked from the start: the issuer of a late grant is not up."""
        interface = schema.CAPABILITY_INTERFACES[capability]
        label = f"{capability} from {issuer} to {holder}"
        wrapper, revoker = revocable(interface, None, label)
        revoker.revoke(f"{issuer} is not up yet")
        return wrapper

    async def revoke_for(self, name: str, reason: str) -> int:
        """Cut every wrapper `name` held or issued; returns how many were cut."""
        cut: list[_Wrapper] = []
        for wrapper in self._wrappers:
            if name in (wrapper.issuer, wrapper.holder) and not wrapper.revoker.revoked:
                wrapper.revoker.revoke(reason)
                cut.append(wrapper)
        self._wrappers = [w for w in self._wrappers if not w.revoker.revoked]
        # Tell the surviving holders now, so they fail closed at once, not at their next call.
        for wrapper in cut:
            holder = self._instances.get(wrapper.holder)
            if holder is not None and wrapper.holder != name:
                async with holder.revoked_changed:
                    holder.revoked_names.append(wrapper.capability)
                    holder.revoked_changed.notify_all()
        return len(cut)
