"""The Modbus TCP link to the cell PLC: one connection, one request at a time, own reconnect.

This is the only module that imports pymodbus, and `_request` is the only place its errors are
translated into the gateway's error hierarchy.
"""

from __future__ import annotations

import asyncio
import logging
import struct
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException, ModbusIOException

from cell import Clock
from gateways.plc._errors import (
    PlcError,
    PlcExceptionResponse,
    PlcImageError,
    PlcLinkError,
    PlcTimeoutError,
)
from gateways.plc._lifecycle import LinkHealth, ReconnectingLink
from gateways.plc._lifecycle import LinkStatistics as LinkStatistics  # re-exported for the package
from gateways.plc._registers import MAP_VERSION, STATUS_BLOCK, U16_MASK, UNIT_ID

_log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 0.3
DEFAULT_RECONNECT_DELAY_S = 0.1
DEFAULT_RECONNECT_DELAY_MAX_S = 2.0
# FC16 carries at most 123 registers, FC3 at most 125 (Modbus spec §6.3, §6.12).
_MAX_WRITE_COUNT = 123
_MAX_READ_COUNT = 125
_MBAP_BYTES = 7  # transaction id, protocol id, length, unit id
_READ_HOLDING_REGISTERS = 3


def read_answer_problem(packet: bytes) -> str:
    """What is wrong with a whole FC3 answer's byte count, or "" (also for anything else).

    pymodbus reads registers two bytes at a time up to the byte count and drops an odd last
    byte, so an answer of 40 and a half registers would pass as 40: a frame whose byte count
    is odd, or is not what the frame carries, is not believed.
    """
    if len(packet) < _MBAP_BYTES + 2 or packet[_MBAP_BYTES] != _READ_HOLDING_REGISTERS:
        return ""
    (length,) = struct.unpack(">H", packet[4:6])
    if len(packet) < 6 + length:
        return ""  # not all here yet
    byte_count, carried = packet[_MBAP_BYTES + 1], length - 3
    if byte_count % 2 or byte_count != carried:
        return f"a read answer with byte count {byte_count} carrying {carried} bytes"
    return ""


class PlcLink(Protocol):
    """What the poller and the command executor need from a PLC connection."""

    @property
    def is_up(self) -> bool:
        """Whether the connection currently works."""
        ...

    @property
    def reconnects(self) -> int:
        """How many times the connection has been re-established after a break."""
        ...

    async def read_status_block(self) -> tuple[int, ...]:
        """Read the whole status block (registers 0..39) in one request."""
        ...

    async def read_back(self, address: int, count: int) -> tuple[int, ...]:
        """Read `count` holding registers from `address` in one request."""
        ...

    async def write_block(self, address: int, values: Sequence[int]) -> None:
        """Write `values` from `address` in one FC16 request."""
        ...

    async def write_urgent(self, address: int, values: Sequence[int]) -> None:
        """Write like `write_block`, but never queued behind a poll or another request."""
        ...


# A stop lane that broke is tried again this often while the main connection is up.
URGENT_RECONNECT_S = 1.0


