"""The public Modbus port: an asyncio TCP proxy in front of the internal pymodbus server.

Link faults (drop, blackhole, latency, truncated frames) live here because a real network does
these things between the PLC and the supervisor, not inside the PLC; so do answers of the wrong
length, which are easiest to make from the frame a correct server sent.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import struct
from collections.abc import Callable
from dataclasses import dataclass

from mockplc._faults import LinkFaults

_log = logging.getLogger("mockplc.proxy")
_CHUNK_BYTES = 4096
_MBAP_BYTES = 7  # transaction id, protocol id, length, unit id
_READ_HOLDING_REGISTERS = 3


def bend_read_answer(frame: bytes, variant: str) -> bytes:
    """A Modbus TCP read answer (FC3) made the wrong length, the frame kept well-formed.

    Anything that is not one whole FC3 answer (a write's answer, an exception response, two
    frames in one chunk) passes unchanged: the server answers one request at a time per
    connection, so an answer arrives whole in one chunk in practice.
    """
    if len(frame) < _MBAP_BYTES + 2 or frame[_MBAP_BYTES] != _READ_HOLDING_REGISTERS:
        return frame
    byte_count = frame[_MBAP_BYTES + 1]
    data = frame[_MBAP_BYTES + 2 :]
    if len(data) != byte_count:
        return frame
    claimed = None
    if variant == "short":
        data = data[:-2]
    elif variant == "long":
        data = data + b"\x00\x2a"
    elif variant == "odd":
        data = data + b"\x00"
    elif variant == "empty":
        data = b""
    elif variant == "lying":
        claimed = min(byte_count + 10, 0xFF)
    else:
        return frame
    pdu = bytes([_READ_HOLDING_REGISTERS, len(data) if claimed is None else claimed]) + data
    # The MBAP length counts the unit id and the PDU actually sent.
    header = frame[:4] + struct.pack(">H", 1 + len(pdu)) + frame[6:_MBAP_BYTES]
    return header + pdu


@dataclass(frozen=True, slots=True)
class ProxyStatistics:
    """Connection and byte counts of the fault proxy."""

    connections_open: int
    connections_total: int
    connections_reset: int
    bytes_to_plc: int
    bytes_to_clients: int
    bytes_swallowed: int


def _reset(writer: asyncio.StreamWriter) -> None:
    """Abort a connection with an RST, as a pulled link or a restarted PLC would."""
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    writer.transport.abort()


class FaultProxy:
    """Forwards Modbus TCP to the internal server, applying the link faults in force."""

    def __init__(
        self,
        *,
        listen_host: str,
        listen_port: int,
        upstream_host: str,
        upstream_port: int,
        link_faults: Callable[[], LinkFaults],
        modbus_frames: bool = True,
    ) -> None:
        self._listen_host = listen_host
        self._port = listen_port
        self._upstream = (upstream_host, upstream_port)
        self._link_faults = link_faults
        # Whether the bytes are Modbus TCP, so answers can be bent (not the OPC UA face's).
        self._modbus_frames = modbus_frames
        self._server: asyncio.Server | None = None
        self._connections: dict[asyncio.Task[None], tuple[asyncio.StreamWriter, ...]] = {}
        self._closed = False
        self._closing = asyncio.Event()
        self._connections_total = 0
        self._connections_reset = 0
        self._bytes = {"to_plc": 0, "to_clients": 0, "swallowed": 0}

    @property
    def port(self) -> int:
        """The bound public port (useful when 0 was asked for)."""
        return self._port

    @property
    def listening(self) -> bool:
        """Whether new connections are accepted."""
        return self._server is not None

    async def start(self) -> None:
        """Start listening on the public address."""
        await self._listen()

    async def _listen(self) -> None:
        self._server = await asyncio.start_server(self._handle, self._listen_host, self._port)
        self._port = self._server.sockets[0].getsockname()[1]

    async def drop_link(self) -> None:
        """Reset every client connection and refuse new ones until `restore_link`."""
        if self._server is not None:
            self._server.close()
            self._server = None
        self._reset_all()

    async def restore_link(self) -> None:
        """Accept connections again on the same port."""
        if self._server is None and not self._closed:
            await self._listen()

    def _reset_all(self) -> None:
        for writers in list(self._connections.values()):
            for writer in writers:
                _reset(writer)
            self._connections_reset += 1

    async def aclose(self) -> None:
        """Stop listening, reset every connection and wait for the handlers; safe to repeat."""
        self._closed = True
        self._closing.set()  # wakes pipes sleeping out an injected latency
        await self.drop_link()
        handlers = list(self._connections)
        if handlers:
            await asyncio.wait(handlers, timeout=1.0)

    def statistics(self) -> ProxyStatistics:
        """Connection and byte counts since start."""
        return ProxyStatistics(
            connections_open=len(self._connections),
            connections_total=self._connections_total,
            connections_reset=self._connections_reset,
            bytes_to_plc=self._bytes["to_plc"],
            bytes_to_clients=self._bytes["to_clients"],
            bytes_swallowed=self._bytes["swallowed"],
        )

    async def _handle(
        self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter
    ) -> None:
        if self._link_faults().link_down or self._closed:
            _reset(client_writer)
            return
        try:
            plc_reader, plc_writer = await asyncio.open_connection(*self._upstream)
        except OSError as err:
            _log.warning("upstream connect failed", extra={"fields": {"error": str(err)}})
            _reset(client_writer)
            return
        task = asyncio.current_task()
        assert task is not None  # a stream handler always runs in a task
        self._connections[task] = (client_writer, plc_writer)
        self._connections_total += 1
        try:
            async with asyncio.TaskGroup() as group:
                group.create_task(self._pipe(client_reader, plc_writer, to_client=False))
                group.create_task(self._pipe(plc_reader, client_writer, to_client=True))
        except* (ConnectionError, OSError):
            pass  # a reset connection is an expected end here
        finally:
            del self._connections[task]
            for writer in (client_writer, plc_writer):
                writer.close()

    async def _pipe(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, *, to_client: bool
    ) -> None:
        try:
            while data := await reader.read(_CHUNK_BYTES):
                faults = self._link_faults()
                if faults.blackhole:
                    # Both directions vanish, as on a dead switch port: requests never land.
                    self._bytes["swallowed"] += len(data)
                    continue
                if to_client:
                    if faults.latency_s:
                        with contextlib.suppress(TimeoutError):
                            await asyncio.wait_for(self._closing.wait(), faults.latency_s)
                        if self._closing.is_set():
                            return
                    if faults.wrong_length and self._modbus_frames:
                        data = bend_read_answer(data, faults.wrong_length)
                    if faults.cut_bytes:
                        self._bytes["swallowed"] += min(len(data), faults.cut_bytes)
                        data = data[: -faults.cut_bytes]
                    self._bytes["to_clients"] += len(data)
                else:
                    self._bytes["to_plc"] += len(data)
                if data:
                    writer.write(data)
                    await writer.drain()
        finally:
            # Closing our half ends the peer's read, so both pipes of a connection finish.
            writer.close()
