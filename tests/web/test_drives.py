"""`GET /api/drives` and the drive requests, on boards as the CANopen gateway pushes them: the
states in words, a stale board read as unknown, what each state lets be asked, and the requests
only asking (behind approval), refused in words, never a traceback."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import httpx

from cell._clock import FakeClock
from cell._drivetypes import Cia402State, DriveAction, DriveBoard, cia402_state
from cell._feed import Feed
from tests.web.drive_support import (
    FAULT,
    OPERATION_ENABLED,
    SWITCH_ON_DISABLED,
    board,
    both_switch_on_disabled,
    drive,
    gripper_faulted,
)
from tests.web.test_events import ServerSentEvent, read_events
from tests.web.web_support import LoggedIn, RunningConsole, Services, log_in
from web._drivemodels import drives_from

LIMIT_MS = 500


def test_the_test_statuswords_code_the_states_they_are_named_for() -> None:
    assert cia402_state(SWITCH_ON_DISABLED) is Cia402State.SWITCH_ON_DISABLED
    assert cia402_state(OPERATION_ENABLED) is Cia402State.OPERATION_ENABLED
    assert cia402_state(FAULT) is Cia402State.FAULT


async def test_nothing_heard_yet_reads_as_drive_state_unknown(viewer: LoggedIn) -> None:
    answer = (await viewer.get("/api/drives")).json()

    assert answer["live"] is False
    assert answer["age_ms"] is None
    assert answer["detail"] == "nothing heard from gateways.canopen yet"
    assert [(d["name"], d["node_id"]) for d in answer["drives"]] == [
        ("conveyor", 2),
        ("gripper", 3),
    ]
    for said in answer["drives"]:
        assert said["condition"] == "unknown"
        assert said["condition_text"] == "Drive state unknown"
        assert said["state_text"] == "Unknown" and said["nmt_text"] == "Unknown"
        assert said["actions"] == [] and said["abnormal"] is True
        assert said["heartbeat_age_ms"] is None


async def test_a_live_board_in_words(
    viewer: LoggedIn, services: Services, drive_board: Feed[DriveBoard]
) -> None:
    await services.clock.advance(1.0)  # the fake clock starts at 0, which means "never checked"
    await drive_board.publish(both_switch_on_disabled(services.clock.monotonic_ns()))
    await services.clock.advance(0.1)

    answer = (await viewer.get("/api/drives")).json()

    assert answer["live"] is True and answer["bus_up"] is True
    assert answer["age_ms"] == 100
    conveyor = answer["drives"][0]
    assert conveyor == {
        "name": "conveyor",
        "node_id": 2,
        "condition": "disabled",
        "condition_text": "Disabled",
        "abnormal": False,
        "present": True,
        "nmt": "operational",
        "nmt_text": "Operational",
        "state": "switch on disabled",
        "state_text": "Switch on disabled",
        "statusword": SWITCH_ON_DISABLED,
        "statusword_hex": "0x0250",
        "heartbeat_fresh": True,
        # 40 ms old when the gateway checked, 100 ms since: its age now.
        "heartbeat_age_ms": 140,
        "heartbeat_lost": False,
        "healthy": True,
        "enabled": False,
        "last_emcy": None,
        "problem": "",
        "detail": "",
        "actions": ["enable"],
    }


async def test_a_fault_shows_its_emcy_and_offers_only_the_fault_reset(
    viewer: LoggedIn, services: Services, drive_board: Feed[DriveBoard]
) -> None:
    await services.clock.advance(1.0)
    await drive_board.publish(gripper_faulted(services.clock.monotonic_ns()))

    gripper = (await viewer.get("/api/drives")).json()["drives"][1]

    assert gripper["condition_text"] == "Fault" and gripper["abnormal"] is True
    assert gripper["state_text"] == "Fault"
    assert gripper["last_emcy"] == {
        "code": 0x2310,
        "code_hex": "0x2310",
        "text": "Continuous over-current",
        "error_register": 3,
        "error_register_hex": "0x03",
        "at": "2026-12-18T12:00:00Z",
        "active": True,
    }
    assert gripper["problem"] == "drive gripper in fault (Continuous over-current, EMCY 0x2310)"
    assert gripper["actions"] == ["fault_reset"]


def test_what_each_state_lets_be_asked() -> None:
    enabled = board(1, drive("conveyor", 2, OPERATION_ENABLED))
    [said] = drives_from(enabled, 1, LIMIT_MS).drives
    assert said.condition_text == "Enabled" and said.actions == [DriveAction.DISABLE]

    lost = board(1, drive("conveyor", 2, heartbeat_fresh=False, heartbeat_lost=True))
    [said] = drives_from(lost, 1, LIMIT_MS).drives
    assert said.condition_text == "Heartbeat lost"
    assert DriveAction.FAULT_RESET in said.actions and DriveAction.ENABLE not in said.actions

    missing = board(1, drive("conveyor", 2, present=False, heartbeat_fresh=False))
    [said] = drives_from(missing, 1, LIMIT_MS).drives
    assert said.condition_text == "Missing" and said.actions == []
    assert said.problem == "drive conveyor (node 2) is missing"


def test_a_board_older_than_the_data_age_limit_is_unknown_whatever_it_said() -> None:
    checked_ns = 1_000_000_000
    enabled = board(checked_ns, drive("conveyor", 2, OPERATION_ENABLED))

    fresh = drives_from(enabled, checked_ns + LIMIT_MS * 1_000_000, LIMIT_MS)
    stale = drives_from(enabled, checked_ns + (LIMIT_MS + 1) * 1_000_000, LIMIT_MS)

    assert fresh.live and fresh.drives[0].state_text == "Operation enabled"
    assert not stale.live and not stale.bus_up
    [said] = stale.drives
    assert said.condition_text == "Drive state unknown"
    assert said.state is Cia402State.UNKNOWN and said.enabled is False
    assert said.actions == [] and said.heartbeat_age_ms is None


async def test_an_operator_asks_and_the_request_waits_for_approval(
    operator: LoggedIn, services: Services
) -> None:
    for path, action in (
        ("enable", DriveAction.ENABLE),
        ("disable", DriveAction.DISABLE),
        ("fault-reset", DriveAction.FAULT_RESET),
    ):
        response = await operator.post(f"/api/drives/conveyor/{path}")
        assert response.status_code == 202, response.text
        assert response.json()["approval_id"] == "A-drive"
        assert response.json()["action"] == action.value
        assert "waiting for a second person's approval" in response.json()["detail"]
    calls = services.jobs.called("request_drive_action")
    assert [(c.args[0].person, c.args[1], c.args[2]) for c in calls] == [
        ("op1", DriveAction.ENABLE, "conveyor"),
        ("op1", DriveAction.DISABLE, "conveyor"),
        ("op1", DriveAction.FAULT_RESET, "conveyor"),
    ]


async def test_a_refusal_says_why_in_words(operator: LoggedIn, services: Services) -> None:
    services.jobs.fault_reset_refusal = "the cell is not safe"

    response = await operator.post("/api/drives/gripper/enable")

    assert response.status_code == 409
    assert response.json() == {"error": "the cell is not safe"}


async def test_an_unknown_drive_is_404_naming_the_drives(
    operator: LoggedIn, services: Services
) -> None:
    response = await operator.post("/api/drives/spindle/enable")

    assert response.status_code == 404
    assert response.json() == {
        "error": "there is no drive named 'spindle' (the drives: conveyor, gripper)"
    }
    assert services.jobs.called("request_drive_action") == []


async def test_a_viewer_reads_but_may_not_ask(viewer: LoggedIn, services: Services) -> None:
    assert (await viewer.get("/api/drives")).status_code == 200
    for path in ("enable", "disable", "fault-reset"):
        response = await viewer.post(f"/api/drives/conveyor/{path}")
        assert response.status_code == 403
        assert response.json()["error"].startswith("your roles (viewer) may not do this")
    assert services.jobs.called("request_drive_action") == []


async def test_a_request_without_the_csrf_token_is_refused(
    operator: LoggedIn, services: Services
) -> None:
    response = await operator.client.post("/api/drives/conveyor/enable")

    assert response.status_code == 403
    assert "X-CSRF-Token" in response.json()["error"]
    assert services.jobs.called("request_drive_action") == []


async def test_the_clock_ages_the_board_on_the_api(
    viewer: LoggedIn, services: Services, drive_board: Feed[DriveBoard]
) -> None:
    clock: FakeClock = services.clock
    await clock.advance(1.0)
    await drive_board.publish(both_switch_on_disabled(clock.monotonic_ns()))
    assert (await viewer.get("/api/drives")).json()["live"] is True

    await clock.advance(0.6)

    answer = (await viewer.get("/api/drives")).json()
    assert answer["live"] is False
    assert {d["condition_text"] for d in answer["drives"]} == {"Drive state unknown"}


async def test_the_event_stream_carries_the_drives_as_get_answers_them(
    running_console: RunningConsole, services: Services, drive_board: Feed[DriveBoard]
) -> None:
    async with httpx.AsyncClient(base_url=running_console.base_url) as client:
        await log_in(client, "viewer")
        async with client.stream("GET", "/api/events") as response:
            events = read_events(response)
            first = await _next_drives(events)
            assert first["live"] is False
            assert [d["condition"] for d in first["drives"]] == ["unknown", "unknown"]

            await services.clock.advance(1.0)
            await drive_board.publish(gripper_faulted(services.clock.monotonic_ns()))
            changed = await _next_drives(events)

            # The fake clock stands still: the same JSON as GET /api/drives, byte for byte.
            assert changed == (await client.get("/api/drives")).json()
            assert changed["drives"][1]["last_emcy"]["code_hex"] == "0x2310"


async def _next_drives(events: AsyncIterator[ServerSentEvent]) -> dict[str, Any]:
    async with asyncio.timeout(5):
        async for event in events:
            if event.event == "drives":
                board = event.json()
                assert isinstance(board, dict)
                return board
    raise AssertionError("the stream ended before a drives event")
