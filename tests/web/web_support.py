"""Shared by the web console tests: sample values, the feeds, fakes of the services behind the
console (with call logs to assert on), logging in, the running server."""

from __future__ import annotations

import asyncio
import dataclasses
import secrets
from dataclasses import dataclass, field
from typing import Any

import httpx

from cell import ServiceUnavailable
from cell._alarmtypes import (
    ActionResult,
    AlarmAction,
    AlarmInfo,
    AlarmKpis,
    JournalEntry,
    JournalQuery,
)
from cell._approvaltypes import (
    ApprovalAction,
    ApprovalRecord,
    ApprovalRequest,
    ApprovalState,
    Decision,
    LeaseInfo,
    LoginResult,
    Role,
    Session,
    Signature,
)
from cell._audittypes import AuditQuery, AuditRecord, AuditVerdict
from cell._clock import FakeClock
from cell._drivetypes import DriveAction
from cell._feed import Feed
from cell._jobtypes import (
    JobOrder,
    JobState,
    JobStatus,
    JobSubstate,
    Refusal,
    StateChange,
    Transition,
    TransitionResult,
)
from cell._types import (
    Actor,
    CellMode,
    CellStatus,
    CommandOutcome,
    CommandResult,
    RobotMode,
    SafetyReason,
    SafetySnapshot,
    StopCause,
)
from web._server import ConsoleServer

# 2023-11-14T22:13:20Z, a round wall time so expected ISO strings are easy to read.
LINK_SINCE_NS = 1_700_000_000_000_000_000
LINK_SINCE_ISO = "2023-11-14T22:13:20Z"


def safe_snapshot(revision: int = 1) -> SafetySnapshot:
    """A snapshot with every safety condition met, in automatic mode."""
    return SafetySnapshot(
        revision=revision,
        ok=True,
        reasons=(),
        stop_cause=StopCause.NONE,
        mode=CellMode.AUTO,
        age_ms=12,
        source="modbus://127.0.0.1:5020",
        taken_at_ns=LINK_SINCE_NS + 5_000_000_000,
        event_counter=3,
        link_up=True,
    )


def estop_snapshot(revision: int = 2) -> SafetySnapshot:
    """The snapshot after someone pressed the e-stop: not ok, reset needed, outputs off."""
    return dataclasses.replace(
        safe_snapshot(revision),
        ok=False,
        reasons=(
            SafetyReason.ESTOP,
            SafetyReason.SAFETY_RESET_REQUIRED,
            SafetyReason.SAFE_OUTPUTS_OFF,
        ),
        stop_cause=StopCause.ESTOP,
    )


def running_cell_status(cycle_count: int = 41, revision: int = 1) -> CellStatus:
    """A cell running program 7 with a link up since LINK_SINCE_NS."""
    return dataclasses.replace(
        CellStatus.unknown(),
        revision=revision,
        link_up=True,
        link_since_ns=LINK_SINCE_NS,
        plc_state=2,
        robot_mode=RobotMode.RUNNING,
        program_running=True,
        active_program=7,
        cycle_count=cycle_count,
        parts_good=cycle_count - 1,
        parts_bad=1,
        comm_watchdog_ok=True,
    )


@dataclass
class Feeds:
    """The two feeds the console reads, as the RPC layer would publish into them."""

    safety: Feed[SafetySnapshot]
    cell: Feed[CellStatus]


@dataclass
class RunningConsole:
    """The console served by a real uvicorn on a loopback port."""

    base_url: str
    server: ConsoleServer
    serving: asyncio.Task[None]

    async def stop(self, timeout_s: float = 3.0) -> None:
        """Ask uvicorn to exit and wait for it, failing when shutdown hangs."""
        self.server.should_exit = True
        async with asyncio.timeout(timeout_s):
            await self.serving


# --- Fakes of the services the console relays to --------------------------------------------

