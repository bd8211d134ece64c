"""The drive alarm rows: made per configured drive (`[canopen] nodes`), fed by the drive board.

Each drive gets four rows, `drive.<name>.emcy`, `.heartbeat`, `.fault` and `.missing`, and the
board as a whole two, `drive.status_lost` and `drive.bus_down`. Whether the board can be
believed at all decides first: while the CANopen gateway is silent (the mirror's "lost" board)
only `drive.status_lost` stands, and while the gateway is up but its bus is not, only
`drive.bus_down`, instead of one alarm per drive that only repeats it.

Site overrides work on these rows as on the others (`[alarms.overrides."drive.gripper.emcy"]`);
a fixed priority given there replaces the one taken from the EMCY's error class.
"""

from __future__ import annotations

from alarms._definitions import (
    CELL_DEFINITIONS,
    SUPERVISOR_DEFINITIONS,
    AlarmDefinition,
    AlarmInputs,
    Condition,
    Detail,
    PriorityOf,
)
from cell import AlarmPriority, DriveSnapshot
from cell._drivetypes import NEVER_HEARD_MS

# CiA 301 error register (0x1001) bits.
_REGISTER_CURRENT = 0x02
_REGISTER_VOLTAGE = 0x04
_REGISTER_TEMPERATURE = 0x08
# CiA 301 error code classes (the code's high nibble) that threaten the drive or the load.
_SEVERE_CODE_CLASSES = frozenset({0x2, 0x3, 0x4})  # current, voltage, temperature


def emcy_priority(code: int, error_register: int) -> AlarmPriority:
    """The alarm priority of an EMCY: high for current, voltage and temperature (by the error
    register or the code's class), medium for every other (generic, communication, device
    profile and manufacturer-specific) error."""
    severe_bits = _REGISTER_CURRENT | _REGISTER_VOLTAGE | _REGISTER_TEMPERATURE
    if error_register & severe_bits or (code >> 12) & 0xF in _SEVERE_CODE_CLASSES:
        return AlarmPriority.HIGH
    return AlarmPriority.MEDIUM


def drive_title(name: str) -> str:
    """A configured drive name as the operator reads it: `conveyor` -> "Conveyor drive"."""
    return f"{name.replace('_', ' ').capitalize()} drive"


def _drive(inputs: AlarmInputs, name: str) -> DriveSnapshot | None:
    # Nothing about one drive can be told from a board the gateway does not stand behind.
    if inputs.drives is None or not inputs.drives_live:
        return None
    return inputs.drives.drive(name)


def _on_bus(inputs: AlarmInputs, name: str) -> DriveSnapshot | None:
    # With the bus down every drive is silent; drive.bus_down says so once.
    drive = _drive(inputs, name)
    if drive is None or inputs.drives is None or not inputs.drives.bus_up:
        return None
    return drive


def _emcy_active(name: str) -> Condition:
    def active(inputs: AlarmInputs) -> bool:
        drive = _drive(inputs, name)
        return drive is not None and drive.last_emcy is not None and drive.last_emcy.active

    return active


def _emcy_words(name: str) -> Detail:
    def words(inputs: AlarmInputs) -> str:
        drive = _drive(inputs, name)
        emcy = drive.last_emcy if drive is not None else None
        if emcy is None:
            return ""
        return f"0x{emcy.code:04X}: {emcy.text or 'no text for this code'}"

    return words


def _emcy_class(name: str) -> PriorityOf:
    def priority(inputs: AlarmInputs) -> AlarmPriority:
        drive = _drive(inputs, name)
        emcy = drive.last_emcy if drive is not None else None
        if emcy is None:
            return AlarmPriority.MEDIUM
        return emcy_priority(emcy.code, emcy.error_register)

    return priority


def _heartbeat_gone(name: str) -> Condition:
    # The gateway latched a loss, or a drive that was heard is not now; a drive that never
    # sent one (missing at boot, or just booting) is drive.<name>.missing's, not this. The
    # alarm itself latches, so the reset needs only the heartbeat back, before the approved
    # drive fault reset that clears the gateway's own latch.
    def gone(inputs: AlarmInputs) -> bool:
        drive = _on_bus(inputs, name)
        if drive is None or drive.heartbeat_fresh:
            return False
        heard = drive.present and drive.heartbeat_age_ms != NEVER_HEARD_MS
        return drive.heartbeat_lost or heard

    return gone


def _heartbeat_words(name: str) -> Detail:
    def words(inputs: AlarmInputs) -> str:
        drive = _drive(inputs, name)
        if drive is None or drive.heartbeat_age_ms == NEVER_HEARD_MS:
            return ""
        return f"none for {drive.heartbeat_age_ms} ms"

    return words


def _faulted(name: str) -> Condition:
    def faulted(inputs: AlarmInputs) -> bool:
        drive = _drive(inputs, name)
        return drive is not None and drive.present and drive.faulted

    return faulted


def _fault_words(name: str) -> Detail:
    def words(inputs: AlarmInputs) -> str:
        drive = _drive(inputs, name)
        if drive is None:
            return ""
        emcy = drive.last_emcy
        if emcy is not None and emcy.active:
            return f"EMCY 0x{emcy.code:04X}: {emcy.text}"
        return f"no EMCY, statusword 0x{drive.statusword:04X}"

    return words


