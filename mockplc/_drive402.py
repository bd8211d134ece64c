"""The device side of the CiA 402 state machine: controlword in, state and statusword out.

Pure: no bus, no clock. A simulated drive (`mockplc._drives`) feeds it every controlword it
receives (by SDO or RPDO) and publishes the statusword it gives back.
"""

from __future__ import annotations

import enum

# Statusword bits (CiA 402 6.2.2); every state also carries REMOTE (bit 9): the drive obeys
# the bus, not a local panel.
_RTSO = 0x0001
_SO = 0x0002
_OE = 0x0004
_FAULT = 0x0008
_VOLTAGE = 0x0010
_QUICK_STOP_OFF = 0x0020  # 1 = quick stop NOT active
_SOD = 0x0040
_REMOTE = 0x0200

CONTROLWORD_FAULT_RESET = 0x0080


class State402(enum.Enum):
    """The drive states of CiA 402, named as the standard (and canopen's BaseNode402) does."""

    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


STATUSWORDS: dict[State402, int] = {
    State402.NOT_READY_TO_SWITCH_ON: _REMOTE,
    State402.SWITCH_ON_DISABLED: _REMOTE | _SOD | _VOLTAGE,
    State402.READY_TO_SWITCH_ON: _REMOTE | _QUICK_STOP_OFF | _VOLTAGE | _RTSO,
    State402.SWITCHED_ON: _REMOTE | _QUICK_STOP_OFF | _VOLTAGE | _SO | _RTSO,
    State402.OPERATION_ENABLED: _REMOTE | _QUICK_STOP_OFF | _VOLTAGE | _OE | _SO | _RTSO,
    State402.QUICK_STOP_ACTIVE: _REMOTE | _VOLTAGE | _OE | _SO | _RTSO,
    State402.FAULT_REACTION_ACTIVE: _REMOTE | _VOLTAGE | _FAULT | _OE | _SO | _RTSO,
    State402.FAULT: _REMOTE | _VOLTAGE | _FAULT,
}


class Command402(enum.Enum):
    """The device control commands a controlword encodes (CiA 402 table 6.3), bit 7 aside."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"


def decode_command(controlword: int) -> Command402:
    """The command in bits 0..3 of a controlword (bit 7, fault reset, is an edge of its own)."""
    if not controlword & 0x0002:
        return Command402.DISABLE_VOLTAGE
    if not controlword & 0x0004:
        return Command402.QUICK_STOP
    if not controlword & 0x0001:
        return Command402.SHUTDOWN
    if controlword & 0x0008:
        return Command402.ENABLE_OPERATION
    return Command402.SWITCH_ON


# Where each command leads from each state; a pair left out leaves the state as it is.
_TRANSITIONS: dict[tuple[State402, Command402], State402] = {
    (State402.SWITCH_ON_DISABLED, Command402.SHUTDOWN): State402.READY_TO_SWITCH_ON,  # 2
    (State402.READY_TO_SWITCH_ON, Command402.SWITCH_ON): State402.SWITCHED_ON,  # 3
    # 3 then 4: many drives take "switch on + enable operation" in one step.
    (State402.READY_TO_SWITCH_ON, Command402.ENABLE_OPERATION): State402.OPERATION_ENABLED,
    (State402.READY_TO_SWITCH_ON, Command402.DISABLE_VOLTAGE): State402.SWITCH_ON_DISABLED,  # 7
    (State402.READY_TO_SWITCH_ON, Command402.QUICK_STOP): State402.SWITCH_ON_DISABLED,  # 7
    (State402.SWITCHED_ON, Command402.ENABLE_OPERATION): State402.OPERATION_ENABLED,  # 4
    (State402.SWITCHED_ON, Command402.SHUTDOWN): State402.READY_TO_SWITCH_ON,  # 6
    (State402.SWITCHED_ON, Command402.DISABLE_VOLTAGE): State402.SWITCH_ON_DISABLED,  # 10
    (State402.SWITCHED_ON, Command402.QUICK_STOP): State402.SWITCH_ON_DISABLED,  # 10
    (State402.OPERATION_ENABLED, Command402.SWITCH_ON): State402.SWITCHED_ON,  # 5
    (State402.OPERATION_ENABLED, Command402.SHUTDOWN): State402.READY_TO_SWITCH_ON,  # 8
    (State402.OPERATION_ENABLED, Command402.DISABLE_VOLTAGE): State402.SWITCH_ON_DISABLED,  # 9
    (State402.OPERATION_ENABLED, Command402.QUICK_STOP): State402.QUICK_STOP_ACTIVE,  # 11
    # Quick stop option code 6 (stay in quick stop active): leave it by 12 or 16.
    (State402.QUICK_STOP_ACTIVE, Command402.DISABLE_VOLTAGE): State402.SWITCH_ON_DISABLED,  # 12
    (State402.QUICK_STOP_ACTIVE, Command402.ENABLE_OPERATION): State402.OPERATION_ENABLED,  # 16
}


class DriveStateMachine:
    """One drive's CiA 402 state, moved by controlwords and by faults."""

    def __init__(self) -> None:
        self._state = State402.NOT_READY_TO_SWITCH_ON
        self._last_controlword = 0
        # Whether the cause of a fault is still there: a fault reset is refused while it is.
        self._fault_present = False

    @property
    def state(self) -> State402:
        """The state now."""
        return self._state

    @property
    def statusword(self) -> int:
        """The statusword (0x6041) of the state now."""
        return STATUSWORDS[self._state]

    @property
    def fault_present(self) -> bool:
        """Whether a fault cause is active (a fault reset will not leave FAULT)."""
        return self._fault_present

    def boot(self) -> None:
        """Power-on or NMT reset: not ready, then switch on disabled by itself (transition 1).

        A fault still present is found again at once, as a drive's self-test would.
        """
        self._state = State402.NOT_READY_TO_SWITCH_ON
        self._last_controlword = 0
        self._state = State402.FAULT if self._fault_present else State402.SWITCH_ON_DISABLED

    def controlword(self, word: int) -> State402:
        """Take one controlword; returns the state it leads to."""
        rising_reset = bool(word & CONTROLWORD_FAULT_RESET) and not (
            self._last_controlword & CONTROLWORD_FAULT_RESET
        )
        self._last_controlword = word
        if self._state is State402.FAULT:
            if rising_reset and not self._fault_present:
                self._state = State402.SWITCH_ON_DISABLED  # transition 15
            return self._state
        if self._state in (State402.NOT_READY_TO_SWITCH_ON, State402.FAULT_REACTION_ACTIVE):
            return self._state
        self._state = _TRANSITIONS.get((self._state, decode_command(word)), self._state)
        return self._state

    def fault(self) -> None:
        """A fault occurs: fault reaction, then FAULT (transition 13, then 14 at once)."""
        self._fault_present = True
        self._state = State402.FAULT_REACTION_ACTIVE
        self._state = State402.FAULT

    def fault_gone(self) -> None:
        """The fault's cause is gone; the drive stays in FAULT until a fault reset."""
        self._fault_present = False
