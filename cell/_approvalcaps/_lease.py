"""The CycleLease capability: a lease's holder runs, holds, resumes and finishes its cycle
through it, and keeps it alive.

The server adapts a `LeaseHandler` (a `CycleLease` of the approval service); the client returns
the lease's command results and state as frozen values.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from cell import _schema as schema
from cell import _wire as wire
from cell._approvalcaps._approvalwire import lease_state_from_wire, lease_state_to_wire
from cell._approvaltypes import LeaseState
from cell._errors import rpc_call
from cell._types import CommandResult


class LeaseHandler(Protocol):
    """What a CycleLease server delegates to: one lease of the approval service."""

    async def run(self) -> CommandResult:
        """Select the program and start it, at most once."""
        ...

    async def hold(self) -> CommandResult:
        """Hold the running cycle."""
        ...

    async def resume(self) -> CommandResult:
        """Resume a held cycle."""
        ...

    async def finish(self) -> CommandResult:
        """Stop the cycle and end the lease."""
        ...

    async def keep_alive(self) -> bool:
        """The holder is alive; False once the lease is dead."""
        ...

    async def state(self) -> LeaseState:
        """Whether the lease still grants anything."""
        ...


@dataclass(frozen=True)
class LeaseOffer:
    """The server side of a ticket's answer: a lease handler when granted, or the reason."""

    granted: bool
    reason: str
    lease: LeaseHandler | None = None


class CycleLeaseServer(schema.approval.CycleLease.Server):  # type: ignore[misc]
    """Serves one lease handler as a CycleLease capability."""

    def __init__(self, lease: LeaseHandler) -> None:
        self._lease = lease

    async def run(self, _context: Any, **_: Any) -> None:
        """Select and start, once."""
        wire.result_to_wire(await self._lease.run(), _context.results.init("result"))

    async def hold(self, _context: Any, **_: Any) -> None:
        """Hold the cycle."""
        wire.result_to_wire(await self._lease.hold(), _context.results.init("result"))

    async def resume(self, _context: Any, **_: Any) -> None:
        """Resume the cycle."""
        wire.result_to_wire(await self._lease.resume(), _context.results.init("result"))

    async def finish(self, _context: Any, **_: Any) -> None:
        """Stop and end the lease."""
        wire.result_to_wire(await self._lease.finish(), _context.results.init("result"))

    async def keepAlive(self, _context: Any, **_: Any) -> None:
        """The holder is alive."""
        _context.results.alive = await self._lease.keep_alive()

    async def state(self, _context: Any, **_: Any) -> None:
        """The lease's state."""
        lease_state_to_wire(await self._lease.state(), _context.results.init("state"))


class CycleLeaseClient:
    """A cycle lease, as its holder sees it."""

    def __init__(self, cap: Any) -> None:
        self._cap = cap

    @rpc_call
    async def run(self) -> CommandResult:
        """Select the program and start it; at most once per lease."""
        return wire.result_from_wire((await self._cap.run()).result)

    @rpc_call
    async def hold(self) -> CommandResult:
        """Hold the running cycle."""
        return wire.result_from_wire((await self._cap.hold()).result)

    @rpc_call
    async def resume(self) -> CommandResult:
        """Resume a held cycle."""
        return wire.result_from_wire((await self._cap.resume()).result)

    @rpc_call
    async def finish(self) -> CommandResult:
        """Stop the cycle and end the lease."""
        return wire.result_from_wire((await self._cap.finish()).result)

    @rpc_call
    async def keep_alive(self) -> bool:
        """Tell the service the holder lives (at least every second); False once it is dead."""
        return bool((await self._cap.keepAlive()).alive)

    @rpc_call
    async def state(self) -> LeaseState:
        """Whether the lease still grants anything, and why not."""
        return lease_state_from_wire((await self._cap.state()).state)


@dataclass(frozen=True)
class LeaseGrant:
    """A decided request: granted with a lease, or not with the reason."""

    granted: bool
    reason: str
    lease: CycleLeaseClient | None
