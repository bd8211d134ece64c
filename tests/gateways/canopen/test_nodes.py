"""One drive's tracker on times handed in: NMT from heartbeats, the latched heartbeat loss, EMCY."""

from __future__ import annotations

from cell import Cia402State, NmtState
from gateways.canopen import DriveIdentity, DriveTracker

MS = 1_000_000


def _identity(device_type: int = 0x00020192) -> DriveIdentity:
    return DriveIdentity(device_type, "SIM", 0x1, 0x402, 1, 42, 100)


def test_heartbeat_states_and_when_a_start_is_needed() -> None:
    drive = DriveTracker("conveyor", 2, heartbeat_timeout_ms=300)
    assert drive.snapshot(0).nmt is NmtState.UNKNOWN
    assert drive.heartbeat(0x00, 10 * MS) is True  # boot-up
    assert drive.nmt is NmtState.INITIALISING
    assert drive.heartbeat(0x7F, 20 * MS) is True  # pre-operational: it rebooted
    assert drive.heartbeat(0x05, 30 * MS) is False
    assert drive.nmt is NmtState.OPERATIONAL
    assert drive.heartbeat(0x04, 40 * MS) is False
    assert drive.nmt is NmtState.STOPPED


def test_a_heard_heartbeat_that_stops_latches_until_a_reset_with_it_back() -> None:
    drive = DriveTracker("conveyor", 2, heartbeat_timeout_ms=300)
    drive.identified(_identity(), 0x0237)
    assert drive.check(5000 * MS) is False  # never heard: not a loss (and not healthy)
    assert not drive.snapshot(5000 * MS).healthy
    drive.heartbeat(0x05, 0)
    assert drive.snapshot(300 * MS).heartbeat_fresh
    assert drive.check(300 * MS) is False
    assert drive.heartbeat_deadline_ns() == 300 * MS
    assert drive.check(301 * MS) is True
    assert drive.check(302 * MS) is False  # latched: said once
    drive.heartbeat(0x05, 400 * MS)
    snap = drive.snapshot(410 * MS)
    assert snap.heartbeat_fresh and snap.heartbeat_lost and not snap.healthy
    assert drive.clear_heartbeat_lost(800 * MS) is False  # stale again: stays latched
    drive.heartbeat(0x05, 900 * MS)
    assert drive.clear_heartbeat_lost(910 * MS) is True
    assert drive.snapshot(910 * MS).healthy


def test_emcy_in_words_and_the_error_reset_clears_active() -> None:
    drive = DriveTracker("gripper", 3, heartbeat_timeout_ms=300)
    drive.emergency(0x2310, 0x03, wall_ns=123)
    emcy = drive.snapshot(0).last_emcy
    assert emcy is not None
    assert (emcy.code, emcy.text, emcy.active, emcy.at_ns) == (
        0x2310,
        "Continuous over-current",
        True,
        123,
    )
    drive.emergency(0x0000, 0x00, wall_ns=456)
    emcy = drive.snapshot(0).last_emcy
    assert emcy is not None and emcy.code == 0x2310 and not emcy.active


def test_statusword_gives_the_402_state_and_a_non_drive_says_so() -> None:
    drive = DriveTracker("gripper", 3, heartbeat_timeout_ms=300)
    assert drive.snapshot(0).state is Cia402State.UNKNOWN
    drive.identified(_identity(0x00000191), 0x0250)
    assert drive.snapshot(0).state is Cia402State.SWITCH_ON_DISABLED
    assert "not CiA 402" in drive.detail
    drive.status(0x0218)
    assert drive.snapshot(0).faulted
    drive.missing("no answer")
    assert not drive.snapshot(0).present
