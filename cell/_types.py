"""Value types that cross service boundaries: frozen, typed, free of any wire format."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field


class CellMode(enum.Enum):
    """The operating mode reported by the safety controller."""

    UNKNOWN = "unknown"
    AUTO = "auto"
    T1 = "t1"
    T2 = "t2"


class StopCause(enum.Enum):
    """The PLC's reported cause of its last safety stop."""

    NONE = "none"
    ESTOP = "estop"
    GUARD = "guard"
    LIGHT_CURTAIN = "light_curtain"
    SAFETY_PLC_FAULT = "safety_plc_fault"
    COMMS = "comms"
    UNKNOWN = "unknown"


class SafetyReason(enum.Enum):
    """Every condition that makes a safety snapshot not ok, by name."""

    LINK_DOWN = "link_down"
    DATA_STALE = "data_stale"
    MAP_VERSION_UNKNOWN = "map_version_unknown"
    IMAGE_CORRUPT = "image_corrupt"
    STATUS_INVALID = "status_invalid"
    PLC_NOT_RUNNING = "plc_not_running"
    PLC_HEARTBEAT_STALE = "plc_heartbeat_stale"
    SAFETY_PLC_HEARTBEAT_STALE = "safety_plc_heartbeat_stale"
    ESTOP = "estop"
    GUARD_DOOR_OPEN = "guard_door_open"
    GUARD_UNLOCKED = "guard_unlocked"
    LIGHT_CURTAIN_INTERRUPTED = "light_curtain_interrupted"
    SAFETY_PLC_FAULT = "safety_plc_fault"
    SAFETY_RESET_REQUIRED = "safety_reset_required"
    SAFE_OUTPUTS_OFF = "safe_outputs_off"
    MUTING_ACTIVE = "muting_active"
    MODE_UNKNOWN = "mode_unknown"
    SUPERVISOR_HEARTBEAT_NOT_SEEN = "supervisor_heartbeat_not_seen"
    # The PLC answers, but refuses the status read (a Modbus exception, a Bad OPC UA status):
    # the link is up, the data is missing. The snapshot's `detail` names the refusal.
    PLC_READ_REFUSED = "plc_read_refused"
    # The data reads as trusted again, but a read failed or was untrusted less than the steady
    # time ago: a link that fails now and then is not believed between its failures.
    LINK_UNSTEADY = "plc_link_unsteady"
    # Set by a consumer, never by the gateway: its own copy of the safety state is older than the
    # data-age limit (the gateway froze, its push stream died, or it is restarting).
    STREAM_LOST = "safety_stream_lost"

    @property
    def untrusted_data(self) -> bool:
        """Whether this reason means the PLC's data itself cannot be trusted right now, so
        nothing it says (a robot reported stopped included) is evidence of the present."""
        return self in UNTRUSTED_DATA_REASONS

    @property
    def text(self) -> str:
        """The reason in words, for operators."""
        return _REASON_TEXT[self]


_REASON_TEXT = {
    SafetyReason.LINK_DOWN: "No link to the PLC",
    SafetyReason.DATA_STALE: "PLC data is too old",
    SafetyReason.MAP_VERSION_UNKNOWN: "PLC register map version is not supported",
    SafetyReason.IMAGE_CORRUPT: "PLC safety image is corrupt (inverse copy mismatch)",
    SafetyReason.STATUS_INVALID: "PLC marks its safety status as not valid",
    SafetyReason.PLC_NOT_RUNNING: "PLC is not in RUN",
    SafetyReason.PLC_HEARTBEAT_STALE: "PLC heartbeat has stopped",
    SafetyReason.SAFETY_PLC_HEARTBEAT_STALE: "Safety PLC heartbeat has stopped",
    SafetyReason.ESTOP: "Emergency stop pressed",
    SafetyReason.GUARD_DOOR_OPEN: "Guard door open",
    SafetyReason.GUARD_UNLOCKED: "Guard door not locked",
    SafetyReason.LIGHT_CURTAIN_INTERRUPTED: "Light curtain interrupted",
    SafetyReason.SAFETY_PLC_FAULT: "Safety PLC fault",
    SafetyReason.SAFETY_RESET_REQUIRED: (
        "Safety reset required (press the reset button at the cell)"
    ),
    SafetyReason.SAFE_OUTPUTS_OFF: "Safe outputs off (drive power removed)",
    SafetyReason.MUTING_ACTIVE: "Safety muting active",
    SafetyReason.MODE_UNKNOWN: "Operating mode unknown",
    SafetyReason.SUPERVISOR_HEARTBEAT_NOT_SEEN: "PLC does not see the supervisor heartbeat",
    SafetyReason.PLC_READ_REFUSED: "PLC refuses the status read",
    SafetyReason.LINK_UNSTEADY: "PLC link not yet steady after a failed read",
    SafetyReason.STREAM_LOST: "No current safety state from the PLC gateway",
}

