"""Fixtures for the jobs service: a fake clock, feeds a test publishes into, and in-memory fakes
of the approval service, its tickets and leases, the cell's Stop and the ledger.

They build on one another: `clock` → `store_path` → `harness` (store, book, sequencer and control
wired to the fakes, as `jobs._service.build` wires the real ports).
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from cell import (
    Actor,
    AuditEntryDraft,
    CellMode,
    CellStatus,
    CommandOutcome,
    CommandResult,
    FakeClock,
    Feed,
    RobotMode,
    SafetyReason,
    SafetySnapshot,
    Settings,
    StopCause,
    drive_nodes,
)
from cell._approvalcaps import AskResult, LeaseGrant
from cell._approvaltypes import ApprovalRecord, ApprovalRequest, ApprovalState, LeaseState
from cell._drivetypes import Cia402State, DriveBoard, DriveSnapshot, NmtState
from cell._jobtypes import JobOrder, JobStatus, Transition, TransitionResult
from jobs import JobBook, JobOrderControl, JobStore, Sequencer
from jobs._driveasks import DriveActionAsker

ACCEPTED = CommandResult(CommandOutcome.ACCEPTED, "")
OPERATOR = Actor(service="web", person="olga", terminal="console-1")
MES = Actor(service="gateways.mes", person="mes-line-3", terminal="opc-session-7")
# The sim cell's programs, 1 pick-and-place .. 6 long-weld.
PROGRAMS = Settings().programs
# The sim cell's drives (`[canopen] nodes`).
DRIVES = tuple(name for name, _ in drive_nodes(Settings()))


async def settle(rounds: int = 60) -> None:
    """Let every ready task run; no time passes."""
    for _ in range(rounds):
        await asyncio.sleep(0)


def safe(revision: int = 1) -> SafetySnapshot:
    """A safety snapshot that allows motion."""
    return SafetySnapshot(
        revision=revision,
        ok=True,
        reasons=(),
        stop_cause=StopCause.NONE,
        mode=CellMode.AUTO,
        age_ms=5,
        source="test",
        taken_at_ns=0,
        event_counter=revision,
        link_up=True,
    )


def tripped(revision: int = 2) -> SafetySnapshot:
    """A safety snapshot after the e-stop was pressed."""
    return dataclasses.replace(
        safe(revision), ok=False, reasons=(SafetyReason.ESTOP,), stop_cause=StopCause.ESTOP
    )


def cell_status(
    revision: int,
    *,
    cycles: int = 0,
    good: int = 0,
    bad: int = 0,
    running: bool = True,
    held: bool = False,
    program: int = 1,
    faulted: bool = False,
    known: bool = True,
    read_at_ns: int = 0,
) -> CellStatus:
    """A cell status reading with the counters of the current program run; `known` False is
    what the gateway sends without a trusted image (every field unknown, counters 0)."""
    if not known:
        return dataclasses.replace(CellStatus.unknown(), revision=revision, link_up=True)
    mode = RobotMode.HELD if held else RobotMode.RUNNING if running else RobotMode.IDLE
    if faulted:
        mode = RobotMode.FAULT
    return dataclasses.replace(
        CellStatus.unknown(),
        revision=revision,
        link_up=True,
        plc_state=2,
        robot_mode=mode,
        cmd_enabled=True,
        sys_ready=True,
        program_running=running and not held,
        held=held,
        faulted=faulted,
        robot_fault_code=7 if faulted else 0,
        motors_on=True,
        active_program=program,
        cycle_count=cycles,
        parts_good=good,
        parts_bad=bad,
        comm_watchdog_ok=True,
        known=True,
        read_at_mono_ns=read_at_ns,
    )


def order(job_order_id: str = "J-1", **changes: object) -> JobOrder:
    """A valid job order."""
    base = JobOrder(job_order_id=job_order_id, program=1, runs_planned=3, name="brackets")
    return dataclasses.replace(base, **changes)  # type: ignore[arg-type]


def drive(name: str, node_id: int, **changes: object) -> DriveSnapshot:
    """A healthy drive (present, heard, operational, switched on) unless changed."""
    healthy = DriveSnapshot(
        name=name,
        node_id=node_id,
        present=True,
        nmt=NmtState.OPERATIONAL,
        state=Cia402State.SWITCHED_ON,
        statusword=0x0023,
        heartbeat_fresh=True,
        heartbeat_age_ms=40,
    )
    return dataclasses.replace(healthy, **changes)  # type: ignore[arg-type]


def drive_board(revision: int = 1, **drives: DriveSnapshot) -> DriveBoard:
    """The sim cell's drive board (conveyor 2, gripper 3), healthy unless given."""
    return DriveBoard(
        revision=revision,
        drives=(
            drives.get("conveyor", drive("conveyor", 2)),
            drives.get("gripper", drive("gripper", 3)),
        ),
        bus_up=True,
        source="test",
        checked_at_mono_ns=1,
    )