# The sim cell's drives (`[canopen] nodes` by default): name and CANopen node id.
SIM_DRIVES: tuple[tuple[str, int], ...] = (("conveyor", 2), ("gripper", 3))

# The accounts of the sim identity store, with their sim passwords.
SIM_USERS: dict[str, tuple[str, frozenset[Role]]] = {
    "viewer": ("viewer-sim", frozenset({Role.VIEWER})),
    "op1": ("op1-sim", frozenset({Role.OPERATOR})),
    "op2": ("op2-sim", frozenset({Role.OPERATOR})),
    "sup1": ("sup1-sim", frozenset({Role.SUPERVISOR})),
    "admin": ("admin-sim", frozenset({Role.ADMIN})),
    "mes": ("mes-sim", frozenset({Role.MES})),
}
GENERIC_REFUSAL = "wrong user name or password"
SESSION_S = 8 * 3600
KNOWN_PROGRAMS = frozenset({1, 2, 3, 4, 5})


@dataclass(frozen=True)
class Call:
    """One call a fake received, with its arguments."""

    method: str
    args: tuple[object, ...]


class _Fake:
    """Records every call; raises ServiceUnavailable on every call while `down` is set."""

    def __init__(self) -> None:
        self.calls: list[Call] = []
        self.down = False
        self._heard = asyncio.Event()

    def _called(self, method: str, *args: object) -> None:
        self.calls.append(Call(method, args))
        self._heard.set()
        if self.down:
            raise ServiceUnavailable("the service's connection is gone: disconnected")

    def called(self, *methods: str) -> list[Call]:
        """The calls of the named methods, in order."""
        return [call for call in self.calls if call.method in methods]

    async def reached(self, method: str, count: int = 1) -> None:
        """Wait until `method` has been called `count` times (a request in flight got that far);
        no clock is read: the caller bounds the wait."""
        while len(self.called(method)) < count:
            self._heard.clear()
            await self._heard.wait()


class FakeIdentity(_Fake):
    """The identity service: verifies passwords, keeps sessions, can end them."""

    def __init__(self, clock: FakeClock, users: dict[str, tuple[str, frozenset[Role]]]) -> None:
        super().__init__()
        self.clock = clock
        self.users = dict(users)
        self.sessions: dict[str, Session] = {}
        # Sources the identity service's failed-login limit refuses now, with the wait.
        self.locked_sources: dict[str, int] = {}

    def password_ok(self, username: str, password: str) -> bool:
        """What the approval service checks at signing, with its own copy of the store."""
        user = self.users.get(username)
        return user is not None and secrets.compare_digest(user[0], password)

    def expire_all(self) -> None:
        """End every session, as inactivity or an administrator would."""
        self.sessions.clear()

    async def login(
        self, username: str, password: str, terminal: str, source: str = ""
    ) -> LoginResult:
        """Open a session for the right password, unless `source` is in `locked_sources`."""
        self._called("login", username, password, terminal, source)
        wait_s = self.locked_sources.get(source, 0)
        if wait_s:
            reason = f"too many failed logins from this client; try again in {wait_s} s"
            return LoginResult(ok=False, reason=reason, retry_after_s=wait_s)
        if not self.password_ok(username, password):
            return LoginResult(ok=False, reason=GENERIC_REFUSAL)
        session = Session(
            username=username,
            roles=self.users[username][1],
            token=secrets.token_urlsafe(24),
            expires_at_ns=self.clock.wall_ns() + SESSION_S * 1_000_000_000,
        )
        self.sessions[session.token] = session
        return LoginResult(ok=True, session=session)

    async def check(self, token: str, touch: bool = True) -> Session | None:
        """The session, or None once it ended (sessions here never idle out, touched or not)."""
        self._called("check", token, touch)
        return self.sessions.get(token)

    async def logout(self, token: str) -> None:
        """End the session."""
        self._called("logout", token)
        self.sessions.pop(token, None)


