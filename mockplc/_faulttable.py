"""The fault table: every kind the mock can inject, its arguments and what a client sees.

The table drives the control protocol, the command line and the docs (and the drill files,
through `parse_fault_args`), so a kind's name and arguments are written down once.
"""

from __future__ import annotations

from mockplc._cell import ESTOP_CIRCUIT_COUNT, GUARD_DOOR_COUNT, PROGRAMS
from mockplc._drives import DRIVE_NAMES
from mockplc._faulttypes import (
    MODBUS_EXCEPTION_CODES,
    WRONG_LENGTH_VARIANTS,
    FaultKind,
    FaultParam,
    FaultSpec,
    ParamType,
)

_DRIVE = FaultParam("drive", ParamType.CHOICE, "the drive", choices=DRIVE_NAMES)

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
    FaultSpec(
        FaultKind.DRIVE_EMCY,
        "a drive reports an error: it sends an EMCY with CODE and goes to CiA 402 FAULT",
        "EMCY 0x80+node (code, error register: bit 0 always, bit 1 current 0x2xxx, bit 2 "
        "voltage 0x3xxx, bit 3 temperature 0x4xxx, bit 4 communication 0x81xx, bit 7 "
        "manufacturer 0xFFxx; 5 bytes 0); 0x603F = 0x1003:1 = CODE, 0x1001 the register; "
        "statusword FAULT 0x0218; a fault reset is refused while active; once cleared a fault "
        "reset (controlword bit 7 edge) gives SWITCH ON DISABLED and the EMCY 0x0000; "
        "CONVEYOR_STATE 2 / GRIPPER_STATE 4 while that drive is in FAULT",
        (
            _DRIVE,
            FaultParam("code", ParamType.INT, "EMCY error code", None, 0x0001, 0xFFFF),
        ),
        key="drive",
    ),
    FaultSpec(
        FaultKind.DRIVE_FAULT,
        "a drive faults without an EMCY (its EMCY producer is off)",
        "statusword FAULT 0x0218 only, no EMCY; the same reset rule as drive-emcy; "
        "CONVEYOR_STATE 2 / GRIPPER_STATE 4 while in FAULT",
        (_DRIVE,),
        key="drive",
    ),
    FaultSpec(
        FaultKind.DRIVE_HEARTBEAT_LOSS,
        "a drive's heartbeat producer stops",
        "no more heartbeats 0x700+node; SDO, PDOs and EMCY go on; cleared: heartbeats resume",
        (_DRIVE,),
        key="drive",
    ),
    FaultSpec(
        FaultKind.DRIVE_MISSING,
        "unplug a drive: it goes silent",
        "no SDO answer (the client times out), no heartbeat, TPDO or EMCY; CONVEYOR_STATE 2 / "
        "GRIPPER_STATE 4; cleared: it boots again (boot-up 0x700+node data 00, "
        "PRE-OPERATIONAL, SWITCH ON DISABLED, defaults restored)",
        (_DRIVE,),
        key="drive",
    ),
)
