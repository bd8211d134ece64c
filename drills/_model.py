"""What a drill file says, as typed values: the drill, its setup, its steps.

Every field is declared once here, with its meaning in `metadata["doc"]`; the parser
(`_parse.py`) checks a file against these declarations and the reference in docs/drills.md is
generated from them (`_reference.py`). A drill is data: it names fault kinds, users, jobs and
expectations, never code to run.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field

DEFAULT_WITHIN_MS = 1000

# The sim's accounts (cell/approval/_identity.py SIM_USERS); passwords are `<user>-sim`.
SIM_USERS = ("op1", "op2", "sup1", "admin", "viewer", "mes")

# The services `kill` may name: the launcher's children, as run.json and the logs name them.
SERVICES = (
    "cell.audit",
    "gateways.plc",
    "gateways.canopen",
    "cell.approval",
    "jobs",
    "alarms",
    "gateways.mes",
    "web",
)

# ROBOT_MODE (register 20) by name, as `expect.robot.mode` takes it.
ROBOT_MODES = {
    "disconnected": 0,
    "power-off": 1,
    "idle": 2,
    "running": 3,
    "held": 4,
    "fault": 5,
    "safety-stop": 6,
    "manual": 7,
}

# Job states as the HTTP API and the MES name them (DESIGN §6).
JOB_STATES = (
    "NotAllowedToStart",
    "AllowedToStart",
    "Running",
    "Interrupted",
    "Ended",
    "Aborted",
)

# Approval states (cell/_approvaltypes.py ApprovalState).
APPROVAL_STATES = (
    "pending",
    "approved",
    "rejected",
    "expired",
    "cancelled",
    "executed",
    "failed",
    "executing",
)

# The job transitions a `job_call` step may ask for over the HTTP API.
# The drive requests of the console (`POST /api/drives/{name}/{call}`), each behind approval.
DRIVE_CALLS = ("enable", "disable", "fault-reset")
JOB_CALLS = ("start", "revoke-start", "pause", "resume", "stop", "abort", "cancel", "clear")

# The OPC UA calls a `mes` step may make, and the two link moves of the runner's client.
MES_CALLS = ("Store", "StoreAndStart", "Start", "Stop", "Abort", "Clear", "Disconnect", "Connect")


def doc(text: str, **extra: object) -> dict[str, object]:
    """Field metadata: the meaning of a drill-file key, for the parser's errors and the docs."""
    return {"doc": text, **extra}


# ----------------------------------------------------------------------------- setup


@dataclass(frozen=True, slots=True)
class JobSpec:
    """A job order as a drill names it; `id` is drill-local (the runner makes it unique)."""

    id: str = field(metadata=doc("job id within this drill; the runner appends a run suffix"))
    program: int = field(default=1, metadata=doc("robot program number (WorkMasterID)"))
    runs: int = field(default=1, metadata=doc("runs planned (cycles)", minimum=1))
    start: bool = field(default=True, metadata=doc("ask to start it at once (needs approval)"))
    priority: int = field(default=0, metadata=doc("job priority"))


@dataclass(frozen=True, slots=True)
class Setup:
    """What the runner prepares before the first step."""

    requester: str = field(default="op1", metadata=doc("who creates jobs (`job` steps)"))
    approver: str = field(default="op2", metadata=doc("who signs `[setup] job`'s approval"))
    job: JobSpec | None = field(
        default=None,
        metadata=doc("a job created, approved and seen running (mid-cycle) before step 1"),
    )
    fresh_cell: bool = field(
        default=False,
        metadata=doc("run this drill on a cell of its own, not the shared one"),
    )


# ----------------------------------------------------------------------------- actions


@dataclass(frozen=True, slots=True)
class Inject:
    """Inject a fault into the mock PLC (`inject = "KIND"`, `args = {...}`)."""

    kind: str = field(metadata=doc("a fault kind of the mock PLC (`cell mockplc kinds`)"))
    args: Mapping[str, int | float | str] = field(
        default_factory=dict, metadata=doc("the kind's arguments by name")
    )


