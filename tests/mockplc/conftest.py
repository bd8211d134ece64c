"""Fixtures for the mock PLC: a control path → a running mock → a Modbus client → a supervisor;
and one served mock per module for the CAN tests.

Everything binds 127.0.0.1 on free ports and polls for conditions with a bounded timeout.
"""

from __future__ import annotations

import asyncio
import json
import selectors
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import pytest
from pymodbus.client import AsyncModbusTcpClient

from mockplc import Command, CommandResult, MockPlc, MockPlcConfig, Reg
from tests.mockplc_client import MockPlc as MockPlcClient

T = TypeVar("T")
UNIT = 1
ACK_TIMEOUT_S = 0.5  # DESIGN §4.1: the handshake waits 0.5 s for an ack


async def wait_until(
    probe: Callable[[], Awaitable[T | None]], *, timeout_s: float = 1.0, what: str = "condition"
) -> T:
    """Poll `probe` until it returns something truthy; fail naming `what` after the timeout."""
    deadline = time.monotonic() + timeout_s
    last: T | None = None
    while time.monotonic() < deadline:
        last = await probe()
        if last:
            return last
        await asyncio.sleep(0.005)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last: {last!r}")


def modbus_client(host: str, port: int) -> AsyncModbusTcpClient:
    """A client configured as the supervisor's gateway would be (DESIGN §4.1)."""
    return AsyncModbusTcpClient(
        host, port=port, timeout=0.3, retries=0, reconnect_delay=0.1, reconnect_delay_max=0.5
    )


@pytest.fixture
def control_path() -> Iterator[Path]:
    """A control socket path in a fresh 0700 directory (short enough for AF_UNIX)."""
    directory = Path(tempfile.mkdtemp(prefix="mockplc-"))
    yield directory / "control.sock"
    shutil.rmtree(directory, ignore_errors=True)


@pytest.fixture
async def mock_plc(control_path: Path) -> AsyncIterator[MockPlc]:
    """A running mock PLC on a free port, with its control socket."""
    async with MockPlc(MockPlcConfig(port=0, control_path=control_path, seed=3)) as plc:
        yield plc


@pytest.fixture
async def client(mock_plc: MockPlc) -> AsyncIterator[AsyncModbusTcpClient]:
    """A connected Modbus TCP client of the mock."""
    client = modbus_client(*mock_plc.modbus_address)
    assert await client.connect()
    yield client
    client.close()


class Supervisor:
    """The supervisor's side of the DESIGN §4.1 handshake, written from the design text."""

    def __init__(self, client: AsyncModbusTcpClient) -> None:
        self.client = client
        self._heartbeat = 0

    async def status(self) -> list[int]:
        """Registers 0..39."""
        reply = await self.client.read_holding_registers(0, count=40, device_id=UNIT)
        assert not reply.isError(), reply
        return list(reply.registers)

    async def beat(self) -> None:
        """Write SUP_HEARTBEAT, as the supervisor does every cycle."""
        self._heartbeat = (self._heartbeat + 1) & 0xFFFF
        reply = await self.client.write_registers(
            Reg.SUP_HEARTBEAT, [self._heartbeat], device_id=UNIT
        )
        assert not reply.isError(), reply

    async def command(self, command: Command, program: int | None = None) -> list[int]:
        """Send one command in one FC16 request, verify it by read-back, wait for the ack."""
        await self.beat()
        seq = ((await self.status())[Reg.CMD_ACK_SEQ] + 1) & 0xFFFF
        if program is None:
            address, values = Reg.CMD, [command, seq]
        else:
            address, values = Reg.PROG_REQ, [program, command, seq]
        reply = await self.client.write_registers(address, values, device_id=UNIT)
        assert not reply.isError(), reply
        back = await self.client.read_holding_registers(address, count=len(values), device_id=UNIT)
        assert back.registers == values

        async def acked() -> list[int] | None:
            status = await self.status()
            return status if status[Reg.CMD_ACK_SEQ] == seq else None

        return await wait_until(acked, timeout_s=ACK_TIMEOUT_S, what=f"ack of seq {seq}")

    async def select_and_start(self, program: int) -> list[int]:
        """The full select + start handshake; returns the status once the robot runs."""
        selected = await self.command(Command.SELECT_PROGRAM, program)
        assert selected[Reg.CMD_RESULT] == CommandResult.OK
        assert selected[Reg.PROG_SEL_ACK] == program
        started = await self.command(Command.START)
        assert started[Reg.CMD_RESULT] == CommandResult.OK
        return started


@pytest.fixture
def supervisor(client: AsyncModbusTcpClient) -> Supervisor:
    """A supervisor talking to the mock over Modbus TCP."""
    return Supervisor(client)


@dataclass
class ServedCanMock:
    """`python -m mockplc serve` in a process of its own, with its socketcand endpoint."""

    process: subprocess.Popen[str]
    control: MockPlcClient
    can_host: str
    can_port: int
    can_bus: str


def _read_ready_line(process: subprocess.Popen[str], timeout_s: float) -> dict[str, object]:
    assert process.stdout is not None
    with selectors.DefaultSelector() as selector:
        selector.register(process.stdout, selectors.EVENT_READ)
        if not selector.select(timeout_s):
            raise AssertionError(f"the mock printed no ready line within {timeout_s} s")
    ready = json.loads(process.stdout.readline())
    assert isinstance(ready, dict)
    return ready


@pytest.fixture(scope="module")
def can_mock() -> Iterator[ServedCanMock]:
    """One served mock for a module of CAN tests (free Modbus and CAN ports, its own socket)."""
    directory = Path(tempfile.mkdtemp(prefix="mockcan-"))
    control_path = directory / "control.sock"
    process = subprocess.Popen(
        [
            *(sys.executable, "-m", "mockplc", "serve", "--address", "127.0.0.1", "--port", "0"),
            *("--can-port", "0", "--control", str(control_path), "--seed", "1"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    try:
        ready = _read_ready_line(process, timeout_s=15)
        control = MockPlcClient(
            str(control_path), str(ready["modbus_address"]), int(str(ready["modbus_port"]))
        )
        yield ServedCanMock(
            process,
            control,
            str(ready["can_address"]),
            int(str(ready["can_port"])),
            str(ready["can_bus"]),
        )
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
        try:
            process.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate(timeout=5)
        shutil.rmtree(directory, ignore_errors=True)
