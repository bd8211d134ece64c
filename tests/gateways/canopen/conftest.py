"""Fixtures for the CANopen gateway against the real mock: a `python -m mockplc serve` subprocess
with its socketcand endpoint on a free loopback port → a running `DriveSupervisor` on it.

Faults go in through the mock's control socket; what reached the bus is read back from its CAN
journal (`can-journal`), and the drives' own view from `drives`. A raw socketcand client,
written from the protocol text alone, puts hand-made frames on the bus.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import shutil
import socket
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from cell import (
    Actor,
    AuditEntryDraft,
    CellMode,
    CellStatus,
    CommandFrame,
    DriveBoard,
    RobotMode,
    SafetySnapshot,
    StopCause,
    SystemClock,
)
from gateways.canopen import BusConfig, CellView, DriveCommandExecutor, DriveSupervisor

ROOT = Path(__file__).resolve().parents[3]
START_TIMEOUT_S = 15.0
NODES = (("conveyor", 2), ("gripper", 3))
HEARTBEAT_TIMEOUT_MS = 300


async def eventually(
    probe: Callable[[], Any], *, timeout_s: float, what: str, interval_s: float = 0.005
) -> Any:
    """Poll `probe` on the event loop until it returns something truthy, or fail naming `what`."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        last = probe()
        if isinstance(last, Awaitable):
            last = await last
        if last:
            return last
        await asyncio.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last: {last!r}")


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class CanMock:
    """A running `python -m mockplc serve --can-port` and the ways to reach it."""

    process: asyncio.subprocess.Process
    host: str
    can_port: int
    bus: str
    control_path: Path

    async def send(self, request: dict[str, object]) -> dict[str, Any]:
        """One request on the control socket."""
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

    async def inject(self, kind: str, **args: object) -> None:
        """Inject a fault."""
        await self.send({"op": "inject", "kind": kind, "args": args})

    async def clear(self, kind: str) -> None:
        """Clear a fault."""
        await self.send({"op": "clear", "kind": kind})

    async def drives(self) -> dict[str, dict[str, Any]]:
        """The simulated drives' own view, by name."""
        reply = await self.send({"op": "drives"})
        return {d["name"]: d for d in reply["drives"]}

    async def journal_next(self) -> int:
        """The CAN journal's next index (what a later `journal(since=)` starts after)."""
        return int((await self.send({"op": "can-journal", "since": 0}))["next"])

    async def journal(self, since: int = 0) -> list[dict[str, Any]]:
        """The frames the drives received, above index `since`."""
        reply = await self.send({"op": "can-journal", "since": since})
        return list(reply["entries"])

    def config(self) -> BusConfig:
        """The gateway's bus configuration for this mock."""
        return BusConfig("socketcand", self.bus, self.host, self.can_port)


def _tail(path: Path) -> str:
    return path.read_text(errors="replace")[-2000:]