class FakeLease:
    """A cycle lease that records every call; tests decide the answers and the lease's life."""

    def __init__(self, name: str = "lease") -> None:
        self.name = name
        self.calls: list[str] = []
        self.alive = True
        self.reason = ""
        self.results: dict[str, CommandResult] = {}
        self._gates: dict[str, asyncio.Event] = {}  # calls that wait until unblocked

    async def _command(self, name: str) -> CommandResult:
        self.calls.append(name)
        if name in self._gates:
            await self._gates[name].wait()
        if not self.alive and name != "finish":
            return CommandResult(CommandOutcome.INVALID, f"lease dead: {self.reason}")
        if name == "finish":
            self.alive = False
            self.reason = self.reason or "finished"
        return self.results.get(name, ACCEPTED)

    async def run(self) -> CommandResult:
        return await self._command("run")

    async def hold(self) -> CommandResult:
        return await self._command("hold")

    async def resume(self) -> CommandResult:
        return await self._command("resume")

    async def finish(self) -> CommandResult:
        return await self._command("finish")

    async def keep_alive(self) -> bool:
        self.calls.append("keep_alive")
        return self.alive

    async def state(self) -> LeaseState:
        self.calls.append("state")
        return LeaseState(self.alive, self.reason, 3, 0)

    def block(self, name: str) -> None:
        """Make calls of `name` hang until `unblock`."""
        self._gates[name] = asyncio.Event()

    def unblock(self, name: str) -> None:
        """Let hanging calls of `name` answer."""
        self._gates.pop(name).set()

    def kill(self, reason: str) -> None:
        """The approval service ends the lease (expiry, revocation, fault, cycle limit)."""
        self.alive = False
        self.reason = reason

    @property
    def commands(self) -> list[str]:
        """The calls that command the cell (no keep-alives or state reads)."""
        return [c for c in self.calls if c not in {"keep_alive", "state"}]


class FakeTicket:
    """One approval request; the test approves or rejects it."""

    def __init__(self, approval_id: str, request: ApprovalRequest) -> None:
        self.approval_id = approval_id
        self.request = request
        self.state = ApprovalState.PENDING
        self.cancelled = False
        self._decided = asyncio.Event()
        self._grant = LeaseGrant(False, "undecided", None)
        self._broken: Exception | None = None

    def approve(self, lease: FakeLease) -> None:
        """A person signs "approve"; the lease is minted."""
        self.state = ApprovalState.APPROVED
        self._grant = LeaseGrant(True, "approved by alice", lease)  # type: ignore[arg-type]
        self._decided.set()

    def reject(self, reason: str = "rejected by alice: wrong fixture") -> None:
        """A person signs "reject"."""
        self.state = ApprovalState.REJECTED
        self._grant = LeaseGrant(False, reason, None)
        self._decided.set()

    async def status(self) -> ApprovalRecord:
        return ApprovalRecord(
            approval_id=self.approval_id,
            request=self.request,
            state=self.state,
            requested_at_ns=0,
            expires_at_ns=0,
            safety_then=safe(),
        )

    def lose(self, error: Exception) -> None:
        """The approval service went away: a waiting `lease` fails like a dead capability."""
        self._broken = error
        self._decided.set()

    async def lease(self) -> LeaseGrant:
        await self._decided.wait()
        if self._broken is not None:
            raise self._broken
        return self._grant

    async def cancel(self) -> None:
        self.cancelled = True
        self.state = ApprovalState.CANCELLED


class FakeApprovals:
    """The approval service's ApprovalRequests: records each ask and hands out tickets."""

    def __init__(self) -> None:
        self.requests: list[ApprovalRequest] = []
        self.tickets: list[FakeTicket] = []
        self.known: dict[str, FakeTicket] = {}
        self.refuse_with = ""
        self.blocked = False  # ask never answers

    async def ask(self, request: ApprovalRequest) -> AskResult:
        self.requests.append(request)
        if self.blocked:
            await asyncio.Event().wait()
        if self.refuse_with:
            return AskResult(False, self.refuse_with, "", None)
        ticket = FakeTicket(f"A-{len(self.requests)}", request)
        self.tickets.append(ticket)
        self.known[ticket.approval_id] = ticket
        return AskResult(True, "", ticket.approval_id, ticket)  # type: ignore[arg-type]

    async def ticket(self, approval_id: str) -> FakeTicket | None:
        return self.known.get(approval_id)

    @property
    def last(self) -> FakeTicket:
        """The newest ticket."""
        return self.tickets[-1]


class FakeStop:
    """The cell's Stop: records who asked and why, answers at once."""

    def __init__(self) -> None:
        self.calls: list[tuple[Actor, str]] = []
        self.result = ACCEPTED

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        self.calls.append((actor, reason))
        return self.result


