"""The shape of the fault table: kinds, their arguments, and the error bad arguments raise."""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

FaultValue = int | float | str
FaultArgs = Mapping[str, FaultValue]

# Modbus exception codes a server may send (1..11 without the unassigned 9).
MODBUS_EXCEPTION_CODES: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8, 10, 11)
# How a wrong-length fault bends a read's answer (see its FaultSpec).
WRONG_LENGTH_VARIANTS: tuple[str, ...] = ("short", "long", "odd", "lying", "empty")


class FaultKind(enum.StrEnum):
    """Every fault the mock can inject, by its command-line name."""

    ESTOP = "estop"
    GUARD_OPEN = "guard-open"
    LIGHT_CURTAIN = "light-curtain"
    SAFETY_PLC_FAULT = "safety-plc-fault"
    FREEZE_HEARTBEAT = "freeze-heartbeat"
    FREEZE_SAFETY_HEARTBEAT = "freeze-safety-heartbeat"
    DROP_LINK = "drop-link"
    BLACKHOLE = "blackhole"
    LATENCY = "latency"
    TRUNCATE = "truncate"
    MODBUS_EXCEPTION = "modbus-exception"
    CORRUPT_IMAGE = "corrupt-image"
    GARBAGE_IMAGE = "garbage-image"
    WRONG_LENGTH = "wrong-length"
    EXCEPTION_STORM = "exception-storm"
    CHATTER = "chatter"
    ROBOT_FAULT = "robot-fault"
    SAFETY_RESET = "safety-reset"
    MODE = "mode"
    LOCAL_START = "local-start"
    DRIVE_EMCY = "drive-emcy"
    DRIVE_FAULT = "drive-fault"
    DRIVE_HEARTBEAT_LOSS = "drive-heartbeat-loss"
    DRIVE_MISSING = "drive-missing"


class ParamType(enum.Enum):
    """How a fault argument is parsed."""

    INT = "integer"
    NUMBER = "number"
    CHOICE = "choice"


@dataclass(frozen=True, slots=True)
class FaultParam:
    """One argument of a fault kind."""

    name: str
    value_type: ParamType
    doc: str
    # None means the argument is required, unless `default_doc` says how the mock chooses it.
    default: FaultValue | None = None
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[FaultValue, ...] = ()
    # An optional argument whose default depends on the cell at that moment, in words; when
    # it is left out, it is left out of the parsed arguments too and the mock chooses.
    default_doc: str = ""

    @property
    def required(self) -> bool:
        """Whether the argument must be given."""
        return self.default is None and not self.default_doc

    def usage(self) -> str:
        """The argument as the command line shows it."""
        if self.value_type is ParamType.CHOICE:
            shown = "|".join(str(choice) for choice in self.choices)
        else:
            shown = self.name.upper()
        return shown if self.required else f"[{shown}]"


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """One fault kind: its arguments, what it does and what a Modbus client sees."""

    kind: FaultKind
    doc: str
    client_sees: str
    params: tuple[FaultParam, ...] = ()
    # The argument that tells several instances apart (two e-stops pressed at once).
    key: str | None = None
    # A momentary event (a button press), not a condition that lasts until cleared.
    momentary: bool = False

    def usage(self) -> str:
        """The kind and its arguments as the command line shows them."""
        return " ".join([self.kind.value, *(param.usage() for param in self.params)])


class FaultError(ValueError):
    """An unknown fault kind or bad arguments for one."""
