"""Fixtures for the approval service: clock -> ledger -> identity -> feeds and port -> service.

Everything runs in the test's event loop with a FakeClock, a cheap argon2id hasher, real SQLite
files in the test's folder, and fakes of the PLC gateway's CellCommand and of the ledger.
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import AsyncIterator, Iterator, Mapping
from pathlib import Path

import pytest
from argon2 import PasswordHasher

from cell import (
    Actor,
    ApprovalAction,
    ApprovalRequest,
    AuditEntryDraft,
    CellMode,
    CellStatus,
    CommandFrame,
    CommandKind,
    CommandOutcome,
    CommandResult,
    FakeClock,
    Feed,
    RobotMode,
    SafetyReason,
    SafetySnapshot,
    Signature,
    StopCause,
)
from cell._alarmcaps import ActiveAlarms
from cell._drivetypes import Cia402State, DriveAction, DriveBoard, DriveSnapshot, NmtState
from cell.approval import (
    POLICIES,
    ActionPolicy,
    ApprovalService,
    ApprovalStore,
    IdentityService,
    IdentityStore,
    LeasePolicy,
    LoginLimits,
    ProgramTiming,
)

PROGRAMS = (1, 2, 3, 4, 5)
EXPIRY_S = 600.0


def safe_snapshot(revision: int = 1, mode: CellMode = CellMode.AUTO) -> SafetySnapshot:
    """Every safety condition met, in automatic mode."""
    return SafetySnapshot(
        revision=revision,
        ok=True,
        reasons=(),
        stop_cause=StopCause.NONE,
        mode=mode,
        age_ms=10,
        source="modbus://127.0.0.1:5020/1",
        taken_at_ns=1_700_000_000_000_000_000,
        event_counter=1,
        link_up=True,
        # Checked by the gateway (the feed here stands for a consumer's live copy).
        checked_at_mono_ns=1,
    )


def estop_snapshot(revision: int) -> SafetySnapshot:
    """Someone pressed the e-stop."""
    return dataclasses.replace(
        safe_snapshot(revision),
        ok=False,
        reasons=(SafetyReason.ESTOP, SafetyReason.SAFETY_RESET_REQUIRED),
        stop_cause=StopCause.ESTOP,
    )


def cheap_hasher() -> PasswordHasher:
    """Still argon2id, but 8 KiB and one pass, so a test hashes in microseconds."""
    return PasswordHasher(time_cost=1, memory_cost=8, parallelism=1)


def ready_status(**changes: object) -> CellStatus:
    """The cell idle, remote commands enabled, ready for a program."""
    base = dataclasses.replace(
        CellStatus.unknown(),
        revision=1,
        link_up=True,
        plc_state=2,
        robot_mode=RobotMode.IDLE,
        cmd_enabled=True,
        sys_ready=True,
        motors_on=True,
        comm_watchdog_ok=True,
        known=True,
    )
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


async def settle() -> None:
    """Let every ready task run; no time passes."""
    for _ in range(30):
        await asyncio.sleep(0)


class FakeLedger:
    """Records drafts in order; can be made to fail like an unreachable ledger."""

    def __init__(self) -> None:
        self.entries: list[AuditEntryDraft] = []
        self.down = False

    async def __call__(self, draft: AuditEntryDraft) -> int:
        if self.down:
            raise ConnectionError("ledger unreachable (test)")
        self.entries.append(draft)
        return len(self.entries)

    def actions(self, prefix: str = "") -> list[str]:
        """The actions recorded, in order, that start with `prefix`."""
        return [e.action for e in self.entries if e.action.startswith(prefix)]

    def last(self, action: str) -> AuditEntryDraft:
        """The newest entry of one action."""
        return [e for e in self.entries if e.action == action][-1]


class FakePort:
    """Stands in for the gateway's CellCommand: logs every frame, answers as told.

    `on_command` lets a test move the simulated cell when a command is accepted (a START makes
    the status feed show the robot running, as the PLC would).
    """

    def __init__(self, status: Feed[CellStatus], clock: FakeClock | None = None) -> None:
        self.calls: list[tuple[CommandKind, CommandFrame, int | None]] = []
        self.answers: dict[CommandKind, CommandResult] = {}
        self.raises: dict[CommandKind, Exception] = {}
        self._status = status
        self._clock = clock

    async def _show(self, status: CellStatus) -> None:
        # A status the PLC would show after the command: read now.
        now_ns = self._clock.monotonic_ns() if self._clock is not None else 0
        await self._status.publish(dataclasses.replace(status, read_at_mono_ns=now_ns))

    @property
    def kinds(self) -> list[CommandKind]:
        """The commands sent, in order."""
        return [kind for kind, _, _ in self.calls]

    async def execute(
        self, kind: CommandKind, frame: CommandFrame, program: int | None = None
    ) -> CommandResult:
        self.calls.append((kind, frame, program))
        if kind in self.raises:
            raise self.raises[kind]
        result = self.answers.get(kind, CommandResult(CommandOutcome.ACCEPTED, f"{kind.value} ok"))
        if result.accepted:
            latest = self._status.latest
            if kind is CommandKind.SELECT_PROGRAM:
                await self._show(
                    dataclasses.replace(
                        latest, revision=latest.revision + 1, active_program=program or 0
                    )
                )
            elif kind is CommandKind.START:
                await self._show(
                    dataclasses.replace(
                        latest,
                        revision=latest.revision + 1,
                        robot_mode=RobotMode.RUNNING,
                        program_running=True,
                        cycle_count=0,
                    )
                )
            elif kind is CommandKind.STOP:
                await self._show(
                    dataclasses.replace(
                        latest,
                        revision=latest.revision + 1,
                        robot_mode=RobotMode.IDLE,
                        program_running=False,
                        program_paused=False,
                    )
                )
        return result


def healthy_drive(name: str, node_id: int, **changes: object) -> DriveSnapshot:
    """A drive the gateway hears: present, heartbeat fresh, operational, switched on."""
    drive = DriveSnapshot(
        name=name,
        node_id=node_id,
        present=True,
        nmt=NmtState.OPERATIONAL,
        state=Cia402State.SWITCHED_ON,
        statusword=0x0023,
        heartbeat_fresh=True,
        heartbeat_age_ms=40,
    )
    return dataclasses.replace(drive, **changes)  # type: ignore[arg-type]


def drive_board(revision: int = 1, **drives: DriveSnapshot) -> DriveBoard:
    """The sim cell's board (conveyor 2, gripper 3), both healthy unless given."""
    conveyor = drives.get("conveyor", healthy_drive("conveyor", 2))
    gripper = drives.get("gripper", healthy_drive("gripper", 3))
    return DriveBoard(
        revision=revision,
        drives=(conveyor, gripper),
        bus_up=True,
        source="test",
        checked_at_mono_ns=1,
    )