class ModbusPlcLink(ReconnectingLink):
    """An async context manager owning the one Modbus TCP connection to the PLC.

    A request never waits for a reconnect: while the link is down every call raises
    `PlcLinkError` at once, and a background task reconnects with exponential back-off.
    A timeout counts as a break too, because a fresh connection is the only sure way to drop a
    late reply that would otherwise answer the next request. The break is logged once (warning,
    with the cause) and the recovery once (info, with the outage duration).

    Stops have a lane of their own: a second connection, so a stop written while a poll waits
    on a slow PLC reaches it at once instead of queueing behind that poll (Modbus TCP answers
    one request at a time per connection; PLCs take several connections). When the lane is not
    connected a stop goes over the main connection.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        clock: Clock,
        device_id: int = UNIT_ID,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        reconnect_delay_s: float = DEFAULT_RECONNECT_DELAY_S,
        reconnect_delay_max_s: float = DEFAULT_RECONNECT_DELAY_MAX_S,
    ) -> None:
        if timeout_s <= 0 or reconnect_delay_s <= 0 or reconnect_delay_max_s < reconnect_delay_s:
            raise ValueError("timeout and reconnect delays must be positive, max >= min")
        super().__init__(
            LinkHealth(
                f"modbus://{host}:{port}",
                clock=clock,
                log=_log,
                reconnect_delay_s=reconnect_delay_s,
                reconnect_delay_max_s=reconnect_delay_max_s,
            )
        )
        self._host = host
        self._port = port
        self._clock = clock
        self._device_id = device_id
        self._timeout_s = timeout_s
        self._reconnect_delay_s = reconnect_delay_s
        self._reconnect_delay_max_s = reconnect_delay_max_s
        self._client: Any = None
        self._lock = asyncio.Lock()
        self._urgent: Any = None
        self._urgent_lock = asyncio.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._outer_handler: Any = None
        # What was wrong with the last answer's frame, "" when nothing (see `_check_packet`).
        self._frame_problem = ""

    async def _start(self) -> None:
        self._catch_frame_errors()
        self._health.starting()
        if await self._connect():
            _log.info("PLC link %s connected", self.address, extra={"plc": self.address})
        else:
            # Not fatal: a gateway that starts before its PLC keeps trying in the background.
            self._health.down_at_start()
        self._spawn(self._health.keep_connected(self._connect), name="plc-link-reconnect")
        self._spawn(self._keep_urgent_lane(), name="plc-link-stop-lane")

    async def _release(self) -> None:
        self._drop_client()
        self._drop_urgent()
        if self._loop is not None:
            self._loop.set_exception_handler(self._outer_handler)
            self._loop = None

    # pymodbus decodes an answer inside asyncio's transport callback, so an answer that does
    # not decode (a byte count that lies, say) raises there: asyncio closes the connection and
    # logs the exception with a traceback through the loop's handler. That is the PLC's
    # fault and this link's business: it is taken here as the link's break, logged once with
    # its cause; anything else goes on to the handler that was there before.
    def _catch_frame_errors(self) -> None:
        loop = asyncio.get_running_loop()
        self._loop, self._outer_handler = loop, loop.get_exception_handler()
        loop.set_exception_handler(self._on_loop_error)

    def _on_loop_error(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        error, protocol = context.get("exception"), context.get("protocol")
        if isinstance(error, ModbusException) and protocol is not None:
            if self._client is not None and protocol is self._client.ctx:
                self._mark_broken(f"an answer from the PLC does not decode ({error})")
                return
            if self._urgent is not None and protocol is self._urgent.ctx:
                _log.warning("PLC stop lane: an answer does not decode (%s); reconnecting", error)
                self._drop_urgent()
                return
        if self._outer_handler is not None:
            self._outer_handler(loop, context)
        else:
            loop.default_exception_handler(context)

    async def read_status_block(self) -> tuple[int, ...]:
        """Read the whole status block (registers 0..39) in one FC3 request."""
        return await self.read_back(STATUS_BLOCK.start, STATUS_BLOCK.count)

    async def read_back(self, address: int, count: int) -> tuple[int, ...]:
        """Read `count` holding registers from `address` in one FC3 request."""
        return await self._read(address, count, probe=False)

    async def _read(self, address: int, count: int, *, probe: bool) -> tuple[int, ...]:
        if not 0 < count <= _MAX_READ_COUNT or not 0 <= address <= U16_MASK - count + 1:
            raise ValueError(f"cannot read {count} registers at {address}")
        device_id = self._device_id

        def call(client: Any) -> Any:
            return client.read_holding_registers(address, count=count, device_id=device_id)

        self._frame_problem = ""
        response = await self._request(f"read of {count} registers at {address}", call, probe)
        if self._frame_problem:
            # Nothing of a malformed frame is evidence: judged as an image of no registers.
            raise PlcImageError(
                f"read of {count} registers at {address}: {self._frame_problem}", ()
            )
        registers = tuple(int(value) for value in response.registers)
        if len(registers) != count:
            raise PlcImageError(
                f"asked for {count} registers at {address}, the PLC returned {len(registers)}",
                registers,
            )
        return registers

    async def write_block(self, address: int, values: Sequence[int]) -> None:
        """Write `values` from `address` in one FC16 request."""
        words = [int(value) for value in values]
        if not 0 < len(words) <= _MAX_WRITE_COUNT or not 0 <= address <= U16_MASK - len(words) + 1:
            raise ValueError(f"cannot write {len(words)} registers at {address}")
        if any(not 0 <= word <= U16_MASK for word in words):
            raise ValueError(f"register values must be 16-bit unsigned: {words}")
        device_id = self._device_id

        def call(client: Any) -> Any:
            return client.write_registers(address, words, device_id=device_id)

        await self._request(f"write of {len(words)} registers at {address}", call, False)

    async def write_urgent(self, address: int, values: Sequence[int]) -> None:
        """Write `values` on the stop lane; over the main connection when the lane is down.

        A write the lane could not confirm is sent again on the main connection: the values
        carry their own CMD_SEQ, and the PLC acts on a change of it, so a second copy of the
        same write cannot run the command twice.
        """
        client = self._urgent
        if client is None or not client.connected or not self._health.is_up:
            await self.write_block(address, values)
            return
        words = [int(value) for value in values]
        device_id = self._device_id
        try:
            async with self._urgent_lock:
                response = await client.write_registers(address, words, device_id=device_id)
        except (ModbusException, OSError, TimeoutError) as err:
            _log.warning("PLC stop lane failed (%s); writing on the main connection", err)
            self._drop_urgent()
            await self.write_block(address, values)
            return
        if response.isError():
            exception_code = int(getattr(response, "exception_code", 0))
            raise PlcExceptionResponse(
                f"write of {len(words)} registers at {address}: the PLC answered with Modbus "
                f"exception {exception_code}",
                function_code=int(getattr(response, "function_code", 0)),
                exception_code=exception_code,
            )

    async def _keep_urgent_lane(self) -> None:
        while not self._closed:
            if self._health.is_up and (self._urgent is None or not self._urgent.connected):
                await self._connect_urgent()
            await self._clock.sleep(URGENT_RECONNECT_S)

    async def _connect_urgent(self) -> None:
        self._drop_urgent()
        client = AsyncModbusTcpClient(
            self._host,
            port=self._port,
            timeout=self._timeout_s,
            retries=0,
            reconnect_delay=self._reconnect_delay_s,
            reconnect_delay_max=self._reconnect_delay_max_s,
        )
        try:
            connected = bool(await client.connect())
        except (ModbusException, OSError):
            connected = False
        if connected:
            self._urgent = client
        else:
            client.close()

    def _drop_urgent(self) -> None:
        client, self._urgent = self._urgent, None
        if client is not None:
            client.close()

    async def _request(self, what: str, call: Callable[[Any], Any], probe: bool) -> Any:
        """Run one request; the one place pymodbus errors become gateway errors.

        `probe` is the reconnect's proving read, the only request allowed while the link is down.
        """
        async with self._lock:
            usable = self._health.is_up or probe
            if not usable or self._client is None or not self._client.connected:
                if self._health.is_up:
                    self._mark_broken("the PLC closed the connection")
                raise PlcLinkError(self._health.down_text())
            self._health.counted_request()
            try:
                response = await call(self._client)
            except ModbusIOException as err:
                # pymodbus raises this when no answer came within the timeout (retries=0), or
                # when an answer belongs to another request; either way the stream is suspect.
                error: PlcLinkError = PlcTimeoutError(f"{what}: no valid answer ({err})")
                self._mark_broken(str(error))
                raise error from err
            except (ModbusException, OSError) as err:
                error = PlcLinkError(f"{what}: {err}")
                self._mark_broken(str(error))
                raise error from err
            except TimeoutError as err:
                error = PlcTimeoutError(f"{what}: timed out")
                self._mark_broken(str(error))
                raise error from err
            if response.isError():
                self._health.counted_failure()
                exception_code = int(getattr(response, "exception_code", 0))
                function_code = int(getattr(response, "function_code", 0))
                refusal = PlcExceptionResponse(
                    f"{what}: the PLC answered with Modbus exception {exception_code}",
                    function_code=function_code,
                    exception_code=exception_code,
                )
                raise refusal
            return response

    def _mark_broken(self, cause: str) -> None:
        if self._health.broke(cause):
            self._drop_client()

    def _on_transport(self, client: Any, connected: bool) -> None:
        # pymodbus reports a connection closed by the peer here; act only for the live client.
        if not connected and client is self._client and self._health.is_up:
            self._mark_broken("the PLC closed the connection")

    def _drop_client(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            # close() also cancels pymodbus' own background reconnect: this link owns reconnects.
            client.close()

    async def _connect(self) -> bool:
        """One connection attempt, proven by a read; True when the link is up."""
        self._drop_client()
        client: Any = None

        def on_transport(connected: bool) -> None:
            self._on_transport(client, connected)

        def check_packet(sending: bool, packet: bytes) -> bytes:
            if not sending and client is self._client:
                self._frame_problem = read_answer_problem(packet) or self._frame_problem
            return packet

        client = AsyncModbusTcpClient(
            self._host,
            port=self._port,
            timeout=self._timeout_s,
            retries=0,
            reconnect_delay=self._reconnect_delay_s,
            reconnect_delay_max=self._reconnect_delay_max_s,
            trace_connect=on_transport,
            trace_packet=check_packet,
        )
        self._client = client
        failure = "cannot connect: connection refused or timed out"
        try:
            connected = bool(await client.connect())
        except (ModbusException, OSError) as err:
            connected = False
            failure = f"cannot connect: {err}"
        if not connected:
            self._health.attempt_failed(failure)
            self._drop_client()
            return False
        # A socket that accepts but never answers is not a link: prove it with one small read,
        # so a blackholed PLC does not log "recovered" and "down" on every attempt.
        # An exception response proves the PLC answers, so only a link error fails the probe.
        try:
            await self._read(MAP_VERSION.address, 1, probe=True)
        except PlcLinkError as err:
            # Not counted again: a proving read that went out counted its own failure.
            cause = f"connected, but the PLC does not answer: {err}"
            self._health.attempt_failed(cause, count_failure=False)
            self._drop_client()
            return False
        except PlcError:
            pass
        self._health.connected()
        return True
