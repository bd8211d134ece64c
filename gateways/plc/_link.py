"""The Modbus TCP link to the cell PLC: one connection, one request at a time, own reconnect.

This is the only module that imports pymodbus, and `_request` is the only place its errors are
translated into the gateway's error hierarchy.
"""

from __future__ import annotations

import asyncio
import logging
import types
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, Self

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
from gateways.plc._registers import MAP_VERSION, STATUS_BLOCK, U16_MASK, UNIT_ID

_log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 0.3
DEFAULT_RECONNECT_DELAY_S = 0.1
DEFAULT_RECONNECT_DELAY_MAX_S = 2.0
# FC16 carries at most 123 registers, FC3 at most 125 (Modbus spec §6.3, §6.12).
_MAX_WRITE_COUNT = 123
_MAX_READ_COUNT = 125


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


@dataclass(frozen=True, slots=True)
class LinkStatistics:
    """Counters of a PLC link, for diagnostics."""

    up: bool
    requests: int
    failures: int
    connects: int
    reconnects: int
    down_since_ns: int
    last_outage_ms: int
    last_cause: str


class ModbusPlcLink:
    """An async context manager owning the one Modbus TCP connection to the PLC.

    A request never waits for a reconnect: while the link is down every call raises
    `PlcLinkError` at once, and a background task reconnects with exponential back-off.
    A timeout counts as a break too, because a fresh connection is the only sure way to drop a
    late reply that would otherwise answer the next request. The break is logged once (warning,
    with the cause) and the recovery once (info, with the outage duration).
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
        self._host = host
        self._port = port
        self._clock = clock
        self._device_id = device_id
        self._timeout_s = timeout_s
        self._reconnect_delay_s = reconnect_delay_s
        self._reconnect_delay_max_s = reconnect_delay_max_s
        self._client: Any = None
        self._lock = asyncio.Lock()
        self._up = False
        self._broken = asyncio.Event()
        self._down_since_ns = 0
        self._cause = ""
        self._requests = 0
        self._failures = 0
        self._connects = 0
        self._reconnects = 0
        self._last_outage_ms = 0
        self._tasks: asyncio.TaskGroup | None = None
        self._keeper: asyncio.Task[None] | None = None
        self._closed = False

    @property
    def address(self) -> str:
        """The link as a URL, for logs and the snapshot's `source`."""
        return f"modbus://{self._host}:{self._port}"

    @property
    def is_up(self) -> bool:
        """Whether the connection currently works."""
        return self._up

    @property
    def reconnects(self) -> int:
        """How many times the connection has been re-established after a break."""
        return self._reconnects

    def statistics(self) -> LinkStatistics:
        """Counters for the console and /metrics."""
        return LinkStatistics(
            up=self._up,
            requests=self._requests,
            failures=self._failures,
            connects=self._connects,
            reconnects=self._reconnects,
            down_since_ns=0 if self._up else self._down_since_ns,
            last_outage_ms=self._last_outage_ms,
            last_cause=self._cause,
        )

    async def __aenter__(self) -> Self:
        if self._tasks is not None:
            raise RuntimeError("a ModbusPlcLink can be entered only once")
        self._tasks = asyncio.TaskGroup()
        await self._tasks.__aenter__()
        self._down_since_ns = self._clock.monotonic_ns()
        try:
            connected = await self._connect()
        except BaseException:
            self._closed = True
            self._drop_client()
            await self._tasks.__aexit__(None, None, None)
            raise
        if connected:
            _log.info("PLC link %s connected", self.address, extra={"plc": self.address})
        else:
            # Not fatal: a gateway that starts before its PLC keeps trying in the background.
            _log.warning(
                "PLC link %s down: %s", self.address, self._cause, extra={"plc": self.address}
            )
            self._broken.set()
        self._keeper = self._tasks.create_task(self._keep_connected(), name="plc-link-reconnect")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: types.TracebackType | None,
    ) -> None:
        await self._close(exc_type, exc, tb)

    async def aclose(self) -> None:
        """Stop reconnecting and close the connection; safe to call twice."""
        await self._close(None, None, None)

    async def _close(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: types.TracebackType | None,
    ) -> None:
        if self._closed:
            return
        self._closed = True
        self._up = False
        try:
            if self._keeper is not None:
                self._keeper.cancel()
            if self._tasks is not None:
                await self._tasks.__aexit__(exc_type, exc, tb)
        finally:
            self._drop_client()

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

        response = await self._request(f"read of {count} registers at {address}", call, probe)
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

    async def _request(self, what: str, call: Callable[[Any], Any], probe: bool) -> Any:
        """Run one request; the one place pymodbus errors become gateway errors.

        `probe` is the reconnect's proving read, the only request allowed while the link is down.
        """
        async with self._lock:
            usable = self._up or probe
            if not usable or self._client is None or not self._client.connected:
                if self._up:
                    self._mark_broken("the PLC closed the connection")
                raise PlcLinkError(self._down_text())
            self._requests += 1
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
                self._failures += 1
                exception_code = int(getattr(response, "exception_code", 0))
                function_code = int(getattr(response, "function_code", 0))
                refusal = PlcExceptionResponse(
                    f"{what}: the PLC answered with Modbus exception {exception_code}",
                    function_code=function_code,
                    exception_code=exception_code,
                )
                raise refusal
            return response

    def _down_text(self) -> str:
        down_ms = (self._clock.monotonic_ns() - self._down_since_ns) // 1_000_000
        cause = self._cause or "not connected yet"
        return f"PLC link {self.address} down for {down_ms} ms: {cause}"

    def _mark_broken(self, cause: str) -> None:
        self._failures += 1
        if not self._up:
            # Already down (or a reconnect's proving read failed): the same outage goes on.
            return
        self._up = False
        self._cause = cause
        self._drop_client()
        self._broken.set()
        self._down_since_ns = self._clock.monotonic_ns()
        _log.warning("PLC link %s down: %s", self.address, cause, extra={"plc": self.address})

    def _on_transport(self, client: Any, connected: bool) -> None:
        # pymodbus reports a connection closed by the peer here; act only for the live client.
        if not connected and client is self._client and self._up:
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

        client = AsyncModbusTcpClient(
            self._host,
            port=self._port,
            timeout=self._timeout_s,
            retries=0,
            reconnect_delay=self._reconnect_delay_s,
            reconnect_delay_max=self._reconnect_delay_max_s,
            trace_connect=on_transport,
        )
        self._client = client
        failure = "cannot connect: connection refused or timed out"
        try:
            connected = bool(await client.connect())
        except (ModbusException, OSError) as err:
            connected = False
            failure = f"cannot connect: {err}"
        if not connected:
            self._failures += 1
            self._cause = failure
            self._drop_client()
            return False
        # A socket that accepts but never answers is not a link: prove it with one small read,
        # so a blackholed PLC does not log "recovered" and "down" on every attempt.
        # An exception response proves the PLC answers, so only a link error fails the probe.
        try:
            await self._read(MAP_VERSION.address, 1, probe=True)
        except PlcLinkError as err:
            self._cause = f"connected, but the PLC does not answer: {err}"
            self._drop_client()
            return False
        except PlcError:
            pass
        self._up = True
        self._connects += 1
        self._broken.clear()
        return True

    async def _keep_connected(self) -> None:
        while True:
            await self._broken.wait()
            delay_s = self._reconnect_delay_s
            while True:
                await self._clock.sleep(delay_s)
                if await self._connect():
                    break
                delay_s = min(2 * delay_s, self._reconnect_delay_max_s)
            self._reconnects += 1
            self._last_outage_ms = (self._clock.monotonic_ns() - self._down_since_ns) // 1_000_000
            _log.info(
                "PLC link %s recovered after %d ms",
                self.address,
                self._last_outage_ms,
                extra={"plc": self.address, "outage_ms": self._last_outage_ms},
            )
