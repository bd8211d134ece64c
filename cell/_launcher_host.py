"""The launcher's side of one service connection, and what it knows of each service it runs.

Each generation of a service is an `Instance`: its process, its socket, what it exports and which
of its grants were revoked. The service's bootstrap capability is a `_Host` over its instance:
the service asks it for its grants (and fresh ones after a revocation), exports what it serves,
says when it is ready and waits on it for revocations.
"""

from __future__ import annotations

import asyncio
import socket
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from cell import _schema as schema
from cell._authority import ServiceSpec

if TYPE_CHECKING:
    from cell._launcher import Launcher


@dataclass
class Instance:
    """One generation of a service, from its spawn to its exit."""

    spec: ServiceSpec
    generation: int
    process: asyncio.subprocess.Process | None = None
    # The listening socket in the service's own folder of the run directory, and its RPC end.
    listener: socket.socket | None = None
    rpc: Any = None
    accepting: asyncio.Task[None] | None = None
    # The process spawned for this slot, once it exists: only it may connect (SO_PEERCRED).
    spawned: asyncio.Future[asyncio.subprocess.Process] = field(
        default_factory=lambda: asyncio.get_running_loop().create_future()
    )
    exports: dict[str, Any] = field(default_factory=dict)
    ready: asyncio.Event = field(default_factory=asyncio.Event)
    revoked_names: list[str] = field(default_factory=list)
    revoked_changed: asyncio.Condition = field(default_factory=asyncio.Condition)
    connected: bool = False
    started_at: float = 0.0


class _Host(schema.host.ServiceHost.Server):  # type: ignore[misc]
    """The launcher's side of one service connection."""

    def __init__(self, launcher: Launcher, instance: Instance) -> None:
        self._launcher = launcher
        self._instance = instance

    async def grants(self, _context: Any, **_: Any) -> None:
        """Hand over the row's capabilities, each freshly wrapped; a late grant whose issuer is
        not up yet goes over as revoked, so its holder asks again once the issuer is up. A
        `--sim`-only grant is not handed over at all outside `--sim`."""
        caps = _context.results.init("caps")
        spec = self._instance.spec
        for grant in spec.holds:
            if not grant.in_force(self._launcher._settings.sim):
                continue
            if grant.late and not self._launcher._up[grant.issuer].is_set():
                wrapped = self._launcher._not_yet(spec.name, grant.capability, grant.issuer)
            else:
                wrapped = await self._launcher._wrap_grant(spec.name, grant.capability)
            setattr(caps, grant.capability, wrapped)

    async def regrant(self, name: str, _context: Any, **_: Any) -> None:
        """A fresh wrapper for one granted capability, once its issuer is back."""
        sim = self._launcher._settings.sim
        held = {g.capability for g in self._instance.spec.holds if g.in_force(sim)}
        if name not in held:
            raise PermissionError(f"{self._instance.spec.name} holds no {name!r}")
        wrapped = await self._launcher._wrap_grant(self._instance.spec.name, str(name), wait=True)
        setattr(_context.results.init("caps"), str(name), wrapped)

    async def export(self, caps: Any, **_: Any) -> None:
        """Take the capabilities the service serves; anything outside its row is refused."""
        spec = self._instance.spec
        offered = {f for f in schema.CAPABILITY_INTERFACES if caps._has(f)}
        extra = offered - set(spec.serves)
        if extra:
            raise PermissionError(f"{spec.name} may not serve {sorted(extra)}")
        for name in offered:
            self._instance.exports[name] = getattr(caps, name)

    async def ready(self, **_: Any) -> None:
        """The service is up."""
        self._instance.ready.set()

    async def revocations(self, seen: int, _context: Any, **_: Any) -> None:
        """Wait until more of this service's grants are revoked than it has seen."""
        instance = self._instance
        async with instance.revoked_changed:
            await instance.revoked_changed.wait_for(lambda: len(instance.revoked_names) > seen)
            names = list(instance.revoked_names)
        _context.results.count = len(names)
        _context.results.names = names