@contextlib.asynccontextmanager
async def launch_can_mock(log_path: Path, can_port: int = 0) -> AsyncIterator[CanMock]:
    """`python -m mockplc serve` with its CAN bus on 127.0.0.1, until the block exits."""
    control_dir = Path(tempfile.mkdtemp(prefix="cangw-"))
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
        "0",
        "--can-port",
        str(can_port),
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
        yield CanMock(
            process,
            ready["can_address"],
            int(ready["can_port"]),
            ready.get("can_bus", "can0"),
            control,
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
async def can_mock(tmp_path: Path) -> AsyncIterator[CanMock]:
    """The real mock with its simulated drives, as a subprocess."""
    async with launch_can_mock(tmp_path / "mockplc.log") as mock:
        yield mock


@dataclass
class Ledger:
    """An audit writer keeping entries in memory; `broken` makes every append fail."""

    entries: list[AuditEntryDraft] = field(default_factory=list)
    broken: bool = False

    async def __call__(self, entry: AuditEntryDraft) -> int:
        if self.broken:
            raise ConnectionError("the ledger is away")
        self.entries.append(entry)
        return len(self.entries)


def safe_cell(clock: SystemClock, *, revision: int = 7, ok: bool = True) -> SafetySnapshot:
    """A safety snapshot as the PLC gateway would push it: fresh, auto."""
    now = clock.monotonic_ns()
    return SafetySnapshot(
        revision=revision,
        ok=ok,
        reasons=(),
        stop_cause=StopCause.NONE,
        mode=CellMode.AUTO,
        age_ms=0,
        source="test",
        taken_at_ns=clock.wall_ns(),
        event_counter=0,
        link_up=True,
        checked_at_mono_ns=now,
    )


def still_cell(robot_mode: RobotMode = RobotMode.IDLE) -> CellStatus:
    """A cell status with the robot not running."""
    import dataclasses

    return dataclasses.replace(
        CellStatus.unknown(), revision=3, link_up=True, robot_mode=robot_mode
    )


@dataclass
class Gateway:
    """The gateway's bus side on the mock, and what it published."""

    supervisor: DriveSupervisor
    executor: DriveCommandExecutor
    ledger: Ledger
    clock: SystemClock
    boards: list[DriveBoard]
    safety_ok: bool = True
    robot_mode: RobotMode = RobotMode.IDLE
    degraded_at: int = 0
    _seq: int = 0

    def cell(self) -> CellView:
        """The cell as the executor sees it: fresh safety at every look."""
        return CellView(
            safe_cell(self.clock, ok=self.safety_ok), self.degraded_at, still_cell(self.robot_mode)
        )

    def frame(self, **overrides: Any) -> CommandFrame:
        """A fresh frame with a 3 s deadline, made on safety revision 7."""
        self._seq += 1
        now = self.clock.monotonic_ns()
        values: dict[str, Any] = {
            "seq": self._seq,
            "issued_ns": now,
            "deadline_ns": now + 3_000_000_000,
            "mode": CellMode.AUTO,
            "source": Actor("cell.approval", person="alice"),
            "approval_id": "ap-1",
            "safety_revision": 7,
        }
        values.update(overrides)
        return CommandFrame(**values)

    def drive(self, name: str) -> Any:
        """The drive on the newest board."""
        return self.supervisor.board.drive(name)


@contextlib.asynccontextmanager
async def run_gateway(config: BusConfig, **kwargs: Any) -> AsyncIterator[Gateway]:
    """A DriveSupervisor and its command executor on `config`."""
    clock = SystemClock()
    boards: list[DriveBoard] = []

    async def on_board(board: DriveBoard) -> None:
        boards.append(board)

    ledger = Ledger()
    async with DriveSupervisor(
        config,
        clock,
        NODES,
        heartbeat_timeout_ms=kwargs.pop("heartbeat_timeout_ms", HEARTBEAT_TIMEOUT_MS),
        sdo_timeout_s=kwargs.pop("sdo_timeout_s", 0.3),
        on_board=on_board,
    ) as supervisor:
        gateway = Gateway(supervisor, None, ledger, clock, boards)  # type: ignore[arg-type]
        gateway.executor = DriveCommandExecutor(
            supervisor, clock, gateway.cell, ledger, data_age_limit_ms=500, **kwargs
        )
        yield gateway


@pytest.fixture
async def gateway(can_mock: CanMock) -> AsyncIterator[Gateway]:
    """The gateway's bus side running against the mock."""
    async with run_gateway(can_mock.config()) as running:
        yield running


class RawCanClient:
    """A socketcand client written from the protocol (linux-can/socketcand doc/protocol.md)."""

    def __init__(self, host: str, port: int, bus: str) -> None:
        self._address = (host, port)
        self._bus = bus
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def __aenter__(self) -> RawCanClient:
        self._reader, self._writer = await asyncio.open_connection(*self._address)
        assert await self._element() == "< hi >"
        await self._say(f"< open {self._bus} >")
        assert await self._element() == "< ok >"
        await self._say("< rawmode >")
        assert await self._element() == "< ok >"
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(Exception):
                await self._writer.wait_closed()

    async def _say(self, text: str) -> None:
        assert self._writer is not None
        self._writer.write(text.encode("ascii"))
        await self._writer.drain()

    async def _element(self) -> str:
        assert self._reader is not None
        raw = await asyncio.wait_for(self._reader.readuntil(b">"), 5)
        return raw.decode("ascii").strip()

    async def send(self, cob_id: int, data: bytes, *, extended: bool = False) -> None:
        """Put one frame on the bus."""
        can_id = f"{cob_id:08X}" if extended else f"{cob_id:03X}"
        words = " ".join(f"{b:02X}" for b in data)
        await self._say(f"< send {can_id} {len(data)} {words} >".replace("  ", " "))

    async def frames(self, duration_s: float) -> list[tuple[int, bytes]]:
        """Every frame seen for `duration_s`: (COB-ID, data)."""
        seen: list[tuple[int, bytes]] = []
        deadline = time.monotonic() + duration_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                element = await asyncio.wait_for(self._element(), left)
            except TimeoutError:
                break
            words = element.strip("<> ").split()
            if words and words[0] == "frame":
                data = bytes.fromhex(words[3]) if len(words) > 3 else b""
                seen.append((int(words[1], 16), data))
        return seen


@pytest.fixture
def quiet_can_logs() -> None:
    """As the service does: canopen and python-can log every timeout."""
    logging.getLogger("canopen").setLevel(logging.CRITICAL)
    logging.getLogger("can").setLevel(logging.CRITICAL)
