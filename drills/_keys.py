"""The keys of a drill file: which TOML key builds which model class, and the allowed values.

One table read by the parser (`_parse.py`) and the generated reference (`_reference.py`), so
what the docs say a file may contain is what the parser accepts.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from cell import AlarmState, JobSubstate, SafetyReason
from drills._model import (
    APPROVAL_STATES,
    DEFAULT_WITHIN_MS,
    DRIVE_CALLS,
    JOB_CALLS,
    JOB_STATES,
    MES_CALLS,
    ROBOT_MODES,
    SERVICES,
    SIM_USERS,
    AlarmIs,
    ApprovalIs,
    Approve,
    Clear,
    ConsoleShows,
    CreateJob,
    DriveCall,
    FaultReset,
    Inject,
    JobCall,
    JobIs,
    JobSpec,
    Kill,
    LedgerHas,
    MesCall,
    NoCommand,
    OpcuaEventSeen,
    ResetAlarm,
    RobotIs,
    SafetyIs,
    Setup,
    Stop,
    Wait,
)
from mockplc import DRIVE_NAMES

# The `mes` calls that store a new job order (so its id is known to later steps), and the two
# moves of the runner's OPC UA link, which concern no job.
MES_STORE_CALLS = ("Store", "StoreAndStart")
MES_LINK_CALLS = ("Disconnect", "Connect")


class ValueForm(enum.Enum):
    """How a step key's TOML value maps onto its model class."""

    SCALAR = "scalar"  # `inject = "estop"`: the value is the class's first field
    TABLE = "table"  # `job_call = {id, call, as}`: the table's keys are the class's fields
    WRAPPED = "wrapped"  # `job = {id, ...}`: the value is the table of the class's one field
    FLAG = "flag"  # `no_command = true`: a class without fields


@dataclass(frozen=True, slots=True)
class StepKind:
    """One action or expectation key and the model class it builds."""

    key: str
    cls: type[Any]
    form: ValueForm
    # A key beside it in the step that fills the class's second field (`args` for `inject`).
    sibling: str = ""


ACTIONS: tuple[StepKind, ...] = (
    StepKind("inject", Inject, ValueForm.SCALAR, sibling="args"),
    StepKind("clear", Clear, ValueForm.SCALAR),
    StepKind("wait_ms", Wait, ValueForm.SCALAR),
    StepKind("job", CreateJob, ValueForm.WRAPPED),
    StepKind("job_call", JobCall, ValueForm.TABLE),
    StepKind("approve", Approve, ValueForm.SCALAR),
    StepKind("stop", Stop, ValueForm.SCALAR),
    StepKind("fault_reset", FaultReset, ValueForm.SCALAR),
    StepKind("drive_call", DriveCall, ValueForm.TABLE),
    StepKind("reset_alarm", ResetAlarm, ValueForm.TABLE),
    StepKind("kill", Kill, ValueForm.SCALAR),
    StepKind("mes", MesCall, ValueForm.TABLE),
)

EXPECTATIONS: tuple[StepKind, ...] = (
    StepKind("safety", SafetyIs, ValueForm.TABLE),
    StepKind("alarm", AlarmIs, ValueForm.TABLE),
    StepKind("job", JobIs, ValueForm.TABLE),
    StepKind("approval", ApprovalIs, ValueForm.TABLE),
    StepKind("no_command", NoCommand, ValueForm.FLAG),
    StepKind("robot", RobotIs, ValueForm.TABLE),
    StepKind("ledger", LedgerHas, ValueForm.TABLE),
    StepKind("opcua_event", OpcuaEventSeen, ValueForm.TABLE),
    StepKind("console", ConsoleShows, ValueForm.TABLE),
)

ACTIONS_BY_KEY = {kind.key: kind for kind in ACTIONS}
EXPECTATIONS_BY_KEY = {kind.key: kind for kind in EXPECTATIONS}


@dataclass(frozen=True, slots=True)
class PlainKey:
    """A key of the file or of a step that is not a model field (`name`, `within_ms`)."""

    key: str
    type_name: str
    doc: str
    required: bool = False
    default: str = ""
    minimum: int | None = None


TOP_KEYS: tuple[PlainKey, ...] = (
    PlainKey("name", "string", "the drill's name, unique among the drills run together", True),
    PlainKey("description", "string", "what the drill shows, for the report", True),
    PlainKey("setup", "table", "what the runner prepares before step 1 (see below)"),
    PlainKey("steps", "array of tables", "the steps, `[[steps]]`, run in file order", True),
)

