"""Fault kinds as data, their argument parsing, and the set of faults active right now.

The table drives the control protocol, the command line and the docs, so a kind's name, its
arguments and what a client sees are written down once.
"""

from __future__ import annotations

import enum
import random
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from mockplc._cell import (
    ALL_DOORS_CLOSED,
    ALL_ESTOPS_HEALTHY,
    ESTOP_CIRCUIT_COUNT,
    GUARD_DOOR_COUNT,
    PROGRAMS,
    FieldInputs,
    ImageFaults,
    OperatingMode,
)
from mockplc._registers import PartSensor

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


FAULT_SPECS: tuple[FaultSpec, ...] = (
    FaultSpec(
        FaultKind.ESTOP,
        "press an e-stop (circuit 0 operator panel, 1 teach pendant, 2 cell gate)",
        "SAFETY_STATUS ESTOP_OK and SAFE_OUTPUTS_ON drop, SAFETY_RESET_REQUIRED latches, "
        "STOP_CAUSE 1, ESTOP_CIRCUITS bit n clear, ROBOT_MODE 6, program aborted",
        (FaultParam("circuit", ParamType.INT, "e-stop circuit", 0, 0, ESTOP_CIRCUIT_COUNT - 1),),
        key="circuit",
    ),
    FaultSpec(
        FaultKind.GUARD_OPEN,
        "open a guard door (0 main door, 1 maintenance hatch)",
        "GUARD_DOOR_CLOSED and GUARD_LOCKED drop, reset latches, STOP_CAUSE 2, GUARD_DOORS "
        "bit n clear, ROBOT_MODE 6",
        (FaultParam("door", ParamType.INT, "guard door", 0, 0, GUARD_DOOR_COUNT - 1),),
        key="door",
    ),
    FaultSpec(
        FaultKind.LIGHT_CURTAIN,
        "interrupt the light curtain at the infeed",
        "LIGHT_CURTAIN_CLEAR drops, reset latches, STOP_CAUSE 3, ROBOT_MODE 6",
    ),
    FaultSpec(
        FaultKind.SAFETY_PLC_FAULT,
        "fault the safety PLC",
        "SAFETY_PLC_OK drops, SAFETY_FAULT_CODE = CODE, reset latches, STOP_CAUSE 4",
        (FaultParam("code", ParamType.INT, "safety fault code", 1, 1, 0xFFFF),),
    ),
    FaultSpec(
        FaultKind.FREEZE_HEARTBEAT,
        "stop the PLC heartbeat counter",
        "PLC_HEARTBEAT stops changing; everything else is still served",
    ),
    FaultSpec(
        FaultKind.FREEZE_SAFETY_HEARTBEAT,
        "stop the safety CPU's life counter",
        "SAFETY_PLC_HEARTBEAT stops changing",
    ),
    FaultSpec(
        FaultKind.DROP_LINK,
        "cut the link: every client connection is reset and new ones are refused",
        "open connections are reset (a request in flight times out, the next one raises "
        "ConnectionException); new connects are refused until cleared",
    ),
    FaultSpec(
        FaultKind.BLACKHOLE,
        "silent link loss: connections stay open, no bytes pass either way",
        "every request times out; the PLC no longer sees the supervisor heartbeat",
    ),
    FaultSpec(
        FaultKind.LATENCY,
        "delay every response",
        "each response arrives LATENCY_MS later; over the client timeout it is a timeout",
        (FaultParam("latency_ms", ParamType.INT, "delay per response", None, 1, 60_000),),
    ),
    FaultSpec(
        FaultKind.TRUNCATE,
        "cut the last bytes off every response frame",
        "incomplete frames: the client times out (ModbusIOException)",
        (FaultParam("cut_bytes", ParamType.INT, "bytes cut from each response", 4, 1, 255),),
    ),
    FaultSpec(
        FaultKind.MODBUS_EXCEPTION,
        "answer every request with a Modbus exception",
        "an exception response with CODE to every read and write (writes are not applied)",
        (
            FaultParam(
                "code",
                ParamType.INT,
                "Modbus exception code",
                choices=MODBUS_EXCEPTION_CODES,
            ),
        ),
    ),
    FaultSpec(
        FaultKind.CORRUPT_IMAGE,
        "publish a corrupt status image",
        "inverse: SAFETY_STATUS_INV is not the inverse of SAFETY_STATUS (one bit flipped); "
        "invalid: STATUS_VALID clear; version: MAP_VERSION 0x0200",
        (
            FaultParam(
                "variant",
                ParamType.CHOICE,
                "what is corrupt",
                "inverse",
                choices=("inverse", "invalid", "version"),
            ),
        ),
        key="variant",
    ),
    FaultSpec(
        FaultKind.GARBAGE_IMAGE,
        "publish a status block of garbage instead of the cell's image (the cell runs on)",
        "random: every scan's registers 0..39 are random words (from SEED); zeros: all 0; "
        "ones: all 0xFFFF; both faces serve it, registers 100..104 are untouched",
        (
            FaultParam(
                "variant",
                ParamType.CHOICE,
                "what the block holds",
                "random",
                choices=("random", "zeros", "ones"),
            ),
            FaultParam("seed", ParamType.INT, "seed of the random words", 1, 0, 65535),
        ),
    ),
    FaultSpec(
        FaultKind.WRONG_LENGTH,
        "answer every register read (FC3) with a frame of the wrong length",
        "short: one register fewer than asked; long: one more; odd: a byte count with half a "
        "register; lying: a byte count 10 above the bytes sent; empty: no registers (each a "
        "well-formed Modbus TCP frame otherwise; writes pass unchanged)",
        (
            FaultParam(
                "variant",
                ParamType.CHOICE,
                "how the answer is wrong",
                "short",
                choices=WRONG_LENGTH_VARIANTS,
            ),
        ),
    ),
    FaultSpec(
        FaultKind.EXCEPTION_STORM,
        "answer requests with Modbus exceptions of random codes",
        "each request, with probability RATE, gets an exception response with a code drawn "
        "from 1..11 (from SEED); the others are served (writes refused are not applied)",
        (
            FaultParam("rate", ParamType.NUMBER, "share of requests refused", 1.0, 0.01, 1.0),
            FaultParam("seed", ParamType.INT, "seed of the draws", 1, 0, 65535),
        ),
    ),
    FaultSpec(
        FaultKind.CHATTER,
        "toggle an input at FREQUENCY_HZ (door: guard door 0; part-sensor: PART_SENSORS "
        "bit 0; light-curtain)",
        "the signal flickers; door and light-curtain trip the safety stop and keep the reset "
        "refused while chattering",
        (
            FaultParam(
                "signal",
                ParamType.CHOICE,
                "input that chatters",
                choices=("door", "part-sensor", "light-curtain"),
            ),
            FaultParam("frequency_hz", ParamType.NUMBER, "toggle frequency", 10, 0.1, 50),
        ),
        key="signal",
    ),
    FaultSpec(
        FaultKind.ROBOT_FAULT,
        "latch a robot controller fault",
        "ROBOT_MODE 5, FAULT bit, ROBOT_FAULT_CODE = CODE, program aborted; cleared by "
        "FAULT_RESET (CMD 5) or `clear robot-fault`",
        (FaultParam("code", ParamType.INT, "robot fault code", 1, 1, 0xFFFF),),
    ),
    FaultSpec(
        FaultKind.SAFETY_RESET,
        "press the physical safety-reset button once",
        "SAFETY_RESET_REQUIRED clears and ROBOT_MODE returns to 2 if no cause remains; "
        "otherwise refused with the remaining causes",
        momentary=True,
    ),
    FaultSpec(
        FaultKind.MODE,
        "turn the operating-mode selector",
        "t1/t2: MODE_T1/MODE_T2 bit, ROBOT_MODE 7, CMD_ENABLED clear, TP_ENABLED set, "
        "program aborted; auto (or clear) returns to MODE_AUTO",
        (FaultParam("mode", ParamType.CHOICE, "selector position", choices=("auto", "t1", "t2")),),
    ),
    FaultSpec(
        FaultKind.LOCAL_START,
        "select and start a program at the cell's own operator panel, bypassing the supervisor "
        "(the PLC's interlocks still apply: safe, auto, no robot fault, robot idle)",
        "ROBOT_MODE 3, PROG_RUNNING, ACTIVE_PROGRAM = PROG_SEL_ACK = PROGRAM, CYCLE_COUNT and "
        "PARTS_* reset; CMD_ACK_SEQ, CMD_RESULT, PROG_SEL_STATUS and 100..104 unchanged; a "
        "journal entry with source local; refused with the reason otherwise",
        (
            FaultParam(
                "program",
                ParamType.INT,
                "program to start",
                minimum=min(program.number for program in PROGRAMS),
                maximum=max(program.number for program in PROGRAMS),
                default_doc="the program selected now, else 1",
            ),
        ),
        momentary=True,
    ),
)