def approval_record(
    approval_id: str = "A1",
    *,
    requester: str = "op1",
    via: str = "web",
    state: ApprovalState = ApprovalState.PENDING,
    safety_then: SafetySnapshot | None = None,
    expires_in_s: int = 600,
    now_ns: int = LINK_SINCE_NS,
) -> ApprovalRecord:
    """A request to run program 3 for job J1, asked for by `requester`."""
    return ApprovalRecord(
        approval_id=approval_id,
        request=ApprovalRequest(
            action=ApprovalAction.RUN_PROGRAM,
            job_order_id="J1",
            program=3,
            runs=10,
            requester=Actor(service="web", person=requester, terminal="127.0.0.1#abc"),
            via=via,
        ),
        state=state,
        requested_at_ns=now_ns,
        expires_at_ns=now_ns + expires_in_s * 1_000_000_000,
        safety_then=safety_then or safe_snapshot(revision=4),
    )


def lease_info(lease_id: str = "L1") -> LeaseInfo:
    """A lease to run program 3 for up to 10 cycles."""
    return LeaseInfo(
        lease_id=lease_id,
        approval_id="A0",
        program=3,
        cycles_allowed=10,
        expires_at_ns=LINK_SINCE_NS + 600_000_000_000,
        holder="jobs",
    )


class FakeApprovalDesk(_Fake):
    """The approval desk: re-verifies the password, applies four-eyes, records decisions."""

    def __init__(self, identity: FakeIdentity, clock: FakeClock) -> None:
        super().__init__()
        self.identity = identity
        self.clock = clock
        self.records: dict[str, ApprovalRecord] = {}
        self.lease_list: dict[str, LeaseInfo] = {}

    @property
    def signatures(self) -> list[Signature]:
        """Every signature relayed to the desk, in order."""
        return [
            arg
            for call in self.called("sign", "revoke_lease")
            for arg in call.args
            if isinstance(arg, Signature)
        ]

    async def pending(self) -> list[ApprovalRecord]:
        """The pending requests."""
        self._called("pending")
        return [r for r in self.records.values() if r.state is ApprovalState.PENDING]

    async def get(self, approval_id: str) -> ApprovalRecord | None:
        """One request."""
        self._called("get", approval_id)
        return self.records.get(approval_id)

    async def sign(self, approval_id: str, signature: Signature) -> Decision:
        """Accept a right password from someone other than the requester."""
        self._called("sign", approval_id, signature)
        record = self.records.get(approval_id)
        if record is None:
            return Decision(False, f"no approval request {approval_id!r}")
        if not self.identity.password_ok(signature.username, signature.password):
            return Decision(False, "wrong password", record)
        if record.state is not ApprovalState.PENDING:
            return Decision(False, f"the request is {record.state.value}", record)
        if record.request.requester.person == signature.username:
            return Decision(False, "four-eyes: the requester may not approve", record)
        decided = dataclasses.replace(
            record,
            state=(
                ApprovalState.APPROVED if signature.meaning == "approve" else ApprovalState.REJECTED
            ),
            decided_by=signature.username,
            decided_at_ns=self.clock.wall_ns(),
            meaning=signature.meaning,
            comment=signature.comment,
        )
        self.records[approval_id] = decided
        return Decision(True, "signed", decided)

    async def leases(self) -> list[LeaseInfo]:
        """The leases in force."""
        self._called("leases")
        return list(self.lease_list.values())

    async def revoke_lease(self, lease_id: str, signature: Signature) -> tuple[bool, str]:
        """End a lease on a right password."""
        self._called("revoke_lease", lease_id, signature)
        if lease_id not in self.lease_list:
            return False, "no such lease"
        if not self.identity.password_ok(signature.username, signature.password):
            return False, "wrong password"
        del self.lease_list[lease_id]
        return True, "revoked"


