"""A socketcand peer that sends what the protocol does not allow: the gateway counts it and
stays connected. The peer is written here from the protocol text (linux-can/socketcand
doc/protocol.md), as an attacker or a broken bridge would be, not as the mock."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator

import pytest

from gateways.canopen import BusConfig, Malformed
from tests.gateways.canopen.conftest import eventually, run_gateway

pytestmark = [pytest.mark.timeout(60), pytest.mark.usefixtures("quiet_can_logs")]

GARBAGE = (
    b"< frame 7G2 1.000000 05 >",  # not a hex identifier
    b"< frame 702 >",  # no time, no data
    b"< frame 703 1.000000 0Z >",  # not hex data
    b"< bogus words here >",  # no such element
)


@contextlib.asynccontextmanager
async def hostile_peer() -> AsyncIterator[tuple[str, int]]:
    """A socketcand server whose raw mode sends heartbeats of nodes 2 and 3 between garbage."""

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            writer.write(b"< hi >")
            await writer.drain()
            await reader.readuntil(b">")  # < open can0 >
            writer.write(b"< ok >")
            await writer.drain()
            await reader.readuntil(b">")  # < rawmode >
            writer.write(b"< ok >")
            await writer.drain()
            await asyncio.sleep(0.2)
            while True:
                now = f"{time.time():.6f}".encode()
                for node in (2, 3):
                    writer.write(b"< frame 70%d %s 05 >" % (node, now))
                for element in GARBAGE:
                    writer.write(element)
                await writer.drain()
                await asyncio.sleep(0.05)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        finally:
            writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    try:
        yield "127.0.0.1", int(server.sockets[0].getsockname()[1])
    finally:
        server.close()


async def test_unparseable_elements_are_counted_and_the_bus_stays_up() -> None:
    async with hostile_peer() as (host, port):
        config = BusConfig("socketcand", "can0", host, port)
        async with run_gateway(
            config,
        ) as gateway:
            supervisor = gateway.supervisor

            def counted() -> object:
                counts = {c.kind: c.count for c in supervisor.statistics().malformed}
                return counts.get(Malformed.UNPARSEABLE, 0) >= 40

            await eventually(counted, timeout_s=5, what="unparseable elements counted")
            stats = supervisor.statistics()
            assert stats.bus_up and stats.connects == 1 and stats.outages == 0
            assert stats.heartbeats >= 10 and stats.tap_failures == 0
            # Heard (fresh heartbeats) but not identified: no SDO answers from this peer.
            for drive in supervisor.board.drives:
                assert drive.heartbeat_fresh and not drive.present