def _missing(name: str) -> Condition:
    def missing(inputs: AlarmInputs) -> bool:
        drive = _on_bus(inputs, name)
        return drive is not None and not drive.present and not drive.heartbeat_lost

    return missing


def _status_lost(inputs: AlarmInputs) -> bool:
    return inputs.drives is not None and not inputs.drives_live


def _status_lost_words(inputs: AlarmInputs) -> str:
    return inputs.drives.detail if inputs.drives is not None else ""


def _bus_down(inputs: AlarmInputs) -> bool:
    return inputs.drives is not None and inputs.drives_live and not inputs.drives.bus_up


def _bus_words(inputs: AlarmInputs) -> str:
    if inputs.drives is None:
        return ""
    return "; ".join(part for part in (inputs.drives.source, inputs.drives.detail) if part)


_P = AlarmPriority
BOARD_DEFINITIONS: tuple[AlarmDefinition, ...] = (
    AlarmDefinition(
        key="drive.bus_down",
        source="DriveBoard.bus_up is false on a board the gateway stands behind",
        condition=_bus_down,
        priority=_P.HIGH,
        text="CAN bus down: the supervisor cannot reach the drives",
        action="Check the CAN adapter, its cable and the bus termination, and the "
        "gateways.canopen log; the drives count as unknown and no job starts until it is back.",
        # The gateway reports the bus down for a moment while it (re)connects.
        on_delay_s=1.0,
        detail=_bus_words,
    ),
    AlarmDefinition(
        key="drive.status_lost",
        source="the drive board is older than [canopen] data_age_limit_ms (gateway silent)",
        condition=_status_lost,
        priority=_P.MEDIUM,
        text="No drive state from the CANopen gateway",
        action="The supervisor cannot see the drives and holds every start; check the "
        "gateways.canopen service (its log) and the launcher.",
        # Rides through the gateway's start and a restart by the launcher.
        on_delay_s=1.0,
        detail=_status_lost_words,
    ),
)


def _rows_for(name: str, node_id: int) -> tuple[AlarmDefinition, ...]:
    title = drive_title(name)
    the = f"the {name.replace('_', ' ')} drive"
    where = f"{the} (CAN node {node_id})"
    return (
        AlarmDefinition(
            key=f"drive.{name}.heartbeat",
            source=f"DriveSnapshot {name}: heartbeat_lost, or heard before and not fresh",
            condition=_heartbeat_gone(name),
            priority=_P.HIGH,
            text=f"{title} heartbeat lost",
            action=f"Check {the}'s CAN cable and power; then reset the alarm and ask for a "
            "drive fault reset on the Drives panel.",
            latched=True,
            detail=_heartbeat_words(name),
        ),
        AlarmDefinition(
            key=f"drive.{name}.fault",
            source=f"DriveSnapshot {name}: CiA 402 state fault or fault reaction active",
            condition=_faulted(name),
            priority=_P.HIGH,
            text=f"{title} in fault",
            action=f"Look at {the} and what it moves for a jam, an overload or a loose cable; "
            "clear the cause, then ask for a drive fault reset on the Drives panel.",
            detail=_fault_words(name),
        ),
        AlarmDefinition(
            key=f"drive.{name}.emcy",
            source=f"DriveSnapshot {name}: last EMCY active (no error reset since)",
            condition=_emcy_active(name),
            priority=_P.HIGH,
            text=f"{title} EMCY",
            action=f"{title} reports the error above. Look it up on the drive's display or in "
            "its manual and clear the cause; a drive fault reset then clears the alarm.",
            detail=_emcy_words(name),
            priority_of=_emcy_class(name),
        ),
        AlarmDefinition(
            key=f"drive.{name}.missing",
            source=f"DriveSnapshot {name}: not present (no answer at boot, no heartbeat)",
            condition=_missing(name),
            priority=_P.HIGH,
            text=f"{title} not answering on the CAN bus",
            action=f"Check that {where} is powered, its CAN cable is plugged in and its node "
            "id is set right; the supervisor keeps trying to reach it.",
            # The gateway's boot round reads each drive by SDO, with retries, after it starts;
            # under load that takes seconds, and a drive still being read is not missing.
            on_delay_s=5.0,
        ),
    )


def drive_definitions(nodes: tuple[tuple[str, int], ...]) -> tuple[AlarmDefinition, ...]:
    """The drive rows for the configured drives (`cell.drive_nodes(settings)`); none when no
    drive is configured."""
    if not nodes:
        return ()
    rows = [row for name, node_id in nodes for row in _rows_for(name, node_id)]
    return (*BOARD_DEFINITIONS, *rows)


def definitions_for(nodes: tuple[tuple[str, int], ...]) -> tuple[AlarmDefinition, ...]:
    """The whole alarm table of a cell with these drives, in tie-break order."""
    return (*CELL_DEFINITIONS, *drive_definitions(nodes), *SUPERVISOR_DEFINITIONS)
