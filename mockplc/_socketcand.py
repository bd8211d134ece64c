"""A socketcand-protocol server (linux-can/socketcand, doc/protocol.md) over the mock's CAN bus.

It carries the mock's process-local virtual bus to other processes, as python-can's
`socketcand` interface expects: `< hi >`, `< open BUS >` → `< ok >`, `< rawmode >` → `< ok >`,
then `< frame ID SECS.USECS DATA >` to the client and `< send ID LEN B0 B1 ... >` from it. A frame
a client sends goes to the drives and to every other client in raw mode, never back to its
sender, as on a real bus. Only raw mode is served (no BCM jobs, no ISO-TP).

Hostile clients cost the server nothing lasting: a command longer than `max_command_bytes` or a
client whose unread frames pass `send_buffer_bytes` is dropped (logged once), garbage between
commands is skipped, and at most `max_clients` are served at once.
"""

from __future__ import annotations

import asyncio
import enum
import logging
import socket
import time
from dataclasses import dataclass

import can

_log = logging.getLogger("mockplc.socketcand")
DEFAULT_CAN_PORT = 29536
DEFAULT_BUS_NAME = "can0"
_MAX_COMMAND_BYTES = 4096
_SEND_BUFFER_BYTES = 64 * 1024
_MAX_CLIENTS = 16
# python-can's client reads the `< ok >` of rawmode with one recv() and wants nothing else in
# it: the frames of the first moment after it are held back and sent together after it.
_RAW_SETTLE_S = 0.1


class _Mode(enum.Enum):
    NO_BUS = enum.auto()
    BCM = enum.auto()
    RAW = enum.auto()


@dataclass
class SocketcandStatistics:
    """Counters for diagnostics and tests."""

    clients_open: int = 0
    clients_total: int = 0
    clients_refused: int = 0
    clients_dropped: int = 0
    frames_to_clients: int = 0
    frames_from_clients: int = 0
    malformed_commands: int = 0


def format_frame(message: can.Message) -> bytes:
    """A bus frame as socketcand sends it in raw mode."""
    if message.is_extended_id:
        can_id = f"{message.arbitration_id & 0x1FFFFFFF:08X}"
    else:
        can_id = f"{message.arbitration_id & 0x7FF:03X}"
    secs, usecs = divmod(round(message.timestamp * 1_000_000), 1_000_000)
    return f"< frame {can_id} {secs}.{usecs:06d} {bytes(message.data).hex().upper()} >".encode()


def parse_send(words: list[str]) -> can.Message | None:
    """`send ID LEN B...` as a frame, None if malformed (socketcand ignores those too)."""
    if len(words) < 3:
        return None
    try:
        can_id, length = int(words[1], 16), int(words[2], 16)
        data = bytes(int(word, 16) for word in words[3:])
    except ValueError:
        return None
    extended = len(words[1]) == 8
    if not 0 <= length <= 8 or len(data) != length or any(len(w) > 2 for w in words[3:]):
        return None
    if can_id < 0 or can_id > (0x1FFFFFFF if extended else 0x7FF):
        return None
    return can.Message(
        arbitration_id=can_id, data=data, is_extended_id=extended, timestamp=time.time()
    )


class _Client:
    def __init__(self, writer: asyncio.StreamWriter, peer: str) -> None:
        self.writer = writer
        self.peer = peer
        self.mode = _Mode.NO_BUS
        self.malformed_logged = False
        # Frames held back just after rawmode's `< ok >` (see _RAW_SETTLE_S), with their size.
        self.held: list[bytes] | None = None
        self.held_bytes = 0

    def write(self, line: bytes) -> bool:
        """Queue a line; False when the client has stopped reading and must go."""
        if self.writer.is_closing():
            return False
        if self.held is not None:
            self.held.append(line)
            self.held_bytes += len(line)
            return self.held_bytes <= _SEND_BUFFER_BYTES
        if self.writer.transport.get_write_buffer_size() > _SEND_BUFFER_BYTES:
            return False
        self.writer.write(line)
        return True

    def release(self) -> None:
        """Send the frames held back, and every frame from now on as it comes."""
        held, self.held, self.held_bytes = self.held or [], None, 0
        if held and not self.writer.is_closing():
            self.writer.write(b"".join(held))