SPECS_BY_KIND: dict[str, FaultSpec] = {spec.kind.value: spec for spec in FAULT_SPECS}


def fault_spec(kind: str) -> FaultSpec:
    """The spec of a fault kind, or FaultError naming the known kinds."""
    try:
        return SPECS_BY_KIND[kind]
    except KeyError:
        known = ", ".join(SPECS_BY_KIND)
        raise FaultError(f"unknown fault kind {kind!r} (known: {known})") from None


def _parse_value(spec: FaultSpec, param: FaultParam, raw: object) -> FaultValue:
    where = f"{spec.kind.value}: {param.name}"
    value: FaultValue
    if param.value_type is ParamType.CHOICE:
        if not isinstance(raw, str):
            raise FaultError(f"{where} must be a string")
        value = raw.lower()
    elif isinstance(raw, bool):
        article = "an" if param.value_type is ParamType.INT else "a"
        raise FaultError(f"{where} must be {article} {param.value_type.value}, got {raw!r}")
    elif param.value_type is ParamType.INT:
        if isinstance(raw, int):
            value = raw
        elif isinstance(raw, str):
            try:
                value = int(raw, 0)
            except ValueError:
                raise FaultError(f"{where} must be an integer, got {raw!r}") from None
        else:
            raise FaultError(f"{where} must be an integer, got {raw!r}")
    else:
        if isinstance(raw, int | float):
            value = float(raw)
        elif isinstance(raw, str):
            try:
                value = float(raw)
            except ValueError:
                raise FaultError(f"{where} must be a number, got {raw!r}") from None
        else:
            raise FaultError(f"{where} must be a number, got {raw!r}")
    if param.choices and value not in param.choices:
        allowed = ", ".join(str(c) for c in param.choices)
        raise FaultError(f"{where} must be one of {allowed}, got {raw!r}")
    if isinstance(value, int | float) and not (
        (param.minimum is None or value >= param.minimum)
        and (param.maximum is None or value <= param.maximum)
    ):
        raise FaultError(f"{where} must be in {param.minimum:g}..{param.maximum:g}, got {raw!r}")
    return value