class FakeDrivePort:
    """Stands in for gateways.canopen's DriveCommand: logs every command, answers as told."""

    def __init__(self) -> None:
        self.calls: list[tuple[DriveAction, CommandFrame, str]] = []
        self.answer = CommandResult(CommandOutcome.ACCEPTED, "done")
        self.raises: Exception | None = None

    async def execute(self, action: DriveAction, frame: CommandFrame, name: str) -> CommandResult:
        self.calls.append((action, frame, name))
        if self.raises is not None:
            raise self.raises
        return self.answer

    @property
    def sent(self) -> list[tuple[DriveAction, str]]:
        """The commands sent, in order: (action, drive)."""
        return [(action, name) for action, _, name in self.calls]


@dataclasses.dataclass
class Cell:
    """The outside world of one approval service under test."""

    clock: FakeClock
    ledger: FakeLedger
    safety: Feed[SafetySnapshot]
    status: Feed[CellStatus]
    port: FakePort
    tmp_path: Path
    # The alarm list the approval service sees; None: the alarms service cannot be reached.
    alarms: Feed[ActiveAlarms | None] = dataclasses.field(default_factory=lambda: Feed(()))
    # The drive board; the service is given it only when a test opens it with `drives=True`.
    drives: Feed[DriveBoard] = dataclasses.field(default_factory=lambda: Feed(drive_board()))
    drive_port: FakeDrivePort = dataclasses.field(default_factory=FakeDrivePort)

    async def trip(self) -> None:
        """Someone presses the e-stop: safety not ok; the PLC aborts the program."""
        revision = self.safety.latest.revision + 1
        await self.safety.publish(estop_snapshot(revision))
        latest = self.status.latest
        await self.status.publish(
            dataclasses.replace(
                latest,
                revision=latest.revision + 1,
                robot_mode=RobotMode.SAFETY_STOP,
                program_running=False,
                read_at_mono_ns=self.clock.monotonic_ns(),
            )
        )
        await settle()

    async def cycles(self, count: int) -> None:
        """The robot completes cycles up to `count`."""
        latest = self.status.latest
        await self.status.publish(
            dataclasses.replace(
                latest,
                revision=latest.revision + 1,
                cycle_count=count,
                read_at_mono_ns=self.clock.monotonic_ns(),
            )
        )
        await settle()


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def ledger() -> FakeLedger:
    return FakeLedger()


