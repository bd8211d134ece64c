"""derive_safety / derive_cell_status on hand-made images: every reason, trust, revisions."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import pytest

from cell import CellMode, CellStatus, RobotMode, SafetyReason, SafetySnapshot, StopCause
from gateways.plc import (
    SAFETY_REQUIREMENTS,
    CounterWatch,
    HeartbeatState,
    SafetyLimits,
    derive_cell_status,
    derive_safety,
    observe_heartbeats,
)
from gateways.plc._registers import (
    ENABLE_DEVICE_PRESSED,
    MODE_AUTO,
    MODE_T1,
    MODE_T2,
    MUTING_ACTIVE,
    SAFETY_RESET_REQUIRED,
    STATUS_VALID,
)
from tests.gateways.plc.plc_fakes import HEALTHY_SAFETY_WORD, healthy_image

MS = 1_000_000
NOW = 10_000 * MS
LIMITS = SafetyLimits()
THRESHOLD_NS = LIMITS.heartbeat_stale_after_ns


def alive(now_ns: int = NOW) -> HeartbeatState:
    """Both counters seen changing just now."""
    return HeartbeatState(CounterWatch(100, now_ns), CounterWatch(200, now_ns))


def derive(
    image: Sequence[int] | None,
    *,
    previous: SafetySnapshot | None = None,
    heartbeats: HeartbeatState | None = None,
    now_ns: int = NOW,
    read_at_ns: int | None = NOW,
    link_up: bool = True,
) -> SafetySnapshot:
    return derive_safety(
        image,
        previous=previous or SafetySnapshot.unknown("test"),
        heartbeats=heartbeats or alive(now_ns),
        now_ns=now_ns,
        wall_ns=1_700_000_000 * 10**9 + now_ns,
        read_at_ns=read_at_ns,
        link_up=link_up,
        source="test",
    )


def test_a_healthy_image_is_ok() -> None:
    snapshot = derive(healthy_image())
    assert snapshot.ok
    assert snapshot.reasons == ()
    assert snapshot.mode is CellMode.AUTO
    assert snapshot.stop_cause is StopCause.NONE
    assert snapshot.link_up
    assert snapshot.revision == 1


@pytest.mark.parametrize(
    "requirement", SAFETY_REQUIREMENTS, ids=[r.bit.name for r in SAFETY_REQUIREMENTS]
)
def test_each_safety_bit_gives_its_reason(requirement) -> None:  # type: ignore[no-untyped-def]
    word = HEALTHY_SAFETY_WORD ^ requirement.bit.mask  # clear an OK bit or set a forbidden one
    snapshot = derive(healthy_image(word))
    assert not snapshot.ok
    assert snapshot.reasons == (requirement.reason,)


def test_every_missing_condition_is_reported_not_only_the_first() -> None:
    word = (HEALTHY_SAFETY_WORD & ~0b111) | SAFETY_RESET_REQUIRED.mask | MUTING_ACTIVE.mask
    snapshot = derive(healthy_image(word, PLC_STATE=1, COMM_WATCHDOG=0, STOP_CAUSE=1))
    assert set(snapshot.reasons) == {
        SafetyReason.ESTOP,
        SafetyReason.GUARD_DOOR_OPEN,
        SafetyReason.GUARD_UNLOCKED,
        SafetyReason.SAFETY_RESET_REQUIRED,
        SafetyReason.MUTING_ACTIVE,
        SafetyReason.PLC_NOT_RUNNING,
        SafetyReason.SUPERVISOR_HEARTBEAT_NOT_SEEN,
    }
    assert snapshot.stop_cause is StopCause.ESTOP


def test_enable_device_alone_changes_nothing() -> None:
    assert derive(healthy_image(HEALTHY_SAFETY_WORD | ENABLE_DEVICE_PRESSED.mask)).ok


def test_inverse_mismatch_is_corrupt_and_the_other_bits_are_not_trusted() -> None:
    estop_word = HEALTHY_SAFETY_WORD & ~1
    image = healthy_image(estop_word, SAFETY_STATUS_INV=~estop_word & 0xFFFF ^ 0x0001, STOP_CAUSE=1)
    snapshot = derive(image)
    assert not snapshot.ok
    assert snapshot.reasons == (SafetyReason.IMAGE_CORRUPT,)
    assert snapshot.mode is CellMode.UNKNOWN
    assert snapshot.stop_cause is StopCause.UNKNOWN


def test_an_all_ok_word_with_a_bad_inverse_is_still_not_ok() -> None:
    image = healthy_image(SAFETY_STATUS_INV=0)
    assert derive(image).reasons == (SafetyReason.IMAGE_CORRUPT,)


def test_status_valid_clear_is_status_invalid() -> None:
    snapshot = derive(healthy_image(HEALTHY_SAFETY_WORD & ~STATUS_VALID.mask))
    assert not snapshot.ok
    assert snapshot.reasons == (SafetyReason.STATUS_INVALID,)
    assert snapshot.mode is CellMode.UNKNOWN


def test_unknown_map_major_version_is_refused() -> None:
    snapshot = derive(healthy_image(MAP_VERSION=0x0200))
    assert not snapshot.ok
    assert snapshot.reasons == (SafetyReason.MAP_VERSION_UNKNOWN,)
    assert snapshot.mode is CellMode.UNKNOWN


def test_a_newer_minor_version_is_accepted() -> None:
    assert derive(healthy_image(MAP_VERSION=0x0107)).ok


def test_all_zero_image_is_unsafe() -> None:
    assert not derive([0] * 40).ok


@pytest.mark.parametrize("plc_state", [0, 1, 3])
def test_plc_not_in_run(plc_state: int) -> None:
    assert derive(healthy_image(PLC_STATE=plc_state)).reasons == (SafetyReason.PLC_NOT_RUNNING,)


@pytest.mark.parametrize(
    "register", [{"PLC_STATE": 9}, {"STOP_CAUSE": 42}, {"ROBOT_MODE": 99}], ids=str
)
def test_out_of_range_enums_are_garbage(register: dict[str, int]) -> None:
    snapshot = derive(healthy_image(**register))
    assert not snapshot.ok
    assert snapshot.reasons == (SafetyReason.IMAGE_CORRUPT,)


@pytest.mark.parametrize(
    "image",
    [[], [0x0100] * 39, [*healthy_image(), 0], [*healthy_image()[:-1], 0x10000], [-1] * 40],
    ids=["empty", "short", "long", "over-16-bit", "negative"],
)
def test_short_or_garbage_image_is_not_ok_and_never_raises(image: list[int]) -> None:
    snapshot = derive(image)
    assert not snapshot.ok
    assert snapshot.reasons == (SafetyReason.IMAGE_CORRUPT,)


@pytest.mark.parametrize(
    ("mode_bits", "mode"),
    [
        (MODE_AUTO.mask, CellMode.AUTO),
        (MODE_T1.mask, CellMode.T1),
        (MODE_T2.mask, CellMode.T2),
    ],
)
def test_exactly_one_mode_bit_gives_the_mode(mode_bits: int, mode: CellMode) -> None:
    word = (HEALTHY_SAFETY_WORD & ~MODE_AUTO.mask) | mode_bits
    snapshot = derive(healthy_image(word))
    assert snapshot.ok
    assert snapshot.mode is mode


@pytest.mark.parametrize(
    "mode_bits", [0, MODE_AUTO.mask | MODE_T1.mask, MODE_T1.mask | MODE_T2.mask], ids=str
)
def test_no_or_several_mode_bits_is_mode_unknown(mode_bits: int) -> None:
    word = (HEALTHY_SAFETY_WORD & ~MODE_AUTO.mask) | mode_bits
    snapshot = derive(healthy_image(word))
    assert snapshot.reasons == (SafetyReason.MODE_UNKNOWN,)
    assert snapshot.mode is CellMode.UNKNOWN


def test_comm_watchdog_clear() -> None:
    snapshot = derive(healthy_image(COMM_WATCHDOG=0))
    assert snapshot.reasons == (SafetyReason.SUPERVISOR_HEARTBEAT_NOT_SEEN,)


def test_link_down() -> None:
    snapshot = derive(None, link_up=False)
    assert not snapshot.ok
    assert snapshot.reasons == (SafetyReason.LINK_DOWN,)
    assert not snapshot.link_up
    assert snapshot.mode is CellMode.UNKNOWN


def test_old_data_is_stale() -> None:
    limit_ms = LIMITS.data_age_limit_ms
    assert derive(healthy_image(), read_at_ns=NOW - limit_ms * MS).ok
    snapshot = derive(healthy_image(), read_at_ns=NOW - (limit_ms + 1) * MS)
    assert snapshot.reasons == (SafetyReason.DATA_STALE,)


def test_heartbeats_seen_once_are_not_yet_proven_alive() -> None:
    heartbeats = observe_heartbeats(HeartbeatState(), healthy_image(), NOW)
    snapshot = derive(healthy_image(), heartbeats=heartbeats)
    assert set(snapshot.reasons) == {
        SafetyReason.PLC_HEARTBEAT_STALE,
        SafetyReason.SAFETY_PLC_HEARTBEAT_STALE,
    }


def test_a_wrapping_counter_counts_as_a_change() -> None:
    watch = CounterWatch().observe(0xFFFF, 0).observe(0, 10 * MS)
    assert watch.changed_at_ns == 10 * MS


def test_a_corrupt_image_teaches_the_heartbeat_watch_nothing() -> None:
    state = observe_heartbeats(HeartbeatState(), healthy_image(), 0)
    corrupt = healthy_image(SAFETY_STATUS_INV=0, PLC_HEARTBEAT=5, SAFETY_PLC_HEARTBEAT=6)
    assert observe_heartbeats(state, corrupt, 10 * MS) == state


@pytest.mark.parametrize(
    ("frozen", "reason"),
    [
        ("PLC_HEARTBEAT", SafetyReason.PLC_HEARTBEAT_STALE),
        ("SAFETY_PLC_HEARTBEAT", SafetyReason.SAFETY_PLC_HEARTBEAT_STALE),
    ],
)
def test_frozen_heartbeat_detected_within_threshold_plus_one_poll(
    frozen: str, reason: SafetyReason
) -> None:
    """A 10 ms PLC scan polled every 20 ms with jitter; one counter freezes at 500 ms."""
    poll_ns, scan_ns, freeze_ns = 20 * MS, 10 * MS, 500 * MS
    jitter_ns = [0, 7 * MS, 1 * MS, 13 * MS, 3 * MS]  # polls run late by up to 13 ms
    heartbeats = HeartbeatState()
    snapshot = SafetySnapshot.unknown("test")
    last_seen_change_ns = 0
    for index in range(60):
        now_ns = index * poll_ns + jitter_ns[index % len(jitter_ns)]
        counters = {"PLC_HEARTBEAT": now_ns // scan_ns, "SAFETY_PLC_HEARTBEAT": now_ns // scan_ns}
        counters[frozen] = min(now_ns, freeze_ns) // scan_ns
        image = healthy_image(**counters)
        heartbeats = observe_heartbeats(heartbeats, image, now_ns)
        watch = heartbeats.plc if frozen == "PLC_HEARTBEAT" else heartbeats.safety_plc
        last_seen_change_ns = watch.changed_at_ns or 0
        snapshot = derive(image, previous=snapshot, heartbeats=heartbeats, now_ns=now_ns)
        if index > 1 and now_ns < freeze_ns:
            assert snapshot.ok, f"false stale at {now_ns / MS} ms: {snapshot.reasons}"
        if reason in snapshot.reasons and now_ns > freeze_ns:
            break
    else:
        pytest.fail("the frozen counter was never reported stale")
    assert snapshot.reasons == (reason,)
    since_seen_ns = now_ns - last_seen_change_ns
    # Never before the threshold, never later than one poll (with its jitter) after it.
    assert THRESHOLD_NS < since_seen_ns <= THRESHOLD_NS + poll_ns + max(jitter_ns)


def test_a_late_poll_sees_the_change_before_judging_it() -> None:
    """A gateway stalled for 300 ms must not call a live PLC stale: observe, then judge."""
    heartbeats = observe_heartbeats(HeartbeatState(), healthy_image(PLC_HEARTBEAT=1), 0)
    heartbeats = observe_heartbeats(heartbeats, healthy_image(PLC_HEARTBEAT=2), 20 * MS)
    late_ns = 320 * MS
    image = healthy_image(PLC_HEARTBEAT=32, SAFETY_PLC_HEARTBEAT=201)
    heartbeats = dataclasses.replace(heartbeats, safety_plc=CounterWatch(200, late_ns))
    heartbeats = observe_heartbeats(heartbeats, image, late_ns)
    assert derive(image, heartbeats=heartbeats, now_ns=late_ns, read_at_ns=late_ns).ok


def test_revision_moves_only_when_something_but_age_changes() -> None:
    first = derive(healthy_image())
    same = derive(healthy_image(), previous=first, now_ns=NOW + 50 * MS, read_at_ns=NOW + 49 * MS)
    assert same.revision == first.revision
    assert same.age_ms == 1 and same.taken_at_ns != first.taken_at_ns
    tripped = derive(healthy_image(HEALTHY_SAFETY_WORD & ~1, STOP_CAUSE=1), previous=same)
    assert tripped.revision == first.revision + 1
    counted = derive(
        healthy_image(HEALTHY_SAFETY_WORD & ~1, STOP_CAUSE=1, SAFETY_EVENT_COUNTER=1),
        previous=tripped,
    )
    assert counted.revision == tripped.revision + 1
    back = derive(healthy_image(SAFETY_EVENT_COUNTER=1), previous=counted)
    # Going back to an earlier state is still a change: revisions never go backwards.
    assert back.ok and back.revision == counted.revision + 1
    down = derive(None, previous=back, link_up=False)
    assert down.revision == back.revision + 1
    assert derive(None, previous=down, link_up=False).revision == down.revision


def test_cell_status_from_an_image() -> None:
    image = healthy_image(
        ROBOT_MODE=3,
        ACTIVE_PROGRAM=2,
        CYCLE_COUNT=7,
        PARTS_GOOD=27,
        PARTS_BAD=1,
        ROBOT_STATUS=0b111,
    )
    status = derive_cell_status(
        image,
        previous=CellStatus.unknown(),
        now_ns=NOW,
        wall_ns=5,
        read_at_ns=NOW,
        link_up=True,
        link_since_ns=3,
    )
    assert status.revision == 1
    assert status.robot_mode is RobotMode.RUNNING
    assert (status.cmd_enabled, status.sys_ready, status.program_running) == (True, True, True)
    assert (status.active_program, status.cycle_count) == (2, 7)
    assert (status.parts_good, status.parts_bad) == (27, 1)
    assert status.comm_watchdog_ok and status.link_up and status.link_since_ns == 3
    again = derive_cell_status(
        image,
        previous=status,
        now_ns=NOW + 30 * MS,
        wall_ns=9,
        read_at_ns=NOW + 20 * MS,
        link_up=True,
        link_since_ns=3,
    )
    assert again.revision == status.revision and again.age_ms == 10
    image[27] = 8
    counted = derive_cell_status(
        image,
        previous=again,
        now_ns=NOW,
        wall_ns=9,
        read_at_ns=NOW,
        link_up=True,
        link_since_ns=3,
    )
    assert counted.revision == status.revision + 1


@pytest.mark.parametrize(
    ("image", "link_up"),
    [(None, False), ([1, 2, 3], True), (healthy_image(MAP_VERSION=0x0200), True)],
    ids=["link-down", "short", "unknown-map"],
)
def test_cell_status_without_a_readable_image_is_unknown(
    image: list[int] | None, link_up: bool
) -> None:
    previous = derive_cell_status(
        healthy_image(ROBOT_MODE=3),
        previous=CellStatus.unknown(),
        now_ns=NOW,
        wall_ns=0,
        read_at_ns=NOW,
        link_up=True,
        link_since_ns=0,
    )
    status = derive_cell_status(
        image,
        previous=previous,
        now_ns=NOW,
        wall_ns=0,
        read_at_ns=NOW,
        link_up=link_up,
        link_since_ns=0,
    )
    assert status.revision == previous.revision + 1
    assert status.robot_mode is RobotMode.DISCONNECTED
    assert not status.cmd_enabled
    assert status.link_up is link_up