# The fake's state machine: transition → (states it is allowed from, the state it leads to).
_MOVES: dict[Transition, tuple[frozenset[JobState], JobState, JobSubstate]] = {
    Transition.START: (
        frozenset({JobState.NOT_ALLOWED_TO_START}),
        JobState.ALLOWED_TO_START,
        JobSubstate.WAITING,
    ),
    Transition.REVOKE_START: (
        frozenset({JobState.ALLOWED_TO_START}),
        JobState.NOT_ALLOWED_TO_START,
        JobSubstate.NONE,
    ),
    Transition.PAUSE: (frozenset({JobState.RUNNING}), JobState.INTERRUPTED, JobSubstate.HELD),
    Transition.RESUME: (frozenset({JobState.INTERRUPTED}), JobState.RUNNING, JobSubstate.NONE),
    Transition.STOP: (
        frozenset({JobState.RUNNING, JobState.INTERRUPTED}),
        JobState.ENDED,
        JobSubstate.NONE,
    ),
    Transition.ABORT: (
        frozenset({JobState.RUNNING, JobState.INTERRUPTED, JobState.ALLOWED_TO_START}),
        JobState.ABORTED,
        JobSubstate.NONE,
    ),
    Transition.CANCEL: (
        frozenset({JobState.NOT_ALLOWED_TO_START, JobState.ALLOWED_TO_START}),
        JobState.ABORTED,
        JobSubstate.NONE,
    ),
    Transition.CLEAR: (
        frozenset({JobState.ENDED, JobState.ABORTED}),
        JobState.ENDED,
        JobSubstate.NONE,
    ),
}