@pytest.fixture
def identity_store(tmp_path: Path, clock: FakeClock) -> Iterator[IdentityStore]:
    store = IdentityStore(tmp_path / "identity.sqlite3", cheap_hasher(), clock.wall_ns, "test")
    try:
        yield store
    finally:
        store.close()


@pytest.fixture
def identity(
    identity_store: IdentityStore, clock: FakeClock, ledger: FakeLedger
) -> IdentityService:
    """The identity service with the simulated cell's users (op1, op2, sup1, admin, viewer, mes);
    without the short delay after a failed login (tests of the delay set it themselves)."""
    service = IdentityService(identity_store, clock, ledger, limits=LoginLimits(first_delay_s=0.0))
    service.ensure_sim_users()
    return service


@pytest.fixture
async def cell(clock: FakeClock, ledger: FakeLedger, tmp_path: Path) -> Cell:
    status: Feed[CellStatus] = Feed(ready_status())
    return Cell(clock, ledger, Feed(safe_snapshot()), status, FakePort(status, clock), tmp_path)


def open_approvals(
    cell: Cell,
    identity: IdentityService,
    *,
    expiry_s: float = EXPIRY_S,
    policies: Mapping[ApprovalAction, ActionPolicy] = POLICIES,
    timings: Mapping[int, ProgramTiming] | None = None,
    programs: tuple[int, ...] = PROGRAMS,
    drives: bool = False,
) -> ApprovalService:
    """An approval service over the cell's fakes and the approvals database in its folder;
    with `drives`, it sees the cell's drive board and commands its drives."""
    return ApprovalService(
        store=ApprovalStore(cell.tmp_path / "approvals.sqlite3"),
        identity=identity,
        clock=cell.clock,
        port=cell.port,
        safety=cell.safety,
        status=cell.status,
        record=cell.ledger,
        programs=programs,
        expiry_s=expiry_s,
        policies=policies,
        lease_policy=LeasePolicy(),
        timings=timings,
        alarms=cell.alarms,
        drives=cell.drives if drives else None,
        drive_port=cell.drive_port if drives else None,
    )


@pytest.fixture
async def approvals(cell: Cell, identity: IdentityService) -> AsyncIterator[ApprovalService]:
    async with open_approvals(cell, identity) as service:
        yield service


def run_request(
    person: str = "op1", program: int = 2, runs: int = 3, **changes: object
) -> ApprovalRequest:
    """A request to run a program, as the jobs service relays it."""
    request = ApprovalRequest(
        action=ApprovalAction.RUN_PROGRAM,
        job_order_id="job-1",
        program=program,
        runs=runs,
        requester=Actor(service="jobs", person=person, terminal="console-1"),
        via="web",
    )
    return dataclasses.replace(request, **changes)  # type: ignore[arg-type]


def approve(person: str = "op2", password: str | None = None, comment: str = "") -> Signature:
    """A signature approving as `person` with their sim password."""
    return Signature(person, password or f"{person}-sim", "approve", comment, "console-2")


def reject(person: str = "op2", comment: str = "not now") -> Signature:
    """A signature rejecting as `person`."""
    return Signature(person, f"{person}-sim", "reject", comment, "console-2")
