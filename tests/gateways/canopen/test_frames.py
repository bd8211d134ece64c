"""The frame classifier on python-can Message values, and the once-per-kind malformed log."""

from __future__ import annotations

import logging

import can
import pytest

from gateways.canopen import Malformed, MalformedLog, classify
from gateways.canopen._frames import BadFrame, Emergency, Heartbeat, Statusword, Unused

NODES = frozenset({2, 3})


def _classify(msg: can.Message) -> object:
    return classify(
        msg.arbitration_id,
        bytes(msg.data),
        NODES,
        extended=msg.is_extended_id,
        remote=msg.is_remote_frame,
        error=msg.is_error_frame,
    )


def _msg(cob_id: int, data: bytes = b"", **kwargs: bool) -> can.Message:
    return can.Message(arbitration_id=cob_id, data=data, is_extended_id=False, **kwargs)


def test_the_frames_the_gateway_reads() -> None:
    assert _classify(_msg(0x702, b"\x05")) == Heartbeat(2, 0x05)
    assert _classify(_msg(0x703, b"\x00")) == Heartbeat(3, 0x00)
    emcy = _msg(0x082, bytes([0x10, 0x23, 0x03, 1, 2, 3, 4, 5]))
    assert _classify(emcy) == Emergency(2, 0x2310, 0x03, b"\x01\x02\x03\x04\x05")
    assert _classify(_msg(0x183, b"\x37\x02\x00\x00\x00\x00")) == Statusword(3, 0x0237)
    assert _classify(_msg(0x183, b"\x37\x02")) == Statusword(3, 0x0237)


def test_traffic_left_to_canopen_or_ignored() -> None:
    assert _classify(_msg(0x582, b"\x43" + bytes(7))) == Unused(0x582)
    assert _classify(_msg(0x000, b"\x01\x02")) == Unused(0x000)
    assert _classify(_msg(0x080)) == Unused(0x080)


@pytest.mark.parametrize(
    ("msg", "kind"),
    [
        (_msg(0x702), Malformed.HEARTBEAT_LENGTH),
        (_msg(0x702, b"\x05\x00"), Malformed.HEARTBEAT_LENGTH),
        (_msg(0x702, b"\x42"), Malformed.HEARTBEAT_STATE),
        (_msg(0x082, b"\x10\x23\x03"), Malformed.EMCY_LENGTH),
        (_msg(0x082, bytes(9 - 1)[:7]), Malformed.EMCY_LENGTH),
        (_msg(0x182, b"\x37"), Malformed.TPDO_SHORT),
        (_msg(0x705, b"\x05"), Malformed.UNKNOWN_NODE),
        (_msg(0x123, b"\x01"), Malformed.UNKNOWN_NODE),
        (_msg(0x282, b"\x00\x00"), Malformed.UNUSED_FUNCTION),
        (
            can.Message(arbitration_id=0x18FF0002, data=b"", is_extended_id=True),
            Malformed.EXTENDED_ID,
        ),
        (_msg(0x702, b"", is_remote_frame=True), Malformed.REMOTE_FRAME),
        (_msg(0x000, b"", is_error_frame=True), Malformed.ERROR_FRAME),
    ],
)
def test_malformed_frames_are_named(msg: can.Message, kind: Malformed) -> None:
    frame = _classify(msg)
    assert isinstance(frame, BadFrame)
    assert frame.kind is kind


class FakeClock:
    """Time that moves only when told."""

    def __init__(self) -> None:
        self.now_ns = 1_000_000_000

    def monotonic_ns(self) -> int:
        return self.now_ns

    def wall_ns(self) -> int:
        return self.now_ns

    async def sleep(self, seconds: float) -> None:
        self.now_ns += round(seconds * 1e9)


def test_each_kind_is_logged_once_then_counted_with_a_summary_a_minute(
    caplog: pytest.LogCaptureFixture,
) -> None:
    clock = FakeClock()
    log = MalformedLog(clock)
    short = BadFrame(Malformed.HEARTBEAT_LENGTH, 0x702, "node 2, 0 bytes")
    stranger = BadFrame(Malformed.UNKNOWN_NODE, 0x705, "COB-ID 0x705 (node 5)")
    with caplog.at_level(logging.WARNING, logger="gateways.canopen._frames"):
        for _ in range(500):
            log.note(short)
            clock.now_ns += 1_000_000  # 1 ms apart: half a second of flood
        log.note(stranger)
        log.note(stranger)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines
    assert "heartbeat with a length other than 1" in lines[0]
    assert "not configured" in lines[1]
    assert log.total == 502
    assert [(c.kind, c.count) for c in log.counts()] == [
        (Malformed.HEARTBEAT_LENGTH, 500),
        (Malformed.UNKNOWN_NODE, 2),
    ]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="gateways.canopen._frames"):
        clock.now_ns += 61_000_000_000
        log.note(short)  # a minute on: the summary line, counting this one
        log.note(short)  # within the minute: only counted
        clock.now_ns += 61_000_000_000
        log.summarize()  # one more came since: a line
        clock.now_ns += 61_000_000_000
        log.summarize()  # nothing new: silent
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines
    assert "503 frames" in lines[0] and "heartbeat_length 501" in lines[0]
    assert "504 frames" in lines[1]