class SocketcandServer:
    """Serves one CAN bus (a python-can virtual channel) by the socketcand protocol."""

    def __init__(self, host: str, port: int, bus_name: str, channel: str) -> None:
        self._host = host
        self._port = port
        self._bus_name = bus_name
        self._channel = channel
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._server: asyncio.Server | None = None
        self._clients: set[_Client] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._stats = SocketcandStatistics()

    @property
    def address(self) -> tuple[str, int]:
        """(host, bound port)."""
        if self._server is None:
            raise RuntimeError("the socketcand server is not running")
        port = self._server.sockets[0].getsockname()[1]
        return self._host, int(port)

    @property
    def bus_name(self) -> str:
        """The bus name a client opens."""
        return self._bus_name

    def statistics(self) -> SocketcandStatistics:
        """A copy of the counters."""
        return SocketcandStatistics(**{**self._stats.__dict__, "clients_open": len(self._clients)})

    async def start(self) -> None:
        """Join the virtual bus and listen on host:port (0: any free port)."""
        loop = asyncio.get_running_loop()
        self._bus = can.Bus(interface="virtual", channel=self._channel)
        self._notifier = can.Notifier(self._bus, [self._from_bus], timeout=0.02, loop=loop)
        self._server = await asyncio.start_server(
            self._serve, self._host, self._port, reuse_address=True
        )

    async def aclose(self) -> None:
        """Drop every client, stop listening and leave the bus; safe to call twice."""
        if self._server is not None:
            self._server.close()
            self._server = None
        for client in list(self._clients):
            client.writer.transport.abort()
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=1.0)
        if self._notifier is not None:
            notifier, self._notifier = self._notifier, None
            await asyncio.to_thread(notifier.stop, 1.0)
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    # -- the bus -----------------------------------------------------------------------------

    def _from_bus(self, message: can.Message) -> None:
        # On the event loop (the notifier was given it): fan a drive's frame out to clients.
        if message.is_error_frame or message.is_remote_frame:
            return
        self._broadcast(format_frame(message), sender=None)

    def _broadcast(self, line: bytes, sender: _Client | None) -> None:
        for client in list(self._clients):
            if client is sender or client.mode is not _Mode.RAW:
                continue
            if client.write(line):
                self._stats.frames_to_clients += 1
            else:
                self._drop(client, "it does not read its frames (send buffer full)")

    def _drop(self, client: _Client, why: str) -> None:
        if client in self._clients:
            self._clients.discard(client)
            self._stats.clients_dropped += 1
            fields = {"peer": client.peer, "why": why}
            _log.warning("socketcand client dropped", extra={"fields": fields})
        client.writer.transport.abort()

    # -- one client --------------------------------------------------------------------------

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        peer = str(writer.get_extra_info("peername"))
        if len(self._clients) >= _MAX_CLIENTS:
            self._stats.clients_refused += 1
            writer.write(b"< error too many clients >")
            writer.close()
            return
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            # A fixed kernel buffer (no autotuning to megabytes): a client that stops reading
            # reaches the drop limit after a bounded backlog.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SEND_BUFFER_BYTES)
        client = _Client(writer, peer)
        self._clients.add(client)
        self._tasks.add(task)
        self._stats.clients_total += 1
        try:
            client.write(b"< hi >")
            await self._commands(reader, client)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        except Exception:
            # A client must never take the server down, whatever it sent.
            _log.exception("socketcand client failed", extra={"fields": {"peer": peer}})
        finally:
            self._clients.discard(client)
            self._tasks.discard(task)
            writer.close()

    async def _commands(self, reader: asyncio.StreamReader, client: _Client) -> None:
        buffer = b""
        while client in self._clients:
            chunk = await reader.read(4096)
            if not chunk:
                return
            buffer += chunk
            while True:
                start = buffer.find(b"<")
                if start < 0:
                    buffer = b""  # garbage outside any command
                    break
                end = buffer.find(b">", start)
                if end < 0:
                    buffer = buffer[start:]
                    break
                command, buffer = buffer[start + 1 : end], buffer[end + 1 :]
                if len(command) > _MAX_COMMAND_BYTES:
                    self._drop(client, "command too long")
                    return
                if not await self._command(client, command.decode("ascii", "replace").split()):
                    return
            if len(buffer) > _MAX_COMMAND_BYTES:
                client.write(b"< error command too long >")
                self._drop(client, "command too long")
                return

    async def _command(self, client: _Client, words: list[str]) -> bool:
        """Act on one command; False when the connection is to end."""
        verb = words[0] if words else ""
        if verb == "echo":
            client.write(b"< echo >")
            return True
        if client.mode is _Mode.NO_BUS:
            if verb != "open" or len(words) != 2:
                return self._error(client, "unknown command")
            if words[1] != self._bus_name:
                client.write(b"< error could not open bus >")
                await client.writer.drain()
                return False  # socketcand ends the connection on a refused open
            client.mode = _Mode.BCM
            client.write(b"< ok >")
            return True
        if verb == "rawmode":
            client.write(b"< ok >")
            await client.writer.drain()
            client.held = []
            client.mode = _Mode.RAW
            await asyncio.sleep(_RAW_SETTLE_S)
            client.release()
            return True
        if verb == "bcmmode":
            client.mode = _Mode.BCM
            client.write(b"< ok >")
            return True
        if verb == "send":
            message = parse_send(words)
            if message is None:
                self._malformed(client)
                return True
            self._stats.frames_from_clients += 1
            if self._bus is not None:
                self._bus.send(message)
            self._broadcast(format_frame(message), sender=client)
            return True
        return self._error(client, "unknown command")

    def _error(self, client: _Client, text: str) -> bool:
        self._malformed(client)
        client.write(f"< error {text} >".encode())
        return True

    def _malformed(self, client: _Client) -> None:
        self._stats.malformed_commands += 1
        if not client.malformed_logged:
            client.malformed_logged = True
            fields = {"peer": client.peer}
            _log.info("socketcand client sent a malformed command", extra={"fields": fields})
