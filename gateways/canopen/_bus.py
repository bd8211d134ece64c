"""The CAN bus under the gateway: python-can's socketcand (or socketcan) bus in a canopen Network.

canopen and python-can are threads: one notifier thread reads the bus and calls listeners,
SDO transfers block. `CanBus` keeps that behind asyncio: every received frame is classified in
the notifier thread (`_frames.classify`, which cannot raise) and handed to the event loop with
`call_soon_threadsafe`; every SDO transfer runs in `asyncio.to_thread`, bounded by our own
timeout on top of canopen's. A bus that is not there (the mock not started, refused, dropped)
is retried with back-off and logged once per outage, never raised.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import socket
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import Any

import can
import can.interfaces.socketcand.socketcand as socketcand_module
import canopen
from canopen.objectdictionary import ObjectDictionary
from canopen.sdo.client import SdoClient
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from cell import Clock
from gateways.canopen._frames import FN_SDO_RX, FN_SDO_TX, BadFrame, Frame, Malformed, classify

_log = logging.getLogger(__name__)

RETRY_FIRST_S = 0.2
RETRY_MAX_S = 5.0
CONNECT_TIMEOUT_S = 1.0
WATCH_PERIOD_S = 0.1
# canopen's MAX_RETRIES counts attempts, and 0 loops forever on a silent node (see the notes).
SDO_ATTEMPTS = 1
# On top of canopen's own response timeout: the thread, the lock, a segmented transfer.
SDO_BOUND_SLACK_S = 0.5
NMT_START = 0x01

FrameSink = Callable[[Frame, int], None]
StateSink = Callable[[bool, str], None]


class BusDown(Exception):
    """The bus is not connected; nothing was sent."""


class SdoNoAnswer(TimeoutError):
    """The node did not answer an SDO request in time."""


class SdoRefused(Exception):
    """The node answered an SDO request with an abort code."""

    def __init__(self, abort_code: int, what: str) -> None:
        super().__init__(f"{what}: SDO abort 0x{abort_code:08X}")
        self.abort_code = abort_code


@dataclass(frozen=True, slots=True)
class BusConfig:
    """Where the bus is: python-can interface, channel and (socketcand) host and port."""

    interface: str
    channel: str
    host: str
    port: int

    @property
    def address(self) -> str:
        """The bus as people read it."""
        if self.interface == "socketcand":
            return f"socketcand://{self.host}:{self.port}/{self.channel}"
        return f"{self.interface}:{self.channel}"


class _FrameTap(can.Listener):
    """Sees every frame in the notifier thread and hands it, classified, to the event loop.

    Guarded throughout: an exception out of a listener stops python-can's notifier thread, and
    with it every frame, without a word."""

    def __init__(
        self, loop: asyncio.AbstractEventLoop, clock: Clock, nodes: frozenset[int], sink: FrameSink
    ) -> None:
        self._loop = loop
        self._clock = clock
        self._nodes = nodes
        self._sink = sink
        self.failures = 0

    def on_message_received(self, msg: can.Message) -> None:
        try:
            frame = classify(
                int(msg.arbitration_id),
                bytes(msg.data),
                self._nodes,
                extended=bool(msg.is_extended_id),
                remote=bool(msg.is_remote_frame),
                error=bool(msg.is_error_frame),
            )
            self._loop.call_soon_threadsafe(self._sink, frame, self._clock.monotonic_ns())
        except Exception:  # a closed loop at shutdown, a frame python-can built oddly
            self.failures += 1

    def stop(self) -> None:
        """Nothing to release."""


class _UnparseableCounter(logging.Handler):
    """python-can's socketcand bus drops a frame it cannot parse with a warning and nothing
    else; this turns those warnings into counted frames."""

    def __init__(self, loop: asyncio.AbstractEventLoop, clock: Clock, sink: FrameSink) -> None:
        super().__init__(logging.WARNING)
        self._loop = loop
        self._clock = clock
        self._sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if text.startswith(("Invalid Frame", "Bad data", "Incomplete message exceeds")):
                frame = BadFrame(Malformed.UNPARSEABLE, -1, text[:120])
                self._loop.call_soon_threadsafe(self._sink, frame, self._clock.monotonic_ns())
        except Exception:
            pass


def _tolerate_unparseable_frames() -> None:
    """Make python-can's socketcand bus drop a frame it cannot parse instead of dying on it.

    Its parser raises on a malformed `< frame ... >` element (a bad hex digit, a missing
    field), which stops the notifier thread, and the element stays in its buffer to raise
    again after a reconnect. Wrapped, such an element reads as "no frame": the bus logs it as
    an invalid frame (counted by `_UnparseableCounter`) and goes on. Idempotent."""
    module = socketcand_module
    original = module.convert_ascii_message_to_can_message
    if getattr(original, "_cell_tolerant", False):
        return

    def tolerant(ascii_msg: str) -> can.Message | None:
        try:
            return original(ascii_msg)
        except Exception:
            return None

    tolerant._cell_tolerant = True  # type: ignore[attr-defined]
    module.convert_ascii_message_to_can_message = tolerant  # type: ignore[assignment]  # (None too)


def _probe(host: str, port: int) -> None:
    """Fail fast when nothing listens: python-can's socketcand bus would retry for 10 s,
    logging every attempt, inside our connect thread."""
    with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
        pass


def _peer_closed(bus: can.BusABC) -> bool:
    """Whether the socketcand server closed the connection.

    python-can's socketcand bus reads a closed socket as "no frame" forever (its notifier
    spins and never raises), so the gateway looks at the socket itself: readable with nothing
    to read is the end of the stream."""
    sock = getattr(bus, "_SocketCanDaemonBus__socket", None)
    if not isinstance(sock, socket.socket):
        return False
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


class CanBus:
    """The connected bus, its SDO clients, and the supervision that keeps it connected."""

    def __init__(
        self,
        config: BusConfig,
        clock: Clock,
        nodes: Collection[int],
        *,
        sdo_timeout_s: float,
        on_frame: FrameSink,
        on_state: StateSink,
    ) -> None:
        self.config = config
        self._clock = clock
        self._nodes = frozenset(nodes)
        self._sdo_timeout_s = sdo_timeout_s
        self._on_frame = on_frame
        self._on_state = on_state
        self._network: canopen.Network | None = None
        self._sdo: dict[int, SdoClient] = {}
        # One transfer per node at a time: canopen's SdoClient has one response queue.
        self._sdo_locks = {node: asyncio.Lock() for node in self._nodes}
        self._tap: _FrameTap | None = None
        self.up = False
        self.connects = 0
        self.outages = 0
        self.sdo_calls = 0
        self.sdo_failures = 0
        self._outage_cause = ""

    # -- the connection ------------------------------------------------------------------

    async def run(self) -> None:
        """Connect, watch, and reconnect with back-off, until cancelled."""
        loop = asyncio.get_running_loop()
        _tolerate_unparseable_frames()
        counter = _UnparseableCounter(loop, self._clock, self._on_frame)
        # Its warnings are counted here, not logged: a babbling peer must not flood the log.
        socketcand_log = logging.getLogger("can.interfaces.socketcand")
        level, propagate = socketcand_log.level, socketcand_log.propagate
        socketcand_log.setLevel(logging.WARNING)
        socketcand_log.propagate = False
        socketcand_log.addHandler(counter)
        delay_s = RETRY_FIRST_S
        try:
            while True:
                try:
                    await asyncio.to_thread(self._connect, loop)
                except Exception as err:
                    self._down(f"cannot connect: {_said(err)}")
                    await self._clock.sleep(delay_s)
                    delay_s = min(delay_s * 2, RETRY_MAX_S)
                    continue
                delay_s = RETRY_FIRST_S
                self._up()
                cause = await self._watch()
                self._down(cause)
                await asyncio.to_thread(self._disconnect)
                await self._clock.sleep(delay_s)
        finally:
            socketcand_log.removeHandler(counter)
            socketcand_log.setLevel(level)
            socketcand_log.propagate = propagate
            self.up = False
            await asyncio.to_thread(self._disconnect)

    def _connect(self, loop: asyncio.AbstractEventLoop) -> None:
        config = self.config
        if config.interface == "socketcand":
            _probe(config.host, config.port)
            bus = can.Bus(
                interface="socketcand",
                host=config.host,
                port=config.port,
                channel=config.channel,
                tcp_tune=True,
            )
        else:
            bus = can.Bus(interface=config.interface, channel=config.channel)
        network = canopen.Network(bus)
        tap = _FrameTap(loop, self._clock, self._nodes, self._on_frame)
        network.listeners.append(tap)  # type: ignore[arg-type]  # canopen types it narrowly
        sdo: dict[int, SdoClient] = {}
        for node in self._nodes:
            client = SdoClient(FN_SDO_RX + node, FN_SDO_TX + node, ObjectDictionary())  # type: ignore[no-untyped-call]
            client.RESPONSE_TIMEOUT = self._sdo_timeout_s
            client.MAX_RETRIES = SDO_ATTEMPTS
            client.network = network
            network.subscribe(FN_SDO_TX + node, client.on_response)
            sdo[node] = client
        network.connect()
        self._network, self._sdo, self._tap = network, sdo, tap

    def _disconnect(self) -> None:
        network, self._network = self._network, None
        self._sdo = {}
        if network is None:
            return
        with contextlib.suppress(Exception):
            network.disconnect()

    async def _watch(self) -> str:
        """Wait until the connection is gone; say why."""
        while True:
            await self._clock.sleep(WATCH_PERIOD_S)
            network = self._network
            if network is None:
                return "disconnected"
            notifier = network.notifier
            if notifier is not None and notifier.exception is not None:
                return f"receive failed: {_said(notifier.exception)}"
            if network.bus is not None and _peer_closed(network.bus):
                return "the socketcand server closed the connection"

    def _up(self) -> None:
        self.up = True
        self.connects += 1
        if self._outage_cause:
            _log.info("CAN bus %s connected again", self.config.address)
        else:
            _log.info("CAN bus %s connected", self.config.address)
        self._outage_cause = ""
        self._on_state(True, "")

    def _down(self, cause: str) -> None:
        was_up = self.up
        self.up = False
        if not self._outage_cause:
            self.outages += 1
            _log.warning(
                "CAN bus %s down: %s; retrying with back-off up to %.0f s",
                self.config.address,
                cause,
                RETRY_MAX_S,
                extra={"can_bus": self.config.address},
            )
        self._outage_cause = cause
        if was_up or self.outages == 1:
            self._on_state(False, f"CAN bus down: {cause}")

    # -- traffic -------------------------------------------------------------------------

    async def nmt(self, command: int, node_id: int) -> None:
        """Send one NMT command to a node (start: 0x01)."""
        network = self._require()
        data = bytes((command, node_id))
        await asyncio.wait_for(
            asyncio.to_thread(network.send_message, 0x000, data), CONNECT_TIMEOUT_S
        )

    async def upload(self, node_id: int, index: int, subindex: int = 0) -> bytes:
        """Read one object from a node by SDO."""
        return await self._sdo_call(
            node_id, f"read 0x{index:04X}:{subindex}", "up", index, subindex
        )

    async def download(self, node_id: int, index: int, subindex: int, data: bytes) -> None:
        """Write one object to a node by SDO (the node confirms it)."""
        what = f"write 0x{index:04X}:{subindex}"
        await self._sdo_call(node_id, what, "down", index, subindex, data)

    async def _sdo_call(
        self, node_id: int, what: str, direction: str, index: int, sub: int, data: bytes = b""
    ) -> bytes:
        self._require()
        client = self._sdo.get(node_id)
        if client is None:
            raise BusDown(f"node {node_id} is not on this bus")
        bound_s = self._sdo_timeout_s * (SDO_ATTEMPTS + 1) + SDO_BOUND_SLACK_S
        self.sdo_calls += 1
        async with self._sdo_locks[node_id]:
            try:
                if direction == "up":
                    call: Any = asyncio.to_thread(client.upload, index, sub)
                else:
                    call = asyncio.to_thread(client.download, index, sub, data)
                result = await asyncio.wait_for(call, bound_s)
            except SdoAbortedError as err:
                self.sdo_failures += 1
                raise SdoRefused(int(err.code), f"node {node_id} {what}") from err
            except (SdoCommunicationError, TimeoutError) as err:
                self.sdo_failures += 1
                raise SdoNoAnswer(f"node {node_id} {what}: no SDO answer") from err
            except (OSError, can.CanError) as err:
                self.sdo_failures += 1
                raise BusDown(f"node {node_id} {what}: {_said(err)}") from err
        return bytes(result) if result is not None else b""

    def _require(self) -> canopen.Network:
        network = self._network
        if network is None or not self.up:
            raise BusDown(f"the CAN bus {self.config.address} is not connected")
        return network

    @property
    def tap_failures(self) -> int:
        """Frames the notifier thread could not hand over (should stay 0)."""
        return self._tap.failures if self._tap is not None else 0


def _said(err: BaseException) -> str:
    text = str(err) or type(err).__name__
    if isinstance(err, OSError) and err.errno == errno.ECONNREFUSED:
        text = "connection refused"
    return text[:200]
