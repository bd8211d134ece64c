"""Alarm definitions as data: one frozen row per alarm point, consumed by the generic engine.

Every row names its source signal (a safety reason, a cell-status field, a supervisor event), the
condition on it, and how the point behaves (priority, delays, latching, suppression by mode).

Site overrides: a TOML table per alarm key, e.g.

    [alarms.overrides."safety.guard_door_open"]
    priority = "medium"
    off_delay_s = 2.0
    suppressed_in_modes = ["t1", "t2"]

is applied with `apply_overrides` (only the behaviour fields can change; the source and the
condition are code, so a config file cannot turn an alarm into a different signal). The settings
loader hands the tables to the alarms service, which applies them at start and refuses to start
on an unknown key or field.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from cell import (
    AlarmPriority,
    CellMode,
    CellStatus,
    DriveBoard,
    RobotMode,
    SafetyReason,
    SafetySnapshot,
)

MANUAL_MODES = frozenset({CellMode.T1, CellMode.T2})


@dataclass(frozen=True, slots=True)
class AlarmInputs:
    """Everything a condition may look at: the safety snapshot, the cell status, the
    supervisor events in force (service restarts, ledger-verify failures) and the drive board."""

    safety: SafetySnapshot
    status: CellStatus
    events: frozenset[str] = frozenset()
    # The CANopen gateway's board as mirrored; None where no drive feed is wired.
    drives: DriveBoard | None = None
    # The gateway stood behind `drives` within the data-age limit (judged on the alarm
    # service's clock); false: the board is the mirror's "lost" copy and says nothing.
    drives_live: bool = False


Condition = Callable[[AlarmInputs], bool]
Detail = Callable[[AlarmInputs], str]
PriorityOf = Callable[[AlarmInputs], AlarmPriority]


def _no_detail(_inputs: AlarmInputs) -> str:
    return ""


@dataclass(frozen=True, slots=True)
class AlarmDefinition:
    """One alarm point: where its signal comes from and how the alarm behaves."""

    key: str
    source: str
    condition: Condition
    priority: AlarmPriority
    text: str
    action: str
    on_delay_s: float = 0.0
    off_delay_s: float = 0.0
    # For analog sources (limit ± deadband to clear); every source today is boolean.
    deadband: float = 0.0
    latched: bool = False
    suppressed_in_modes: frozenset[CellMode] = frozenset()
    # Words added to the text at activation, e.g. the robot's fault code.
    detail: Detail = field(default=_no_detail)
    # The priority an activation takes from what raised it (a drive EMCY's error class);
    # None: always `priority`. A site override of the priority replaces it.
    priority_of: PriorityOf | None = None


def _reason(reason: SafetyReason) -> Condition:
    def present(inputs: AlarmInputs) -> bool:
        return reason in inputs.safety.reasons

    return present


def _event(name: str) -> Condition:
    def present(inputs: AlarmInputs) -> bool:
        return name in inputs.events

    return present


def _robot_fault(inputs: AlarmInputs) -> bool:
    status = inputs.status
    return status.link_up and (status.robot_mode is RobotMode.FAULT or status.faulted)


def _robot_fault_code(inputs: AlarmInputs) -> str:
    return f"code {inputs.status.robot_fault_code}"


_PROG_SEL_REFUSALS = {2: "invalid program", 3: "robot not ready"}


def _prog_sel_refused(inputs: AlarmInputs) -> bool:
    return inputs.status.link_up and inputs.status.prog_sel_status in _PROG_SEL_REFUSALS


def _prog_sel_detail(inputs: AlarmInputs) -> str:
    return _PROG_SEL_REFUSALS.get(inputs.status.prog_sel_status, "")


def _watchdog_lost(inputs: AlarmInputs) -> bool:
    # With the link down or the image untrusted (corrupt, refused) the watchdog bit is unknown,
    # not lost; the link or image alarm says that.
    status = inputs.status
    return status.link_up and status.known and not status.comm_watchdog_ok


def _manual_mode(inputs: AlarmInputs) -> bool:
    return inputs.safety.mode in MANUAL_MODES


def _manual_mode_detail(inputs: AlarmInputs) -> str:
    return inputs.safety.mode.value.upper()


def _restarted_services(inputs: AlarmInputs) -> str:
    prefix = "supervisor.service_restarted:"
    names = sorted(e.removeprefix(prefix) for e in inputs.events if e.startswith(prefix))
    return ", ".join(names)


def _stop_undelivered(inputs: AlarmInputs) -> bool:
    return inputs.status.stop_undelivered


_P = AlarmPriority
_INSPECT = "Inspect the cell, clear the cause, reset at the cell, then reset this alarm."
_LINK = (
    "Check the PLC, its network cable and switch; the cell stays stopped until the link is back."
)


def _safety(
    reason: SafetyReason,
    priority: AlarmPriority,
    action: str,
    *,
    latched: bool = False,
    on_delay_s: float = 0.0,
    off_delay_s: float = 0.0,
    suppressed_in_modes: frozenset[CellMode] = frozenset(),
) -> AlarmDefinition:
    return AlarmDefinition(
        key=f"safety.{reason.value}",
        source=f"SafetySnapshot.reasons contains {reason.value}",
        condition=_reason(reason),
        priority=priority,
        text=reason.text,
        action=action,
        latched=latched,
        on_delay_s=on_delay_s,
        off_delay_s=off_delay_s,
        suppressed_in_modes=suppressed_in_modes,
    )


R = SafetyReason

# Order matters only as a tie-break: when several alarms go active in the same reading, the
# higher priority and then the earlier row is taken as the first-out (the likely root cause).
CELL_DEFINITIONS: tuple[AlarmDefinition, ...] = (
    _safety(R.ESTOP, _P.CRITICAL, "Find out why the e-stop was pressed. " + _INSPECT, latched=True),
    _safety(R.SAFETY_PLC_FAULT, _P.CRITICAL, "Call maintenance. " + _INSPECT, latched=True),
    _safety(
        R.GUARD_DOOR_OPEN,
        _P.HIGH,
        "Close the guard door. " + _INSPECT,
        latched=True,
        # The door bounces on its switch; the off-delay rides through the bounces.
        off_delay_s=1.0,
        # In T1/T2 someone is meant to be inside with the enabling device.
        suppressed_in_modes=MANUAL_MODES,
    ),
    _safety(
        R.GUARD_UNLOCKED,
        _P.HIGH,
        "Lock the guard door. " + _INSPECT,
        latched=True,
        off_delay_s=1.0,
        suppressed_in_modes=MANUAL_MODES,
    ),
    _safety(
        R.LIGHT_CURTAIN_INTERRUPTED,
        _P.HIGH,
        "Make sure nobody is in the cell. " + _INSPECT,
        latched=True,
        off_delay_s=1.0,
    ),
    # A one-poll blip of the link is not worth an operator's attention; a second is.
    _safety(R.LINK_DOWN, _P.HIGH, _LINK, on_delay_s=1.0, off_delay_s=1.0),
    _safety(R.DATA_STALE, _P.HIGH, _LINK, on_delay_s=0.5, off_delay_s=1.0),
    # Just after the link comes back the first polls see an unchanged heartbeat for a moment.
    _safety(
        R.PLC_HEARTBEAT_STALE,
        _P.HIGH,
        "Check the PLC: its program may have stopped.",
        on_delay_s=0.5,
    ),
    _safety(
        R.SAFETY_PLC_HEARTBEAT_STALE,
        _P.HIGH,
        "Check the safety PLC; call maintenance.",
        on_delay_s=0.5,
    ),
    _safety(
        R.IMAGE_CORRUPT, _P.HIGH, "Check the PLC program and the register map; call maintenance."
    ),
    _safety(R.STATUS_INVALID, _P.HIGH, "Check the PLC; its safety status is not valid."),
    _safety(R.MAP_VERSION_UNKNOWN, _P.HIGH, "The PLC program does not match this supervisor."),
    _safety(R.PLC_NOT_RUNNING, _P.HIGH, "Put the PLC back in RUN."),
    _safety(
        R.SUPERVISOR_HEARTBEAT_NOT_SEEN,
        _P.HIGH,
        "The PLC has stopped the cycle; check the supervisor's PLC link.",
        on_delay_s=1.0,
    ),
    _safety(R.SAFETY_RESET_REQUIRED, _P.MEDIUM, "Press the safety reset button at the cell."),
    _safety(R.SAFE_OUTPUTS_OFF, _P.MEDIUM, "Drive power is off; clear the stop and reset."),
    _safety(R.MODE_UNKNOWN, _P.MEDIUM, "Check the mode selector switch."),
    _safety(R.MUTING_ACTIVE, _P.LOW, "Check that muting is expected right now."),
    # The supervisor's own copy of the safety state is out of date: it withholds every start.
    _safety(
        R.STREAM_LOST,
        _P.HIGH,
        "The supervisor cannot see the cell's safety state and withholds every start; check "
        "the gateways.plc service (its log) and the launcher.",
        off_delay_s=1.0,
    ),
    _safety(
        R.PLC_READ_REFUSED,
        _P.HIGH,
        "The PLC answers but refuses the status block; check the PLC program's Modbus (or OPC "
        "UA) server and the register map.",
        on_delay_s=0.5,
    ),
    # Reads fail now and then: safety reads not ok between them; raised only if it goes on.
    _safety(
        R.LINK_UNSTEADY,
        _P.MEDIUM,
        "Reads from the PLC keep failing now and then; check the network to the PLC and the "
        "load on the PLC's Modbus (or OPC UA) server.",
        on_delay_s=2.0,
        off_delay_s=1.0,
    ),
    AlarmDefinition(
        key="robot.fault",
        source="CellStatus.robot_mode == fault or CellStatus.faulted",
        condition=_robot_fault,
        priority=_P.HIGH,
        text="Robot fault",
        action="Read the fault on the teach pendant, clear its cause, then request a fault reset.",
        detail=_robot_fault_code,
    ),
    AlarmDefinition(
        key="cell.program_select_refused",
        source="CellStatus.prog_sel_status in (2 rejected-invalid, 3 rejected-not-ready)",
        condition=_prog_sel_refused,
        priority=_P.MEDIUM,
        text="Program selection refused by the PLC",
        action="Check the program number and that the robot is idle and ready.",
        detail=_prog_sel_detail,
    ),
    AlarmDefinition(
        key="cell.comm_watchdog_lost",
        source="CellStatus.comm_watchdog_ok is false while the link is up",
        condition=_watchdog_lost,
        priority=_P.HIGH,
        text="PLC communication watchdog lost",
        action="The PLC stops the cycle itself; check the supervisor's PLC gateway.",
        # The bit needs one watchdog period to come up after the link does.
        on_delay_s=1.0,
    ),
    AlarmDefinition(
        key="cell.stop_not_delivered",
        source="CellStatus.stop_undelivered (a stop could not be written to the PLC)",
        condition=_stop_undelivered,
        priority=_P.HIGH,
        text="A stop could not be sent to the PLC",
        action="Stop the cell at its own panel; check the PLC link.",
    ),
    AlarmDefinition(
        key="cell.manual_mode",
        source="SafetySnapshot.mode is t1 or t2 (the mode selector switch)",
        condition=_manual_mode,
        priority=_P.LOW,
        text="Cell switched to manual mode",
        action="Someone may be inside the cell with the enabling device; automatic jobs cannot "
        "run until the switch is back on AUTO.",
        detail=_manual_mode_detail,
    ),
)

# The drive rows (alarms._drivedefs) go between these and the supervisor's own.
SUPERVISOR_DEFINITIONS: tuple[AlarmDefinition, ...] = (
    AlarmDefinition(
        key="supervisor.service_restarted",
        source="supervisor event supervisor.service_restarted (launcher)",
        condition=_event("supervisor.service_restarted"),
        priority=_P.MEDIUM,
        text="A supervisor service restarted",
        action="Read the service log; repeated restarts need maintenance.",
        detail=_restarted_services,
    ),
    AlarmDefinition(
        key="supervisor.ledger_verify_failed",
        source="supervisor event supervisor.ledger_verify_failed (cell audit verify)",
        condition=_event("supervisor.ledger_verify_failed"),
        priority=_P.HIGH,
        text="Audit ledger verification failed",
        action="Keep the ledger file as evidence and call the system owner.",
        latched=True,
    ),
)

# The rows that do not depend on the configured drives (`definitions_for` adds those).
DEFINITIONS = CELL_DEFINITIONS + SUPERVISOR_DEFINITIONS

_OVERRIDABLE = {
    "priority",
    "text",
    "action",
    "on_delay_s",
    "off_delay_s",
    "deadband",
    "latched",
    "suppressed_in_modes",
}


def apply_overrides(
    definitions: tuple[AlarmDefinition, ...], overrides: Mapping[str, Mapping[str, object]]
) -> tuple[AlarmDefinition, ...]:
    """The definitions with a site's overrides applied; an unknown key or field is an error."""
    by_key = {d.key: d for d in definitions}
    unknown = sorted(set(overrides) - set(by_key))
    if unknown:
        raise ValueError(f"overrides for alarms that do not exist: {', '.join(unknown)}")
    changed = dict(by_key)
    for key, fields in overrides.items():
        bad = sorted(set(fields) - _OVERRIDABLE)
        if bad:
            raise ValueError(f"alarm {key}: these fields cannot be overridden: {', '.join(bad)}")
        typed = _typed(key, fields)
        if "priority" in typed:
            typed["priority_of"] = None  # the site fixes the priority of every activation
        changed[key] = dataclasses.replace(by_key[key], **typed)
    return tuple(changed[d.key] for d in definitions)


def _typed(key: str, fields: Mapping[str, object]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in fields.items():
        try:
            if name == "priority":
                out[name] = AlarmPriority(str(value))
            elif name == "suppressed_in_modes":
                if not isinstance(value, list | tuple):
                    raise ValueError("a list of modes")
                out[name] = frozenset(CellMode(str(m)) for m in value)
            elif name == "latched":
                if not isinstance(value, bool):
                    raise ValueError("true or false")
                out[name] = value
            elif name in ("text", "action"):
                out[name] = str(value)
            else:
                seconds = float(value)  # type: ignore[arg-type]
                if seconds < 0:
                    raise ValueError("not negative")
                out[name] = seconds
        except (TypeError, ValueError) as err:
            raise ValueError(f"alarm {key}: bad {name} {value!r}: {err}") from err
    return out