def parse_fault_args(
    kind: str, args: Mapping[str, object]
) -> tuple[FaultSpec, dict[str, FaultValue]]:
    """Validate named arguments for a kind, filling in the fixed defaults."""
    spec = fault_spec(kind)
    known = {param.name for param in spec.params}
    unknown = sorted(set(args) - known)
    if unknown:
        expected = ", ".join(sorted(known)) or "no arguments"
        raise FaultError(f"{kind}: unknown argument {unknown[0]!r} (takes {expected})")
    parsed: dict[str, FaultValue] = {}
    for param in spec.params:
        if param.name in args:
            parsed[param.name] = _parse_value(spec, param, args[param.name])
        elif param.required:
            raise FaultError(f"{kind}: missing argument {param.name} (usage: {spec.usage()})")
        elif param.default is not None:
            parsed[param.name] = param.default
    return spec, parsed


def args_from_words(kind: str, words: Sequence[str]) -> dict[str, FaultValue]:
    """Turn command-line words (`200`, `door 20`, `code=6`) into validated named arguments."""
    spec = fault_spec(kind)
    named: dict[str, object] = {}
    positional = [word for word in words if "=" not in word]
    for word in words:
        if "=" in word:
            name, _, value = word.partition("=")
            named[name.replace("-", "_")] = value
    if len(positional) > len(spec.params):
        raise FaultError(f"{kind}: too many arguments (usage: {spec.usage()})")
    for param, word in zip(spec.params, positional, strict=False):
        if param.name in named:
            raise FaultError(f"{kind}: {param.name} given twice")
        named[param.name] = word
    return parse_fault_args(kind, named)[1]