class FakeJobOrders(_Fake):
    """The jobs service: validates programs, moves jobs through a small ISA-95 machine."""

    MUTATING = (
        "submit",
        "update",
        "control",
        "cell_stopped",
        "request_fault_reset",
        "request_drive_action",
    )

    def __init__(self, clock: FakeClock) -> None:
        super().__init__()
        self.clock = clock
        self.jobs: dict[str, JobStatus] = {}
        # While an Event, `cell_stopped` answers only once it is set: a frozen jobs service.
        self.cell_stopped_gate: asyncio.Event | None = None
        # What the approval service says to a fault-reset request: accepted, or why not.
        self.fault_reset_refusal = ""

    @property
    def changes(self) -> list[Call]:
        """The calls that could have changed something."""
        return self.called(*self.MUTATING)

    def put(self, job: JobStatus) -> None:
        """Make a job exist in whatever state a test needs."""
        self.jobs[job.order.job_order_id] = job

    def _change(
        self, job: JobStatus, state: JobState, substate: JobSubstate, actor: Actor, reason: str
    ) -> JobStatus:
        entry = StateChange(self.clock.wall_ns(), state, substate, reason, actor)
        return dataclasses.replace(
            job, state=state, substate=substate, history=(*job.history, entry)
        )

    async def submit(self, actor: Actor, order: JobOrder, start: bool) -> TransitionResult:
        """Store (and maybe start) a job with a known program and a new id."""
        self._called("submit", actor, order, start)
        if order.program not in KNOWN_PROGRAMS:
            return TransitionResult(
                Refusal.INVALID_REQUEST, f"program {order.program} is not known", "program"
            )
        if order.job_order_id in self.jobs:
            return TransitionResult(
                Refusal.INVALID_REQUEST, "a job order with this id exists", "job_order_id"
            )
        job = self._change(
            JobStatus(order, JobState.NOT_ALLOWED_TO_START, JobSubstate.NONE),
            JobState.NOT_ALLOWED_TO_START,
            JobSubstate.NONE,
            actor,
            "stored",
        )
        if start:
            job = self._change(job, JobState.ALLOWED_TO_START, JobSubstate.WAITING, actor, "start")
        self.jobs[order.job_order_id] = job
        return TransitionResult(Refusal.NONE)

    async def update(self, actor: Actor, order: JobOrder) -> TransitionResult:
        """Not used by the console."""
        self._called("update", actor, order)
        return TransitionResult(Refusal.UNABLE_TO_ACCEPT, "not supported")

    async def control(
        self, actor: Actor, job_order_id: str, transition: Transition, reason: str = ""
    ) -> TransitionResult:
        """Move a job if its state allows it."""
        self._called("control", actor, job_order_id, transition, reason)
        job = self.jobs.get(job_order_id)
        if job is None or job.removed:
            return TransitionResult(Refusal.UNKNOWN_JOB_ORDER_ID, f"no job order {job_order_id!r}")
        allowed_from, state, substate = _MOVES[transition]
        if job.state not in allowed_from:
            return TransitionResult(
                Refusal.INVALID_STATE, f"{transition.value} is not allowed in {job.state.value}"
            )
        job = self._change(job, state, substate, actor, reason or transition.value)
        if transition in (Transition.CANCEL, Transition.CLEAR):
            job = dataclasses.replace(job, removed=True)
        self.jobs[job_order_id] = job
        return TransitionResult(Refusal.NONE)

    async def list(self) -> list[JobStatus]:
        """Every job."""
        self._called("list")
        return list(self.jobs.values())

    async def get(self, job_order_id: str) -> JobStatus | None:
        """One job."""
        self._called("get", job_order_id)
        return self.jobs.get(job_order_id)

    async def request_fault_reset(self, actor: Actor) -> tuple[TransitionResult, str]:
        """Files the request (an approval id) unless told to refuse it."""
        self._called("request_fault_reset", actor)
        if self.fault_reset_refusal:
            return TransitionResult(Refusal.UNABLE_TO_ACCEPT, self.fault_reset_refusal), ""
        return TransitionResult(Refusal.NONE, "fault reset asked (A-reset)"), "A-reset"

    async def request_drive_action(
        self, actor: Actor, action: DriveAction, drive: str
    ) -> tuple[TransitionResult, str]:
        """Files the request (an approval id) unless told to refuse it."""
        self._called("request_drive_action", actor, action, drive)
        if self.fault_reset_refusal:
            return TransitionResult(Refusal.UNABLE_TO_ACCEPT, self.fault_reset_refusal), ""
        return TransitionResult(Refusal.NONE, f"{action.value} asked (A-drive)"), "A-drive"

    async def cell_stopped(self, actor: Actor, reason: str) -> TransitionResult:
        """The running job goes Interrupted/Suspended saying who stopped the cell, as the
        sequencer does; with no job running there is nothing to record."""
        self._called("cell_stopped", actor, reason)
        if self.cell_stopped_gate is not None:
            await self.cell_stopped_gate.wait()
        job = next((j for j in self.jobs.values() if j.state is JobState.RUNNING), None)
        if job is None:
            return TransitionResult(Refusal.NONE, "no job was running; nothing to record")
        why = f"the cell was stopped by {actor.person} via {actor.service}: {reason}"
        job_id = job.order.job_order_id
        self.jobs[job_id] = self._change(
            job, JobState.INTERRUPTED, JobSubstate.SUSPENDED, actor, why
        )
        return TransitionResult(Refusal.NONE, f"job {job_id} is Interrupted (Suspended)")


class FakeStop(_Fake):
    """The PLC gateway's Stop grant: every stop is carried out unless a test says otherwise."""

    def __init__(self) -> None:
        super().__init__()
        self.result = CommandResult(CommandOutcome.ACCEPTED, "The robot stopped.", ledger_seq=7)
        # While an Event, `stop` answers only once it is set: a gateway that hangs.
        self.gate: asyncio.Event | None = None

    @property
    def actors(self) -> list[Actor]:
        """Whom each stop was asked for, in order."""
        return [call.args[0] for call in self.called("stop") if isinstance(call.args[0], Actor)]

    async def stop(self, actor: Actor, reason: str) -> CommandResult:
        """Stop the cycle: `result`."""
        self._called("stop", actor, reason)
        if self.gate is not None:
            await self.gate.wait()
        return self.result