class FakeLedger:
    """The AuditWriter: keeps the entries."""

    def __init__(self) -> None:
        self.entries: list[AuditEntryDraft] = []

    async def __call__(self, draft: AuditEntryDraft) -> int:
        self.entries.append(draft)
        return len(self.entries)

    def actions(self, job_order_id: str | None = None) -> list[str]:
        """The actions recorded, for one job or all."""
        return [
            e.action
            for e in self.entries
            if job_order_id is None or e.parameters.get("job_order_id") == job_order_id
        ]


class Harness:
    """The jobs service's logic on fakes: what `jobs._service.build` wires, in one object."""

    def __init__(self, db: Path, clock: FakeClock) -> None:
        self.db = db
        self.clock = clock
        self.safety: Feed[SafetySnapshot] = Feed(safe())
        self.status: Feed[CellStatus] = Feed(cell_status(1, running=False))
        self.drives: Feed[DriveBoard] = Feed(drive_board())
        self.approvals = FakeApprovals()
        self.stop = FakeStop()
        self.ledger = FakeLedger()
        self._revision = 1
        self.store: JobStore
        self.book: JobBook
        self.sequencer: Sequencer
        self.control: JobOrderControl

    async def start(self) -> Harness:
        """Open the store and start the sequencer (as a service start does)."""
        self.store = JobStore(self.db).open()
        self.book = JobBook(self.store, self.clock, safety=self.safety)
        self.sequencer = Sequencer(
            self.book,
            self.approvals,
            self.stop,
            self.safety,
            self.status,
            self.clock,
            self.ledger,
            drives=self.drives,
        )
        await self.sequencer.__aenter__()
        self.control = JobOrderControl(
            self.book,
            self.sequencer,
            PROGRAMS,
            self.clock,
            drive_actions=DriveActionAsker(self.approvals, DRIVES),
        )
        await settle()
        return self

    async def close(self) -> None:
        """A clean service stop."""
        await self.sequencer.aclose()
        self.store.close()

    async def restart(self) -> None:
        """A clean stop and a fresh start on the same database."""
        await self.close()
        await self.start()

    async def crash(self) -> None:
        """The jobs process dies: nothing is closed cleanly; the store keeps what it committed."""
        self.sequencer._active = None
        self.sequencer._closed = True
        for task in list(self.sequencer._tasks):
            task.cancel()
        await settle()
        self.store.close()

    async def submit(
        self, job: JobOrder, start: bool = True, actor: Actor = OPERATOR
    ) -> TransitionResult:
        """Store or StoreAndStart, then let the sequencer react."""
        result = await self.control.submit(actor, job, start)
        await settle()
        return result

    async def do(
        self, job_order_id: str, transition: Transition, actor: Actor = OPERATOR, reason: str = ""
    ) -> TransitionResult:
        """A control transition, then let the sequencer react."""
        result = await self.control.control(actor, job_order_id, transition, reason)
        await settle()
        return result

    def job(self, job_order_id: str = "J-1") -> JobStatus:
        """The job as a client sees it (it must exist)."""
        status = self.control.results(job_order_id)
        assert status is not None, f"no job {job_order_id}"
        return status

    async def publish(self, **reading: object) -> None:
        """Publish the next cell status reading, read now."""
        self._revision += 1
        reading.setdefault("read_at_ns", self.clock.monotonic_ns())
        await self.status.publish(cell_status(self._revision, **reading))  # type: ignore[arg-type]
        await settle()

    async def set_safety(self, snapshot: SafetySnapshot) -> None:
        """Publish a safety snapshot."""
        await self.safety.publish(snapshot)
        await settle()

    async def approve(self, lease: FakeLease | None = None) -> FakeLease:
        """Approve the newest request and let the run start."""
        lease = lease or FakeLease()
        self.approvals.last.approve(lease)
        await settle()
        return lease

    async def running(
        self, job: JobOrder | None = None, lease: FakeLease | None = None
    ) -> FakeLease:
        """Submit with StoreAndStart, approve, and see it Running."""
        job = job or order()
        assert (await self.submit(job)).ok
        lease = await self.approve(lease)
        await self.publish(cycles=0)
        assert self.job(job.job_order_id).state.value == "Running"
        return lease


@pytest.fixture
def clock() -> FakeClock:
    """Time that moves only when a test moves it."""
    return FakeClock()


@pytest.fixture
def store_path(tmp_path: Path) -> Path:
    """Where one test's job store lives."""
    return tmp_path / "state" / "jobs" / "jobs.sqlite3"


@pytest.fixture
async def harness(store_path: Path, clock: FakeClock) -> AsyncIterator[Harness]:
    """The jobs service's logic on fakes, safe cell, idle robot."""
    running = await Harness(store_path, clock).start()
    try:
        yield running
    finally:
        await running.close()
