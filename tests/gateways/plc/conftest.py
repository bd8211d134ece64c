"""Fixtures for the PLC gateway against the real mock PLC: a `python -m mockplc serve`
subprocess on a free loopback port → a running gateway (link, poller, executor) on it.

Faults are injected with the documented CLI (`python -m mockplc inject KIND ... --control SOCK`);
the latency measurement uses the same control socket directly, to time the injection closely.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import shutil
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from pymodbus.client import AsyncModbusTcpClient

from cell import (
    Actor,
    AuditEntryDraft,
    CellMode,
    CellStatus,
    CommandFrame,
    SafetySnapshot,
    SystemClock,
)
from gateways.plc import CommandExecutor, ModbusPlcLink, PlcPoller

ROOT = Path(__file__).resolve().parents[3]
START_TIMEOUT_S = 15.0


async def eventually(
    probe: Callable[[], Any], *, timeout_s: float, what: str, interval_s: float = 0.005
) -> Any:
    """Poll `probe` on the event loop until it returns something truthy, or fail naming `what`."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        last = probe()
        if last:
            return last
        await asyncio.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last: {last!r}")


@dataclass
class MockPlcProcess:
    """A running `python -m mockplc serve` and the ways to reach it."""

    process: asyncio.subprocess.Process
    host: str
    port: int
    control_path: Path
    # The OPC UA endpoint when the mock serves one, else "".
    opcua_endpoint: str = ""
    # The secured OPC UA endpoint's certificate file, else "".
    opcua_certificate: str = ""

    async def cli(self, *args: str) -> str:
        """Run `python -m mockplc ARGS --control SOCK`; fail the test if it fails."""
        process = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "mockplc",
            *args,
            "--control",
            str(self.control_path),
            cwd=ROOT,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        out, err = await asyncio.wait_for(process.communicate(), timeout=20)
        assert process.returncode == 0, f"mockplc {' '.join(args)}: {err.decode()}"
        return out.decode()

    async def inject(self, kind: str, *args: str) -> None:
        """Inject a fault through the CLI."""
        await self.cli("inject", kind, *args)

    async def clear(self, kind: str) -> None:
        """Clear a fault through the CLI."""
        await self.cli("clear", kind)

    async def send(self, request: dict[str, object]) -> dict[str, Any]:
        """One request straight on the control socket (no process start in the way)."""
        reader, writer = await asyncio.open_unix_connection(str(self.control_path))
        try:
            writer.write(json.dumps(request).encode() + b"\n")
            await writer.drain()
            reply: dict[str, Any] = json.loads(await asyncio.wait_for(reader.readline(), 5))
        finally:
            writer.close()
            await writer.wait_closed()
        assert reply.get("ok"), reply
        return reply

    async def registers(self, address: int, count: int) -> list[int]:
        """Read registers with a client of its own: an observer independent of the gateway."""
        client = AsyncModbusTcpClient(self.host, port=self.port, timeout=1, retries=0)
        try:
            assert await client.connect(), "mock PLC not reachable"
            reply = await client.read_holding_registers(address, count=count, device_id=1)
            assert not reply.isError(), reply
            return list(reply.registers)
        finally:
            client.close()


def _tail(path: Path) -> str:
    return path.read_text(errors="replace")[-2000:]