@dataclass(frozen=True, slots=True)
class Clear:
    """Clear a fault (`clear = "KIND"`, or `"all"` for every fault)."""

    kind: str = field(metadata=doc('a fault kind, or "all"'))


@dataclass(frozen=True, slots=True)
class Wait:
    """Do nothing for a while (`wait_ms = N`)."""

    ms: int = field(metadata=doc("milliseconds", minimum=0))


@dataclass(frozen=True, slots=True)
class CreateJob:
    """Create a job as the setup's requester over the HTTP API (`job = {...}`)."""

    job: JobSpec = field(metadata=doc("the job order"))


@dataclass(frozen=True, slots=True)
class JobCall:
    """A job transition over the HTTP API (`job_call = {id, call, as}`)."""

    id: str = field(metadata=doc("drill-local job id"))
    call: str = field(metadata=doc("one of " + ", ".join(JOB_CALLS)))
    user: str = field(default="op1", metadata=doc("who asks (`as`)", key="as"))


@dataclass(frozen=True, slots=True)
class Approve:
    """Sign the drill's oldest pending approval as USER over the HTTP API (`approve = "USER"`)."""

    user: str = field(metadata=doc("the signer; the password is the sim's"))


@dataclass(frozen=True, slots=True)
class Stop:
    """Stop as USER: the console's cell stop (`stop = "USER"`)."""

    user: str = field(metadata=doc("who presses stop"))


@dataclass(frozen=True, slots=True)
class FaultReset:
    """Ask for the robot fault reset as USER over the HTTP API (`fault_reset = "USER"`)."""

    user: str = field(metadata=doc("who asks; a second person approves it"))


@dataclass(frozen=True, slots=True)
class DriveCall:
    """Ask for a drive action as USER over the HTTP API (`drive_call = {drive, call, as}`);
    it waits for a person's approval (`approve`), as the console's Drives panel does."""

    drive: str = field(metadata=doc("a drive of the simulated cell"))
    call: str = field(metadata=doc("one of " + ", ".join(DRIVE_CALLS)))
    user: str = field(default="op1", metadata=doc("who asks (`as`)", key="as"))


@dataclass(frozen=True, slots=True)
class ResetAlarm:
    """Reset a latched alarm over the HTTP API (`reset_alarm = {key, as}`)."""

    key: str = field(metadata=doc("alarm key"))
    user: str = field(default="sup1", metadata=doc("who resets (`as`)", key="as"))


@dataclass(frozen=True, slots=True)
class Kill:
    """SIGKILL one service of the cell (`kill = "SERVICE"`); the launcher restarts it."""

    service: str = field(metadata=doc("one of " + ", ".join(SERVICES)))


@dataclass(frozen=True, slots=True)
class MesCall:
    """An OPC UA call by the runner's client, as the sim's `mes` account (`mes = {call, job}`)."""

    call: str = field(metadata=doc("one of " + ", ".join(MES_CALLS)))
    job: JobSpec | None = field(default=None, metadata=doc("the job order it concerns"))


Action = (
    Inject
    | Clear
    | Wait
    | CreateJob
    | JobCall
    | Approve
    | Stop
    | FaultReset
    | DriveCall
    | ResetAlarm
    | Kill
    | MesCall
)


# ----------------------------------------------------------------------------- expectations


@dataclass(frozen=True, slots=True)
class SafetyIs:
    """The console's safety state (`/api/status` `safety`)."""

    ok: bool | None = field(default=None, metadata=doc("SAFETY OK or NOT OK"))
    reasons: tuple[str, ...] = field(
        default=(), metadata=doc("reasons that must all be listed (others may be too)")
    )


@dataclass(frozen=True, slots=True)
class AlarmIs:
    """An alarm as the console lists it (`/api/alarms`)."""

    key: str = field(metadata=doc("alarm key"))
    active: bool | None = field(default=None, metadata=doc("listed as active at all"))
    state: str | None = field(default=None, metadata=doc("the API's state name"))
    latched: bool | None = field(default=None, metadata=doc("latched until reset"))
    first_out: bool | None = field(default=None, metadata=doc("first out of the trip cascade"))