UNTRUSTED_DATA_REASONS = frozenset(
    {
        SafetyReason.LINK_DOWN,
        SafetyReason.DATA_STALE,
        SafetyReason.MAP_VERSION_UNKNOWN,
        SafetyReason.IMAGE_CORRUPT,
        SafetyReason.STATUS_INVALID,
        SafetyReason.PLC_HEARTBEAT_STALE,
        SafetyReason.PLC_READ_REFUSED,
        SafetyReason.STREAM_LOST,
    }
)


@dataclass(frozen=True, slots=True)
class SafetySnapshot:
    """One reading of the safety state. Unknown is unsafe: `ok` is False unless proven safe."""

    revision: int
    ok: bool
    reasons: tuple[SafetyReason, ...]
    stop_cause: StopCause
    mode: CellMode
    age_ms: int
    source: str
    taken_at_ns: int
    event_counter: int
    link_up: bool
    # CLOCK_MONOTONIC (one clock for the whole host) when the gateway last stood behind this
    # snapshot: it re-sends it after every poll (and every poll period while a read hangs) with
    # this moved on, so every consumer treats one older than the data-age limit as SAFETY
    # UNKNOWN. `age_ms` is how old the PLC data was at that moment. 0: never checked.
    checked_at_mono_ns: int = 0
    # Specifics in words that the reasons cannot carry (the Modbus exception, how long a
    # consumer has heard nothing); "" when there are none.
    detail: str = ""

    @property
    def data_trusted(self) -> bool:
        """Whether the PLC data behind this snapshot is evidence of the present (it may still
        be unsafe): read, trusted and fresh when the gateway last checked it."""
        return self.checked_at_mono_ns > 0 and not any(r.untrusted_data for r in self.reasons)

    def silent_ms_at(self, now_mono_ns: int) -> int:
        """How long the gateway has not stood behind this snapshot at `now_mono_ns`."""
        if self.checked_at_mono_ns <= 0:
            return 0
        return max(0, (now_mono_ns - self.checked_at_mono_ns) // 1_000_000)

    def age_ms_at(self, now_mono_ns: int) -> int:
        """How old the PLC data behind this snapshot is at `now_mono_ns` (the live age)."""
        return self.age_ms + self.silent_ms_at(now_mono_ns)

    @classmethod
    def unknown(cls, source: str, taken_at_ns: int = 0) -> SafetySnapshot:
        """The snapshot before anything has been read: not ok, link down."""
        return cls(
            revision=0,
            ok=False,
            reasons=(SafetyReason.LINK_DOWN,),
            stop_cause=StopCause.UNKNOWN,
            mode=CellMode.UNKNOWN,
            age_ms=0,
            source=source,
            taken_at_ns=taken_at_ns,
            event_counter=0,
            link_up=False,
        )


class RobotMode(enum.Enum):
    """The robot's mode as the PLC reports it (register ROBOT_MODE)."""

    DISCONNECTED = "disconnected"
    POWER_OFF = "power_off"
    IDLE = "idle"
    RUNNING = "running"
    HELD = "held"
    FAULT = "fault"
    SAFETY_STOP = "safety_stop"
    MANUAL = "manual"


@dataclass(frozen=True, slots=True)
class CellStatus:
    """One reading of the cell's non-safety status."""

    revision: int
    link_up: bool
    link_since_ns: int
    plc_state: int
    robot_mode: RobotMode
    cmd_enabled: bool
    sys_ready: bool
    program_running: bool
    program_paused: bool
    held: bool
    faulted: bool
    at_home: bool
    motors_on: bool
    active_program: int
    cycle_count: int
    cycle_time_ms: int
    robot_fault_code: int
    gripper_state: int
    conveyor_state: int
    part_sensors: int
    parts_good: int
    parts_bad: int
    comm_watchdog_ok: bool
    age_ms: int
    prog_sel_status: int
    taken_at_ns: int
    # CLOCK_MONOTONIC when the read that produced these fields was sent; 0 when never read. It
    # moves only when a field changes, so a status read after a command is evidence of what
    # the command did.
    read_at_mono_ns: int = 0
    # Whether the fields come from a trusted PLC image; False when the link is down, the PLC
    # refuses the read or the image is corrupt (then every field reads as unknown, `link_up`
    # says whether the PLC still answers).
    known: bool = False
    # A stop could not be written to the PLC (no link) and nothing has since shown the robot
    # stopped: an operator must stop the cell at its own panel.
    stop_undelivered: bool = False

    @property
    def moving(self) -> bool:
        """Whether the PLC reports the robot running or holding a program."""
        return (
            self.robot_mode in (RobotMode.RUNNING, RobotMode.HELD)
            or self.program_running
            or self.program_paused
            or self.held
        )

    @classmethod
    def unknown(cls) -> CellStatus:
        """The status before anything has been read."""
        return cls(
            revision=0,
            link_up=False,
            link_since_ns=0,
            plc_state=0,
            robot_mode=RobotMode.DISCONNECTED,
            cmd_enabled=False,
            sys_ready=False,
            program_running=False,
            program_paused=False,
            held=False,
            faulted=False,
            at_home=False,
            motors_on=False,
            active_program=0,
            cycle_count=0,
            cycle_time_ms=0,
            robot_fault_code=0,
            gripper_state=0,
            conveyor_state=0,
            part_sensors=0,
            parts_good=0,
            parts_bad=0,
            comm_watchdog_ok=False,
            age_ms=0,
            prog_sel_status=0,
            taken_at_ns=0,
        )


@dataclass(frozen=True, slots=True)
class Actor:
    """Who issues a request: the relaying service and the person behind it.

    `session` is the person's identity session, from which the service that acts resolves the
    person itself; it is never logged, stored or shown (no repr, not compared)."""

    service: str
    person: str = ""
    terminal: str = ""
    session: str = field(default="", repr=False, compare=False)


class CommandKind(enum.Enum):
    """The cell commands a CellCommand can carry."""

    SELECT_PROGRAM = "select_program"
    START = "start"
    HOLD = "hold"
    RESUME = "resume"
    STOP = "stop"
    HOME = "home"
    FAULT_RESET = "fault_reset"


@dataclass(frozen=True, slots=True)
class CommandFrame:
    """The frame every moving command carries; the gateway checks it at execution time."""

    seq: int
    issued_ns: int
    deadline_ns: int
    mode: CellMode
    source: Actor
    approval_id: str
    safety_revision: int
    speed_override_pct: int = 100


class CommandOutcome(enum.Enum):
    """What became of a command."""

    ACCEPTED = "accepted"
    REJECTED_LATE = "rejected_late"
    REJECTED_REPLAYED = "rejected_replayed"
    REJECTED_STALE_SAFETY = "rejected_stale_safety"
    REJECTED_WRONG_MODE = "rejected_wrong_mode"
    REJECTED_UNSAFE = "rejected_unsafe"
    REJECTED_NOT_READY = "rejected_not_ready"
    REFUSED_BY_PLC = "refused_by_plc"
    LINK_DOWN = "link_down"
    ACK_TIMEOUT = "ack_timeout"
    INVALID = "invalid"
    REJECTED_AUDIT_UNAVAILABLE = "rejected_audit_unavailable"


@dataclass(frozen=True, slots=True)
class CommandResult:
    """The answer to a command; `accepted` is the only success."""

    outcome: CommandOutcome
    detail: str
    plc_result: int = 0
    modbus_exception_code: int = 0
    ledger_seq: int = 0

    @property
    def accepted(self) -> bool:
        """True when the PLC carried the command out."""
        return self.outcome is CommandOutcome.ACCEPTED


@dataclass(frozen=True, slots=True)
class AuditEntryDraft:
    """An audit entry as a service writes it; its writer adds the service name and the time."""

    action: str
    result: str
    person: str = ""
    parameters: dict[str, object] = field(default_factory=dict)
    cell_mode: str = ""
    safety_revision: int = 0
    approval_id: str = ""
