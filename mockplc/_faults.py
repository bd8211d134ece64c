"""The set of faults active right now, and what they mean for the PLC's inputs and image.

The kinds and their arguments are the table (`mockplc._faulttable`); the drive kinds act on
the simulated drives (`mockplc._canbus`), the others here.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass

from mockplc._cell import (
    ALL_DOORS_CLOSED,
    ALL_ESTOPS_HEALTHY,
    FieldInputs,
    ImageFaults,
    OperatingMode,
)
from mockplc._faulttypes import (
    MODBUS_EXCEPTION_CODES,
    FaultArgs,
    FaultKind,
    FaultSpec,
)
from mockplc._registers import PartSensor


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