STEP_KEYS: tuple[PlainKey, ...] = (
    PlainKey("text", "string", "shown in the progress lines and the report", default='""'),
    PlainKey(
        "expect",
        "table",
        "one expectation (see Expectations); a step is an action or an expectation",
    ),
    PlainKey(
        "within_ms",
        "integer",
        "expectations only: must hold at some look within this time of the step's cause",
        default=str(DEFAULT_WITHIN_MS),
        minimum=1,
    ),
    PlainKey(
        "for_ms",
        "integer",
        "expectations only, instead of `within_ms`: must hold at every look for this long "
        "from the step's start",
        minimum=1,
    ),
    PlainKey("args", "table", "`inject` only: the fault kind's arguments by name", default="{}"),
)
STEP_KEYS_BY_KEY = {key.key: key for key in STEP_KEYS}

# Allowed values of string fields, by (class, field name); for an array, of each element.
_USERS = tuple(SIM_USERS)
CHOICES: dict[tuple[type[Any], str], tuple[str, ...]] = {
    (Setup, "requester"): _USERS,
    (Setup, "approver"): _USERS,
    (JobCall, "call"): JOB_CALLS,
    (JobCall, "user"): _USERS,
    (Approve, "user"): _USERS,
    (Stop, "user"): _USERS,
    (FaultReset, "user"): _USERS,
    (DriveCall, "drive"): DRIVE_NAMES,
    (DriveCall, "call"): DRIVE_CALLS,
    (DriveCall, "user"): _USERS,
    (ResetAlarm, "user"): _USERS,
    (Kill, "service"): SERVICES,
    (MesCall, "call"): MES_CALLS,
    (SafetyIs, "reasons"): tuple(reason.value for reason in SafetyReason),
    (AlarmIs, "state"): tuple(state.value for state in AlarmState),
    (JobIs, "state"): JOB_STATES,
    (JobIs, "substate"): tuple(sub.value for sub in JobSubstate if sub.value),
    (ApprovalIs, "state"): APPROVAL_STATES,
    (RobotIs, "mode"): tuple(ROBOT_MODES),
    (OpcuaEventSeen, "state"): JOB_STATES,
}


def key_of(spec: dataclasses.Field[Any]) -> str:
    """The TOML key of a model field (its `key` metadata, else its name)."""
    return str(spec.metadata.get("key", spec.name))


def is_required(spec: dataclasses.Field[Any]) -> bool:
    """Whether a drill file must give the field."""
    return spec.default is dataclasses.MISSING and spec.default_factory is dataclasses.MISSING


_HINTS: dict[type[Any], dict[str, Any]] = {}


def hints_of(cls: type[Any]) -> dict[str, Any]:
    """The resolved type of each field of a model class."""
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


def without_none(hint: Any) -> Any:
    """`X | None` as X: TOML has no null, so a left-out key is the None."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        rest = [arg for arg in typing.get_args(hint) if arg is not type(None)]
        if len(rest) == 1:
            return rest[0]
    return hint


def is_mapping(hint: Any) -> bool:
    """Whether a field's type is a table of free keys (`inject`'s `args`)."""
    return typing.get_origin(hint) in (Mapping, dict)


def type_name(hint: Any) -> str:
    """A field's type in a drill file's words."""
    hint = without_none(hint)
    if hint is bool:
        return "boolean"
    if hint is int:
        return "integer"
    if hint is str:
        return "string"
    if typing.get_origin(hint) is tuple:
        return "array of strings"
    if is_mapping(hint):
        return "table"
    if hint is JobSpec:
        return "table (job order)"
    if dataclasses.is_dataclass(hint):
        return "table"
    return str(hint)


_CREATED = "a job created before this step"
_ALARM_KEY = "any: not checked before the run (the alarm table belongs to the alarms service)"

# What the reference says a field allows beyond its type, where the parser checks more than
# CHOICES and `minimum` (or, for alarm keys, deliberately less).
ALLOWED_NOTES: dict[tuple[type[Any], str], str] = {
    (Setup, "approver"): "another person than `requester` when `job` is given",
    (Inject, "kind"): "a fault kind (see Fault kinds)",
    (Inject, "args"): "the kind's arguments (see Fault kinds)",
    (Clear, "kind"): 'a fault kind that is not momentary, or "all"',
    (JobSpec, "id"): "unique among the job steps of the drill",
    (JobCall, "id"): _CREATED,
    (JobIs, "id"): _CREATED,
    (OpcuaEventSeen, "job"): _CREATED,
    (MesCall, "job"): "required unless `call` is " + " or ".join(MES_LINK_CALLS),
    (AlarmIs, "key"): _ALARM_KEY,
    (ResetAlarm, "key"): _ALARM_KEY,
}