def job_status(
    job_id: str = "J1",
    state: JobState = JobState.RUNNING,
    substate: JobSubstate = JobSubstate.NONE,
    *,
    program: int = 3,
    runs_planned: int = 10,
    runs_completed: int = 4,
    priority: int = 0,
) -> JobStatus:
    """A job in the given state, started at LINK_SINCE_NS."""
    return JobStatus(
        order=JobOrder(job_id, program, runs_planned, priority=priority, name=f"job {job_id}"),
        state=state,
        substate=substate,
        runs_completed=runs_completed,
        parts_good=runs_completed,
        parts_bad=0,
        started_at_ns=LINK_SINCE_NS,
        approval_id="A0",
    )


class FakeAlarms(_Fake):
    """An alarm service that lists what a test puts in and takes every action."""

    def __init__(self) -> None:
        super().__init__()
        self.alarms: list[AlarmInfo] = []
        self.entries: list[JournalEntry] = []

    async def active(self) -> list[AlarmInfo]:
        """The alarms put in."""
        self._called("active")
        return list(self.alarms)

    async def journal(self, query: JournalQuery) -> list[JournalEntry]:
        """The entries put in."""
        self._called("journal", query)
        return list(self.entries)

    async def kpis(self, from_ns: int, to_ns: int) -> AlarmKpis:
        """All zero."""
        self._called("kpis", from_ns, to_ns)
        return AlarmKpis(600.0, 0, 0.0, 0.0, 0.0, 0, 0, 0, 0.0, 0.0, (), ())

    async def act(
        self,
        key: str,
        action: AlarmAction,
        actor: Actor,
        roles: frozenset[Role],
        comment: str,
        duration_s: int,
        session_token: str = "",
    ) -> ActionResult:
        """Done, always."""
        self._called("act", key, action, actor, roles, comment, duration_s)
        return ActionResult(done=True)


class FakeAudit(_Fake):
    """The ledger reader: an empty ledger that verifies intact (test_audit.py fills its own)."""

    async def search(self, query: AuditQuery) -> list[AuditRecord]:
        """Nothing stored."""
        self._called("search", query)
        return []

    async def verify(self) -> AuditVerdict:
        """Intact."""
        self._called("verify")
        return AuditVerdict(ok=True, entries=0, first_bad_seq=None, reason="ok")


@dataclass
class Services:
    """The fakes behind one console app."""

    clock: FakeClock
    identity: FakeIdentity
    desk: FakeApprovalDesk
    jobs: FakeJobOrders
    alarms: FakeAlarms = field(default_factory=FakeAlarms)
    audit: FakeAudit = field(default_factory=FakeAudit)
    stop: FakeStop = field(default_factory=FakeStop)


@dataclass
class LoggedIn:
    """A client with a session: sends the CSRF token on every mutating call."""

    client: httpx.AsyncClient
    user: str
    csrf: str

    async def get(self, path: str, **kwargs: Any) -> httpx.Response:
        """GET with the session cookie."""
        return await self.client.get(path, **kwargs)

    async def post(self, path: str, json: object = None) -> httpx.Response:
        """POST with the session cookie and the CSRF header."""
        return await self.client.post(path, json=json, headers={"X-CSRF-Token": self.csrf})

    async def delete(self, path: str) -> httpx.Response:
        """DELETE with the session cookie and the CSRF header."""
        return await self.client.delete(path, headers={"X-CSRF-Token": self.csrf})

    async def take_seat(self) -> LoggedIn:
        """Take the control seat (signing, resuming and resets need it); fail if refused."""
        response = await self.post("/api/seat/take")
        assert response.status_code == 200, response.text
        assert response.json()["you_hold"] is True
        return self


async def log_in(client: httpx.AsyncClient, user: str) -> LoggedIn:
    """Log `user` in with their sim password; fail the test if that does not work."""
    response = await client.post(
        "/api/session", json={"username": user, "password": SIM_USERS[user][0]}
    )
    assert response.status_code == 200, response.text
    return LoggedIn(client, user, response.json()["csrf_token"])
