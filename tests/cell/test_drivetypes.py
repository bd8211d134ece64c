"""The drive values every service reads: the CiA 402 state from a statusword, what holds the cell,
a board that can no longer be trusted, and the board across the wire."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest

from cell import (
    Cia402State,
    DriveBoard,
    DriveEmcy,
    DriveSnapshot,
    NmtState,
    cia402_state,
    push_period_s,
)
from cell._drivecaps import board_from_wire, board_to_wire


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0000, Cia402State.NOT_READY_TO_SWITCH_ON),
        (0x0250, Cia402State.SWITCH_ON_DISABLED),
        (0x0231, Cia402State.READY_TO_SWITCH_ON),
        (0x0233, Cia402State.SWITCHED_ON),
        (0x0237, Cia402State.OPERATION_ENABLED),
        (0x0217, Cia402State.QUICK_STOP_ACTIVE),
        (0x021F, Cia402State.FAULT_REACTION_ACTIVE),
        (0x0218, Cia402State.FAULT),
        (0x0238, Cia402State.FAULT),
        # Bits outside 0-3, 5 and 6 (remote, target reached, warnings) do not change the state.
        (0x0637 | 0x8000, Cia402State.OPERATION_ENABLED),
        # Not a combination the profile defines.
        (0x0001, Cia402State.UNKNOWN),
    ],
)
def test_the_statusword_codes_the_402_state(statusword: int, state: Cia402State) -> None:
    assert cia402_state(statusword) is state


HEALTHY = DriveSnapshot(
    "conveyor",
    2,
    present=True,
    nmt=NmtState.OPERATIONAL,
    state=Cia402State.SWITCH_ON_DISABLED,
    statusword=0x0250,
    heartbeat_fresh=True,
    heartbeat_age_ms=40,
)


def test_a_disabled_but_healthy_drive_holds_nothing() -> None:
    assert HEALTHY.healthy and not HEALTHY.enabled and HEALTHY.problem() == ""


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        ({"present": False}, "drive conveyor (node 2) is missing"),
        ({"heartbeat_fresh": False}, "drive conveyor heartbeat lost"),
        ({"heartbeat_lost": True}, "drive conveyor heartbeat lost"),
        ({"nmt": NmtState.PRE_OPERATIONAL}, "drive conveyor is pre-operational, not operational"),
        (
            {
                "state": Cia402State.FAULT,
                "last_emcy": DriveEmcy(0x2310, 0x03, "Continuous over-current", 1, active=True),
            },
            "drive conveyor in fault (Continuous over-current, EMCY 0x2310)",
        ),
        ({"state": Cia402State.FAULT}, "drive conveyor in fault"),
    ],
)
def test_what_holds_the_cell_is_said_in_words(change: dict[str, Any], problem: str) -> None:
    drive = replace(HEALTHY, **change)
    assert not drive.healthy
    assert drive.problem() == problem


def test_a_board_nobody_stands_behind_holds_every_drive() -> None:
    board = DriveBoard(7, (HEALTHY,), bus_up=True, source="socketcand://x", checked_at_mono_ns=5)
    assert board.problems() == ()
    lost = board.lost("nothing from gateways.canopen for 600 ms")
    assert not lost.bus_up and lost.revision == 7
    assert lost.problems() == ("drive conveyor (node 2) is missing",)
    unknown = DriveBoard.unknown((("conveyor", 2), ("gripper", 3)), "", "nothing heard yet")
    assert [d.name for d in unknown.drives] == ["conveyor", "gripper"]
    assert len(unknown.problems()) == 2


def test_the_board_crosses_the_wire_unchanged_and_an_unknown_state_reads_unknown() -> None:
    emcy = DriveEmcy(0x2310, 0x03, "Continuous over-current", 1_700_000_000_000_000_000, True)
    faulted = DriveSnapshot(
        "gripper",
        3,
        present=True,
        nmt=NmtState.OPERATIONAL,
        state=Cia402State.FAULT,
        statusword=0x0218,
        heartbeat_fresh=True,
        heartbeat_age_ms=12,
        last_emcy=emcy,
        detail="SIM-GRIPPER",
    )
    board = DriveBoard(3, (HEALTHY, faulted), True, "socketcand://127.0.0.1:1/can0", 99, "")
    assert board_from_wire(board_to_wire(board)) == board
    message = board_to_wire(board)
    message.drives[0].cia402State = "warp drive engaged"
    message.drives[0].nmtState = "dreaming"
    odd = board_from_wire(message).drives[0]
    assert odd.state is Cia402State.UNKNOWN and odd.nmt is NmtState.UNKNOWN
    assert not odd.healthy


def test_the_board_is_re_sent_four_times_within_the_data_age_limit() -> None:
    assert push_period_s(500) == 0.125
    assert push_period_s(1000) == 0.25
    assert push_period_s(200) == 0.1  # never more often than every 100 ms
