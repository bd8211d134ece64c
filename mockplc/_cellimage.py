"""The simulated PLC's register image: the status block it publishes after each scan.

Every word is derived from the cell's state (`mockplc._cellstate`); rendering only counts the
changes of the safety word (SAFETY_EVENT_COUNTER). The image faults change how the image is
published (a flipped inverse bit, the status marked invalid, a wrong map version), never the
cell itself.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable

from mockplc._cellstate import U16, CellState, Run
from mockplc._celltypes import (
    ALL_DOORS_CLOSED,
    ALL_ESTOPS_HEALTHY,
    DriveReadiness,
    ImageFaults,
    OperatingMode,
)
from mockplc._registers import (
    MAP_VERSION_VALUE,
    STATUS_BLOCK_END,
    CommWatchdogBit,
    ConveyorState,
    GripperState,
    PartSensor,
    PlcState,
    Reg,
    RobotStatusBit,
    SafetyBit,
)

# What `corrupt-image version` shows: a major version no client of this map may accept.
WRONG_MAP_VERSION = 0x0200


def _pack(bits: Iterable[tuple[enum.IntFlag, bool]]) -> int:
    """A register value from (bit, set) pairs."""
    word = 0
    for bit, on in bits:
        if on:
            word |= int(bit)
    return word


class ImageRendering(CellState):
    """The publishing side of `SimulatedCell`."""

    def _safety_word(self, faults: ImageFaults) -> int:
        inputs, mode = self._inputs, self._operating_mode
        doors_closed = inputs.guard_doors_closed & ALL_DOORS_CLOSED == ALL_DOORS_CLOSED
        return _pack(
            (
                (SafetyBit.ESTOP_OK, inputs.estop_circuits_healthy == ALL_ESTOPS_HEALTHY),
                (SafetyBit.GUARD_DOOR_CLOSED, doors_closed),
                (SafetyBit.GUARD_LOCKED, doors_closed),  # locks only engage on closed doors
                (SafetyBit.LIGHT_CURTAIN_CLEAR, inputs.light_curtain_clear),
                (SafetyBit.SAFETY_PLC_OK, not inputs.safety_plc_fault_code),
                (SafetyBit.SAFETY_RESET_REQUIRED, self._reset_required),
                (SafetyBit.SAFE_OUTPUTS_ON, self._safe),
                (SafetyBit.MODE_AUTO, mode is OperatingMode.AUTO),
                (SafetyBit.MODE_T1, mode is OperatingMode.T1),
                (SafetyBit.MODE_T2, mode is OperatingMode.T2),
                (SafetyBit.STATUS_VALID, not faults.status_invalid),
            )
        )

    def _robot_status(self) -> int:
        safe, fault = self._safe, bool(self._robot_fault_code)
        return _pack(
            (
                (RobotStatusBit.CMD_ENABLED, self._auto),
                (RobotStatusBit.SYS_READY, safe and not fault),
                (RobotStatusBit.PROG_RUNNING, self._run is Run.RUNNING),
                (RobotStatusBit.PROG_PAUSED, self._run is Run.HELD),
                (RobotStatusBit.HELD, self._run is Run.HELD),
                (RobotStatusBit.FAULT, fault),
                (RobotStatusBit.AT_HOME, self._at_home),
                (RobotStatusBit.TP_ENABLED, not self._auto),
                (RobotStatusBit.MOTORS_ON, safe and not fault),
                (RobotStatusBit.PROTECTIVE_STOP, not safe),
            )
        )

    def _process_outputs(self) -> tuple[GripperState, ConveyorState, PartSensor]:
        gripper, conveyor, sensors = self._cycle_outputs()
        # The cycle goes on whatever the drives do (the mock has no drive interlock); the state
        # registers say what the drives make of it: the conveyor moves only when its drive is
        # enabled, and a faulted or missing drive reads as a fault.
        conveyor_drive = self._inputs.conveyor_drive
        if conveyor_drive is DriveReadiness.FAULT:
            conveyor = ConveyorState.FAULT
        elif conveyor_drive is not DriveReadiness.ENABLED:
            conveyor = ConveyorState.STOPPED
        if self._inputs.gripper_drive is DriveReadiness.FAULT:
            gripper = GripperState.FAULT
        return gripper, conveyor, sensors

    def _cycle_outputs(self) -> tuple[GripperState, ConveyorState, PartSensor]:
        if self._run is Run.IDLE:
            return GripperState.OPEN, ConveyorState.STOPPED, PartSensor.INFEED
        moving = self._run is Run.RUNNING
        progress = self._motion_s / (self._programs[self._selected].cycle_time_ms / 1000)
        if progress < 0.15:
            chute = PartSensor.REJECT_CHUTE if self._last_cycle_rejected else PartSensor(0)
            conveyor = ConveyorState.RUNNING if moving else ConveyorState.STOPPED
            return GripperState.OPEN, conveyor, chute
        if progress < 0.25:
            return GripperState.OPEN, ConveyorState.STOPPED, PartSensor.INFEED
        if progress < 0.3:
            return GripperState.CLOSED, ConveyorState.STOPPED, PartSensor.INFEED
        if progress < 0.8:
            return GripperState.HOLDING, ConveyorState.STOPPED, PartSensor.GRIPPER
        return GripperState.OPEN, ConveyorState.STOPPED, PartSensor.OUTFEED

    def _render(self, now_s: float, faults: ImageFaults) -> tuple[int, ...]:
        status = [0] * STATUS_BLOCK_END
        uptime_s = max(0, int(now_s - self._boot_s)) & 0xFFFFFFFF
        status[Reg.MAP_VERSION] = (
            WRONG_MAP_VERSION if faults.wrong_map_version else MAP_VERSION_VALUE
        )
        status[Reg.PLC_STATE] = PlcState.RUN
        status[Reg.PLC_HEARTBEAT] = self._plc_heartbeat
        status[Reg.PLC_SCAN_TIME_MS] = self._scan_time_ms
        status[Reg.PLC_UPTIME_S] = uptime_s >> 16
        status[Reg.PLC_UPTIME_S + 1] = uptime_s & U16
        status[Reg.COMM_WATCHDOG] = CommWatchdogBit.SUPERVISOR_SEEN if self._comm_ok else 0

        word = self._safety_word(faults)
        if self._last_safety_word is not None and word != self._last_safety_word:
            self._safety_event_counter = (self._safety_event_counter + 1) & U16
        self._last_safety_word = word
        inverse = ~word & U16
        if faults.inverse_mismatch:
            inverse ^= 0x0001  # one flipped bit: a check must compare every bit to see it
        status[Reg.SAFETY_STATUS] = word
        status[Reg.ESTOP_CIRCUITS] = self._inputs.estop_circuits_healthy & ALL_ESTOPS_HEALTHY
        status[Reg.GUARD_DOORS] = self._inputs.guard_doors_closed & ALL_DOORS_CLOSED
        status[Reg.SAFETY_FAULT_CODE] = self._inputs.safety_plc_fault_code & U16
        status[Reg.STOP_CAUSE] = self._stop_cause
        status[Reg.SAFETY_EVENT_COUNTER] = self._safety_event_counter
        status[Reg.SAFETY_STATUS_INV] = inverse
        status[Reg.SAFETY_PLC_HEARTBEAT] = self._safety_heartbeat

        gripper, conveyor, sensors = self._process_outputs()
        status[Reg.ROBOT_MODE] = self._robot_mode()
        status[Reg.ROBOT_STATUS] = self._robot_status()
        status[Reg.ACTIVE_PROGRAM] = self._selected
        status[Reg.PROG_SEL_ACK] = self._sel_ack
        status[Reg.PROG_SEL_STATUS] = self._sel_status
        status[Reg.CMD_ACK_SEQ] = self._last_seq
        status[Reg.CMD_RESULT] = self._cmd_result
        status[Reg.CYCLE_COUNT] = self._cycle_count
        status[Reg.CYCLE_TIME_MS] = self._cycle_time_ms
        status[Reg.ROBOT_FAULT_CODE] = self._robot_fault_code
        status[Reg.GRIPPER_STATE] = gripper
        status[Reg.CONVEYOR_STATE] = conveyor
        status[Reg.PART_SENSORS] = (sensors ^ self._inputs.part_sensor_flip) & U16
        status[Reg.PARTS_GOOD] = self._parts_good
        status[Reg.PARTS_BAD] = self._parts_bad
        return tuple(map(int, status))