@dataclass(frozen=True, slots=True)
class JobIs:
    """A job as `/api/jobs/{id}` shows it."""

    id: str = field(metadata=doc("drill-local job id"))
    state: str | None = field(default=None, metadata=doc("one of " + ", ".join(JOB_STATES)))
    substate: str | None = field(default=None, metadata=doc("Waiting, Ready, Held, Suspended"))


@dataclass(frozen=True, slots=True)
class ApprovalIs:
    """The drill's newest approval request (`/api/approvals`)."""

    state: str | None = field(default=None, metadata=doc("one of " + ", ".join(APPROVAL_STATES)))
    refusal: str | None = field(default=None, metadata=doc("text its reason must contain"))


@dataclass(frozen=True, slots=True)
class NoCommand:
    """Nothing reached the PLC: CMD_SEQ unchanged and no new entry in the mock's own journal."""


@dataclass(frozen=True, slots=True)
class RobotIs:
    """The robot as the mock PLC reports it (ROBOT_MODE, read from the mock)."""

    mode: str = field(metadata=doc("one of " + ", ".join(ROBOT_MODES)))


@dataclass(frozen=True, slots=True)
class LedgerHas:
    """A ledger entry written since the drill began (`/api/audit`)."""

    action: str = field(metadata=doc("action name, or its start ending in `.`"))
    outcome: str | None = field(default=None, metadata=doc("text its result must contain"))


@dataclass(frozen=True, slots=True)
class OpcuaEventSeen:
    """A job status event seen by the runner's OPC UA client since the drill began."""

    job: str = field(metadata=doc("drill-local job id"))
    state: str = field(metadata=doc("one of " + ", ".join(JOB_STATES)))


@dataclass(frozen=True, slots=True)
class ConsoleShows:
    """The console's banner, from the HTTP API the page renders."""

    banner: str = field(metadata=doc("text the safety banner must contain"))


Expectation = (
    SafetyIs
    | AlarmIs
    | JobIs
    | ApprovalIs
    | NoCommand
    | RobotIs
    | LedgerHas
    | OpcuaEventSeen
    | ConsoleShows
)


class Holds(enum.Enum):
    """How an expectation is timed."""

    WITHIN = "within"  # true at some moment within `limit_ms` of the step's cause
    THROUGHOUT = "throughout"  # true at every look for `limit_ms` from the step's start


@dataclass(frozen=True, slots=True)
class Expect:
    """An expectation step: what must hold, and how it is timed."""

    what: Expectation
    holds: Holds = Holds.WITHIN
    limit_ms: int = DEFAULT_WITHIN_MS


@dataclass(frozen=True, slots=True)
class Step:
    """One step of a drill, with where it stands in its file."""

    index: int  # 1-based, in file order
    line: int  # the line of its `[[steps]]` header
    does: Action | Expect
    text: str = ""  # the step's optional `text`, shown in progress and the report


@dataclass(frozen=True, slots=True)
class Drill:
    """A drill file, checked."""

    name: str
    description: str
    file: str
    steps: tuple[Step, ...]
    setup: Setup = Setup()


# ----------------------------------------------------------------------------- errors


@dataclass(frozen=True, slots=True)
class Problem:
    """One thing wrong with a drill file, where it is."""

    file: str
    line: int | None
    key: str  # the dotted key, e.g. `steps[3].within_ms`; empty for a syntax error
    message: str

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line is not None else self.file
        return f"{where}: {self.key}: {self.message}" if self.key else f"{where}: {self.message}"


class DrillFileError(Exception):
    """Drill files that cannot run; nothing was touched. Carries every problem found."""

    def __init__(self, problems: list[Problem]) -> None:
        self.problems = problems
        super().__init__("\n".join(str(p) for p in problems))
