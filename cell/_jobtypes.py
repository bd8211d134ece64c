"""Job orders (ISA-95 Job Control, OPC 10031-4 as used by OPC 40001-3): the values that cross
process boundaries between the MES bridge, the web console and the jobs service."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from cell._types import Actor


class JobState(enum.Enum):
    """The six ISA-95 job order states; `number` is the spec's StateNumber."""

    NOT_ALLOWED_TO_START = "NotAllowedToStart"
    ALLOWED_TO_START = "AllowedToStart"
    RUNNING = "Running"
    INTERRUPTED = "Interrupted"
    ENDED = "Ended"
    ABORTED = "Aborted"

    @property
    def number(self) -> int:
        """The ISA-95 StateNumber (1..6)."""
        return list(JobState).index(self) + 1


class JobSubstate(enum.Enum):
    """AllowedToStart is waiting (for approval) or ready; Interrupted is held or suspended."""

    NONE = ""
    WAITING = "Waiting"
    READY = "Ready"
    HELD = "Held"
    SUSPENDED = "Suspended"


class JobResult(enum.Enum):
    """How a job ended."""

    UNKNOWN = "unknown"
    SUCCESSFUL = "successful"
    UNSUCCESSFUL = "unsuccessful"


class Transition(enum.Enum):
    """The ISA-95 JobOrderControl methods."""

    STORE = "Store"
    STORE_AND_START = "StoreAndStart"
    UPDATE = "Update"
    START = "Start"
    REVOKE_START = "RevokeStart"
    PAUSE = "Pause"
    RESUME = "Resume"
    STOP = "Stop"
    ABORT = "Abort"
    CANCEL = "Cancel"
    CLEAR = "Clear"


class Refusal(enum.Enum):
    """Why a transition was refused; `return_status` gives the ISA-95 ReturnStatus bits."""

    NONE = "none"
    UNKNOWN_JOB_ORDER_ID = "unknown_job_order_id"
    INVALID_STATE = "invalid_state"
    UNABLE_TO_ACCEPT = "unable_to_accept"
    INVALID_REQUEST = "invalid_request"

    @property
    def return_status(self) -> int:
        """ISA-95 ReturnStatus (OPC 10031-4 Annex B.2): bit 0 no error, 1 unknown job order id,
        3 invalid job order status, 4 unable to accept, 32 invalid request."""
        return {
            Refusal.NONE: 1 << 0,
            Refusal.UNKNOWN_JOB_ORDER_ID: 1 << 1,
            Refusal.INVALID_STATE: 1 << 3,
            Refusal.UNABLE_TO_ACCEPT: 1 << 4,
            Refusal.INVALID_REQUEST: 1 << 32,
        }[self]


@dataclass(frozen=True, slots=True)
class JobParameter:
    """A free job order parameter (ISA95ParameterDataType, the value as text)."""

    key: str
    value: str
    unit: str = ""


@dataclass(frozen=True, slots=True)
class JobOrder:
    """What the MES or an operator asks the cell to do. Validated by the jobs service."""

    job_order_id: str
    program: int
    runs_planned: int
    priority: int = 0
    start_time_ns: int = 0
    end_time_ns: int = 0
    name: str = ""
    parameters: tuple[JobParameter, ...] = ()


@dataclass(frozen=True, slots=True)
class StateChange:
    """One entry of a job's history: when, into which state, why, and who asked."""

    at_ns: int
    state: JobState
    substate: JobSubstate
    reason: str
    actor: Actor


@dataclass(frozen=True, slots=True)
class JobStatus:
    """A job order with its state, its results so far and its history."""

    order: JobOrder
    state: JobState
    substate: JobSubstate
    runs_completed: int = 0
    parts_good: int = 0
    parts_bad: int = 0
    result: JobResult = JobResult.UNKNOWN
    started_at_ns: int = 0
    ended_at_ns: int = 0
    approval_id: str = ""
    history: tuple[StateChange, ...] = field(default_factory=tuple)
    # Cancel and Clear take a job off the JobOrderList; its record stays for results and audit.
    removed: bool = False


@dataclass(frozen=True, slots=True)
class TransitionResult:
    """The answer to a job transition; `refusal` NONE means it was done."""

    refusal: Refusal
    detail: str = ""
    field_name: str = ""

    @property
    def ok(self) -> bool:
        """True when the transition was carried out."""
        return self.refusal is Refusal.NONE


@dataclass(frozen=True, slots=True)
class JobOrderLimits:
    """What the jobs service accepts in a job order; the web form and the MES bridge show them.

    Text limits count UTF-8 bytes (an ASCII character is one byte; "é" two, "😀" four), so a job
    order's encoding has a bound, and so has the MES's JobOrderList of `job_orders_max` of them:
    the MES server sizes its transport from these (gateways/mes/_transport.py)."""

    id_max_bytes: int = 64
    runs_planned_max: int = 100_000
    priority_min: int = -32_768  # ISA-95 Priority is an Int16
    priority_max: int = 32_767
    name_max_bytes: int = 200
    parameters_max: int = 32
    parameter_text_max_bytes: int = 256
    # MaxDownloadableJobOrders: the job orders the cell keeps in its list at once.
    job_orders_max: int = 1000


JOB_ORDER_LIMITS = JobOrderLimits()
