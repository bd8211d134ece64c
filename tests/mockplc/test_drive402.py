"""The device side of CiA 402, pure: controlwords in, states and statuswords out."""

from __future__ import annotations

import pytest

from mockplc import STATUSWORDS, State402, error_register_for
from mockplc._drive402 import DriveStateMachine

S = State402


def booted() -> DriveStateMachine:
    machine = DriveStateMachine()
    machine.boot()
    return machine


def test_boot_goes_to_switch_on_disabled_by_itself() -> None:
    machine = DriveStateMachine()
    assert machine.state is S.NOT_READY_TO_SWITCH_ON
    assert machine.controlword(0x06) is S.NOT_READY_TO_SWITCH_ON  # nothing before boot
    machine.boot()
    assert machine.state is S.SWITCH_ON_DISABLED and machine.statusword == 0x0250


@pytest.mark.parametrize(
    ("controlwords", "state", "statusword"),
    [
        ((0x06,), S.READY_TO_SWITCH_ON, 0x0231),
        ((0x06, 0x07), S.SWITCHED_ON, 0x0233),
        ((0x06, 0x07, 0x0F), S.OPERATION_ENABLED, 0x0237),
        ((0x06, 0x0F), S.OPERATION_ENABLED, 0x0237),  # switch on + enable in one step
        ((0x06, 0x07, 0x0F, 0x07), S.SWITCHED_ON, 0x0233),  # disable operation
        ((0x06, 0x07, 0x0F, 0x06), S.READY_TO_SWITCH_ON, 0x0231),  # shutdown
        ((0x06, 0x07, 0x0F, 0x00), S.SWITCH_ON_DISABLED, 0x0250),  # disable voltage
        ((0x06, 0x07, 0x0F, 0x02), S.QUICK_STOP_ACTIVE, 0x0217),  # quick stop
        ((0x06, 0x07, 0x0F, 0x02, 0x0F), S.OPERATION_ENABLED, 0x0237),  # back (16)
        ((0x06, 0x07, 0x0F, 0x02, 0x00), S.SWITCH_ON_DISABLED, 0x0250),  # (12)
        ((0x06, 0x02), S.SWITCH_ON_DISABLED, 0x0250),
        ((0x07,), S.SWITCH_ON_DISABLED, 0x0250),  # switch on needs ready to switch on first
        ((0x0F,), S.SWITCH_ON_DISABLED, 0x0250),
    ],
)
def test_controlwords_walk_the_state_machine(
    controlwords: tuple[int, ...], state: State402, statusword: int
) -> None:
    machine = booted()
    for word in controlwords:
        machine.controlword(word)
    assert machine.state is state
    assert machine.statusword == statusword == STATUSWORDS[state]
    assert statusword & 0x0200  # remote, always


def test_fault_reset_needs_the_rising_edge_and_the_cause_gone() -> None:
    machine = booted()
    machine.controlword(0x06)
    machine.fault()
    assert machine.state is S.FAULT and machine.statusword == 0x0218
    assert machine.controlword(0x80) is S.FAULT  # cause still present
    machine.fault_gone()
    assert machine.controlword(0x80) is S.FAULT  # bit 7 still high: no edge
    assert machine.controlword(0x0F) is S.FAULT  # no other command leaves FAULT
    assert machine.controlword(0x80) is S.SWITCH_ON_DISABLED


def test_a_boot_with_the_fault_still_present_finds_it_again() -> None:
    machine = booted()
    machine.fault()
    machine.boot()
    assert machine.state is S.FAULT


@pytest.mark.parametrize(
    ("code", "register"),
    [
        (0x1000, 0x01),  # generic
        (0x2310, 0x03),  # current
        (0x3210, 0x05),  # voltage
        (0x4210, 0x09),  # temperature
        (0x8130, 0x11),  # communication (heartbeat / life guard)
        (0xFF01, 0x81),  # manufacturer
        (0x5530, 0x01),  # device hardware: generic only
    ],
)
def test_the_error_register_follows_the_code_class(code: int, register: int) -> None:
    assert error_register_for(code) == register