@dataclass(frozen=True, slots=True)
class ActiveFault:
    """A fault in force: its kind, its arguments and when it was injected."""

    kind: FaultKind
    args: FaultArgs
    since_s: float


@dataclass(frozen=True, slots=True)
class LinkFaults:
    """The faults that act on the Modbus link rather than on the cell."""

    link_down: bool = False
    blackhole: bool = False
    latency_s: float = 0.0
    cut_bytes: int = 0
    exception_code: int = 0
    # "" or one of WRONG_LENGTH_VARIANTS: how read answers are bent.
    wrong_length: str = ""


class FaultState:
    """The faults active right now, and what they mean for the PLC's inputs and image."""

    def __init__(self) -> None:
        self._active: dict[tuple[FaultKind, str], ActiveFault] = {}
        # The draws of garbage-image and exception-storm, reseeded by each injection.
        self._garbage = random.Random(1)
        self._storm = random.Random(1)

    def activate(self, spec: FaultSpec, args: FaultArgs, now_s: float) -> None:
        """Put a lasting fault in force; injecting the same instance again replaces it."""
        key = str(args[spec.key]) if spec.key else ""
        self._active[(spec.kind, key)] = ActiveFault(spec.kind, dict(args), now_s)
        if spec.kind is FaultKind.GARBAGE_IMAGE:
            self._garbage = random.Random(int(args["seed"]))
        elif spec.kind is FaultKind.EXCEPTION_STORM:
            self._storm = random.Random(int(args["seed"]))

    def clear(self, kind: FaultKind) -> bool:
        """Remove every instance of a kind; whether any was active."""
        keys = [key for key in self._active if key[0] is kind]
        for key in keys:
            del self._active[key]
        return bool(keys)

    def clear_all(self) -> tuple[FaultKind, ...]:
        """Remove every fault; the kinds that were active."""
        kinds = tuple(dict.fromkeys(fault.kind for fault in self._active.values()))
        self._active.clear()
        return kinds

    def active(self) -> tuple[ActiveFault, ...]:
        """Every fault in force, oldest first."""
        return tuple(sorted(self._active.values(), key=lambda fault: fault.since_s))

    def is_active(self, kind: FaultKind) -> bool:
        """Whether any instance of a kind is in force."""
        return any(key[0] is kind for key in self._active)

    def _of(self, kind: FaultKind) -> list[ActiveFault]:
        return [fault for key, fault in self._active.items() if key[0] is kind]

    def _chatter_toggled(self, signal: str, now_s: float) -> bool:
        for fault in self._of(FaultKind.CHATTER):
            if fault.args["signal"] == signal:
                half_periods = int((now_s - fault.since_s) * 2 * float(fault.args["frequency_hz"]))
                # Toggled during the even half periods, so the first change is immediate.
                return half_periods % 2 == 0
        return False

    def field_inputs(self, now_s: float) -> FieldInputs:
        """The physical inputs as the faults leave them at `now_s`."""
        estops = ALL_ESTOPS_HEALTHY
        for fault in self._of(FaultKind.ESTOP):
            estops &= ~(1 << int(fault.args["circuit"]))
        doors = ALL_DOORS_CLOSED
        for fault in self._of(FaultKind.GUARD_OPEN):
            doors &= ~(1 << int(fault.args["door"]))
        if self._chatter_toggled("door", now_s):
            doors &= ~1
        light_curtain_clear = not self.is_active(FaultKind.LIGHT_CURTAIN) and not (
            self._chatter_toggled("light-curtain", now_s)
        )
        plc_faults = self._of(FaultKind.SAFETY_PLC_FAULT)
        mode_faults = self._of(FaultKind.MODE)
        chattering = tuple(
            str(fault.args["signal"])
            for fault in self._of(FaultKind.CHATTER)
            if fault.args["signal"] in ("door", "light-curtain")
        )
        return FieldInputs(
            estop_circuits_healthy=estops,
            guard_doors_closed=doors,
            light_curtain_clear=light_curtain_clear,
            safety_plc_fault_code=int(plc_faults[0].args["code"]) if plc_faults else 0,
            operating_mode=(
                OperatingMode(str(mode_faults[0].args["mode"]))
                if mode_faults
                else OperatingMode.AUTO
            ),
            part_sensor_flip=(
                PartSensor.INFEED if self._chatter_toggled("part-sensor", now_s) else 0
            ),
            chattering=chattering,
        )

    def image_faults(self) -> ImageFaults:
        """How the faults corrupt the published image."""
        variants = {str(fault.args["variant"]) for fault in self._of(FaultKind.CORRUPT_IMAGE)}
        return ImageFaults(
            freeze_plc_heartbeat=self.is_active(FaultKind.FREEZE_HEARTBEAT),
            freeze_safety_heartbeat=self.is_active(FaultKind.FREEZE_SAFETY_HEARTBEAT),
            inverse_mismatch="inverse" in variants,
            status_invalid="invalid" in variants,
            wrong_map_version="version" in variants,
        )

    def published_status(self, status: Sequence[int]) -> Sequence[int]:
        """The status block as published: the scan's, or garbage while garbage-image is on."""
        garbage = self._of(FaultKind.GARBAGE_IMAGE)
        if not garbage:
            return status
        variant = garbage[0].args["variant"]
        if variant == "zeros":
            return [0] * len(status)
        if variant == "ones":
            return [0xFFFF] * len(status)
        return [self._garbage.randrange(0x1_0000) for _ in status]

    def exception_for_request(self) -> int:
        """The Modbus exception code to answer one request with, 0 to serve it."""
        fixed = self._of(FaultKind.MODBUS_EXCEPTION)
        if fixed:
            return int(fixed[0].args["code"])
        storm = self._of(FaultKind.EXCEPTION_STORM)
        if storm and self._storm.random() < float(storm[0].args["rate"]):
            return self._storm.choice(MODBUS_EXCEPTION_CODES)
        return 0

    def link_faults(self) -> LinkFaults:
        """How the faults act on the Modbus link."""
        latency = self._of(FaultKind.LATENCY)
        cut = self._of(FaultKind.TRUNCATE)
        exception = self._of(FaultKind.MODBUS_EXCEPTION)
        wrong = self._of(FaultKind.WRONG_LENGTH)
        return LinkFaults(
            link_down=self.is_active(FaultKind.DROP_LINK),
            blackhole=self.is_active(FaultKind.BLACKHOLE),
            latency_s=int(latency[0].args["latency_ms"]) / 1000 if latency else 0.0,
            cut_bytes=int(cut[0].args["cut_bytes"]) if cut else 0,
            exception_code=int(exception[0].args["code"]) if exception else 0,
            wrong_length=str(wrong[0].args["variant"]) if wrong else "",
        )