@contextlib.asynccontextmanager
async def launch_mock_plc(
    log_path: Path,
    port: int = 0,
    *,
    opcua_port: int | None = None,
    extra_args: tuple[str, ...] = (),
) -> AsyncIterator[MockPlcProcess]:
    """`python -m mockplc serve` on 127.0.0.1 (`port` 0: it picks a free one), until exit.

    With `opcua_port` (0: any free) it serves the register map over OPC UA too; `extra_args`
    go to `serve` as they are (e.g. `--opcua-security sign_and_encrypt --opcua-pki DIR`).
    """
    opcua_args = [] if opcua_port is None else ["--opcua-port", str(opcua_port)]
    opcua_args.extend(extra_args)
    control_dir = Path(tempfile.mkdtemp(prefix="plcgw-"))
    control = control_dir / "control.sock"
    log = log_path.open("ab")
    process = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "mockplc",
        "serve",
        "--address",
        "127.0.0.1",
        "--port",
        str(port),
        *opcua_args,
        "--control",
        str(control),
        cwd=ROOT,
        stdout=asyncio.subprocess.PIPE,
        stderr=log,
    )
    try:
        assert process.stdout is not None
        line = await asyncio.wait_for(process.stdout.readline(), START_TIMEOUT_S)
        assert line, f"mockplc exited: {_tail(log_path)}"
        ready = json.loads(line)
        yield MockPlcProcess(
            process,
            ready["modbus_address"],
            int(ready["modbus_port"]),
            control,
            ready.get("opcua_endpoint", ""),
            ready.get("opcua_certificate", ""),
        )
    finally:
        if process.returncode is None:
            process.terminate()
            try:
                await asyncio.wait_for(process.wait(), 10)
            except TimeoutError:
                process.kill()
                await process.wait()
        log.close()
        shutil.rmtree(control_dir, ignore_errors=True)


@pytest.fixture
async def mock_plc(tmp_path: Path) -> AsyncIterator[MockPlcProcess]:
    """The real mock PLC as a subprocess on a free 127.0.0.1 port."""
    async with launch_mock_plc(tmp_path / "mockplc.log") as plc:
        yield plc


@dataclass
class Ledger:
    """An audit writer keeping entries in memory."""

    entries: list[AuditEntryDraft] = field(default_factory=list)

    async def __call__(self, entry: AuditEntryDraft) -> int:
        self.entries.append(entry)
        return len(self.entries)


@dataclass
class Gateway:
    """The gateway's driver running against the mock, plus what its callbacks received."""

    link: ModbusPlcLink
    poller: PlcPoller
    executor: CommandExecutor
    ledger: Ledger
    clock: SystemClock
    safety: list[tuple[int, SafetySnapshot]] = field(default_factory=list)
    status: list[CellStatus] = field(default_factory=list)
    started_ns: int = 0
    _seq: int = 0

    def frame(self, **overrides: Any) -> CommandFrame:
        """A fresh frame made on the current safety snapshot, with a 2 s deadline."""
        self._seq += 1
        now = self.clock.monotonic_ns()
        values: dict[str, Any] = {
            "seq": self._seq,
            "issued_ns": now,
            "deadline_ns": now + 2_000_000_000,
            "mode": CellMode.AUTO,
            "source": Actor("cell.approval", "alice"),
            "approval_id": f"appr-{self._seq}",
            "safety_revision": self.poller.safety.revision,
        }
        values.update(overrides)
        return CommandFrame(**values)

    async def until_safety(
        self, predicate: Callable[[SafetySnapshot], bool], *, timeout_s: float, what: str
    ) -> SafetySnapshot:
        """Wait for the poller's snapshot to satisfy `predicate`."""
        result: SafetySnapshot = await eventually(
            lambda: self.poller.safety if predicate(self.poller.safety) else None,
            timeout_s=timeout_s,
            what=what,
        )
        return result


@pytest.fixture
async def gateway(mock_plc: MockPlcProcess) -> AsyncIterator[Gateway]:
    """Link, poller and executor on the mock, wired the way the service wires them."""
    clock = SystemClock()
    ledger = Ledger()
    safety: list[tuple[int, SafetySnapshot]] = []
    status: list[CellStatus] = []

    async def on_safety(snapshot: SafetySnapshot) -> None:
        # The gateway sends safety after every poll; keep the changes (new revisions).
        if not safety or safety[-1][1].revision != snapshot.revision:
            safety.append((time.monotonic_ns(), snapshot))

    async def on_status(value: CellStatus) -> None:
        status.append(value)

    started_ns = time.monotonic_ns()
    async with (
        ModbusPlcLink(mock_plc.host, mock_plc.port, clock=clock) as link,
        PlcPoller(
            link, clock, source=link.address, on_safety=on_safety, on_status=on_status
        ) as poller,
    ):
        executor = CommandExecutor(link, clock, poller.view, ledger)
        yield Gateway(link, poller, executor, ledger, clock, safety, status, started_ns)
