"""The simulated cell's state, and the conditions on it that every part of the cell reads.

`SimulatedCell` is one state machine written in four modules: this base holds its state and what
follows from it directly (safe, in AUTO, may move, the robot mode, the counters);
`mockplc._cellcommands` executes the supervisor's commands on it, `mockplc._cellimage`
publishes it as the register image, and `mockplc._cell` runs the scan over all of them.
"""

from __future__ import annotations

import enum
import random
from collections.abc import Sequence

from mockplc._celltypes import FieldInputs, OperatingMode, RunCounters
from mockplc._programs import PROGRAMS, ProgramSpec
from mockplc._registers import CommandResult, ProgSelStatus, RobotMode, StopCause

COMM_TIMEOUT_S = 0.5
U16 = 0xFFFF


class Run(enum.Enum):
    """Whether the selected program runs, is held, or none does."""

    IDLE = enum.auto()
    RUNNING = enum.auto()
    HELD = enum.auto()


class CellState:
    """The state of one simulated cell; `SimulatedCell` is built on it."""

    def __init__(
        self,
        *,
        boot_s: float,
        seed: int = 0,
        programs: Sequence[ProgramSpec] = PROGRAMS,
        comm_timeout_s: float = COMM_TIMEOUT_S,
    ) -> None:
        self._boot_s = boot_s
        self._programs = {program.number: program for program in programs}
        self._comm_timeout_s = comm_timeout_s
        self._rng = random.Random(seed)
        self._last_scan_s: float | None = None
        self._speed_pct = 100
        self._scan_time_ms = 0
        self._plc_heartbeat = 0
        self._safety_heartbeat = 0
        self._last_safety_word: int | None = None
        self._safety_event_counter = 0
        # The register holds 0 at boot, so the first supervisor write of any other value counts.
        self._last_sup_heartbeat = 0
        self._sup_heartbeat_seen_s: float | None = None
        self._comm_ok = False
        self._reset_required = False
        self._stop_cause = StopCause.NONE
        self._operating_mode = OperatingMode.AUTO
        self._inputs = FieldInputs()
        self._causes: list[tuple[StopCause, str]] = []
        self._run = Run.IDLE
        self._selected = 0
        self._sel_ack = 0
        self._sel_status = ProgSelStatus.IDLE
        self._last_seq = 0
        self._cmd_result = CommandResult.OK
        self._robot_fault_code = 0
        self._at_home = True
        self._cycle_count = 0
        self._cycle_time_ms = 0
        self._parts_good = 0
        self._parts_bad = 0
        self._motion_s = 0.0
        self._progress_updated_s = boot_s
        self._cycle_started_s = boot_s
        self._last_cycle_rejected = False

    @property
    def _safe(self) -> bool:
        return not self._reset_required and not self._causes

    @property
    def _auto(self) -> bool:
        return self._operating_mode is OperatingMode.AUTO

    def _may_move(self) -> bool:
        return self._auto and not self._robot_fault_code and self._comm_ok

    def _robot_mode(self) -> RobotMode:
        if not self._safe:
            return RobotMode.SAFETY_STOP
        if self._robot_fault_code:
            return RobotMode.FAULT
        if not self._auto:
            return RobotMode.MANUAL
        if self._run is Run.RUNNING:
            return RobotMode.RUNNING
        if self._run is Run.HELD:
            return RobotMode.HELD
        return RobotMode.IDLE

    def _counters(self) -> RunCounters:
        return RunCounters(self._cycle_count, self._parts_good, self._parts_bad)
