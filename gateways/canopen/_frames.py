"""CAN frames as the gateway reads them: sorted by COB-ID, checked, and the odd ones counted.

`classify` is pure (it runs in canopen's notifier thread, so it must never raise): a frame is
a heartbeat, an EMCY or a status PDO of a configured drive, traffic the gateway leaves to
canopen (SDO answers) or ignores (its own requests, NMT, SYNC), or malformed in one of the
`Malformed` ways. `MalformedLog` counts the malformed ones per kind and logs each kind once,
with a summary at most every minute, so a babbling node cannot flood the journal.
"""

from __future__ import annotations

import enum
import logging
import struct
from collections.abc import Collection
from dataclasses import dataclass

from cell import Clock

_log = logging.getLogger(__name__)

COB_NMT = 0x000
COB_SYNC = 0x080
FN_EMCY = 0x080
FN_TPDO1 = 0x180
FN_RPDO1 = 0x200
FN_SDO_TX = 0x580  # server to client: the drive's answers
FN_SDO_RX = 0x600  # client to server: our requests (seen only if the interface echoes them)
FN_HEARTBEAT = 0x700
HEARTBEAT_LEN = 1
EMCY_LEN = 8
STATUSWORD_LEN = 2
SUMMARY_PERIOD_S = 60.0


class Malformed(enum.StrEnum):
    """The ways a frame can be wrong or unexpected; each is counted and logged once."""

    HEARTBEAT_LENGTH = "heartbeat with a length other than 1"
    HEARTBEAT_STATE = "heartbeat with an undefined NMT state"
    EMCY_LENGTH = "EMCY with a length other than 8"
    TPDO_SHORT = "status PDO shorter than the statusword"
    UNKNOWN_NODE = "frame from a node that is not configured"
    UNUSED_FUNCTION = "frame of a CANopen function the gateway does not use"
    EXTENDED_ID = "frame with a 29-bit identifier"
    REMOTE_FRAME = "remote frame"
    ERROR_FRAME = "CAN error frame"
    UNPARSEABLE = "frame the interface could not parse"


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """A heartbeat or boot-up (0x700 + node): the node's NMT state byte."""

    node_id: int
    state: int


@dataclass(frozen=True, slots=True)
class Emergency:
    """An EMCY (0x80 + node), CiA 301: error code, error register, manufacturer bytes."""

    node_id: int
    code: int
    error_register: int
    manufacturer: bytes


@dataclass(frozen=True, slots=True)
class Statusword:
    """TPDO1 (0x180 + node) of a CiA 402 drive: the statusword in its first two bytes."""

    node_id: int
    statusword: int


@dataclass(frozen=True, slots=True)
class Unused:
    """A frame that is fine but not the gateway's to read (SDO answers go to canopen)."""

    cob_id: int


@dataclass(frozen=True, slots=True)
class BadFrame:
    """A malformed or unexpected frame."""

    kind: Malformed
    cob_id: int
    detail: str


Frame = Heartbeat | Emergency | Statusword | Unused | BadFrame
# The heartbeat state bytes CiA 301 defines (boot-up, stopped, operational, pre-operational).
NMT_STATE_BYTES = frozenset({0x00, 0x04, 0x05, 0x7F})


def classify(
    cob_id: int,
    data: bytes,
    nodes: Collection[int],
    *,
    extended: bool = False,
    remote: bool = False,
    error: bool = False,
) -> Frame:
    """What one received frame is, for a bus with the drives `nodes` on it."""
    if error:
        return BadFrame(Malformed.ERROR_FRAME, cob_id, f"error frame 0x{cob_id:X}")
    if extended:
        return BadFrame(Malformed.EXTENDED_ID, cob_id, f"COB-ID 0x{cob_id:08X}")
    if remote:
        return BadFrame(Malformed.REMOTE_FRAME, cob_id, f"RTR on 0x{cob_id:03X}")
    if cob_id in (COB_NMT, COB_SYNC):
        return Unused(cob_id)
    function, node_id = cob_id & 0x780, cob_id & 0x07F
    if node_id not in nodes:
        return BadFrame(Malformed.UNKNOWN_NODE, cob_id, f"COB-ID 0x{cob_id:03X} (node {node_id})")
    length = len(data)
    if function == FN_HEARTBEAT:
        if length != HEARTBEAT_LEN:
            return BadFrame(Malformed.HEARTBEAT_LENGTH, cob_id, f"node {node_id}, {length} bytes")
        if data[0] not in NMT_STATE_BYTES:
            return BadFrame(
                Malformed.HEARTBEAT_STATE, cob_id, f"node {node_id}, state 0x{data[0]:02X}"
            )
        return Heartbeat(node_id, data[0])
    if function == FN_EMCY:
        if length != EMCY_LEN:
            return BadFrame(Malformed.EMCY_LENGTH, cob_id, f"node {node_id}, {length} bytes")
        code, register = struct.unpack_from("<HB", data)
        return Emergency(node_id, code, register, bytes(data[3:8]))
    if function == FN_TPDO1:
        if length < STATUSWORD_LEN:
            return BadFrame(Malformed.TPDO_SHORT, cob_id, f"node {node_id}, {length} bytes")
        return Statusword(node_id, int.from_bytes(data[0:2], "little"))
    if function in (FN_SDO_TX, FN_SDO_RX, FN_RPDO1):
        return Unused(cob_id)
    return BadFrame(Malformed.UNUSED_FUNCTION, cob_id, f"COB-ID 0x{cob_id:03X} (node {node_id})")


@dataclass(frozen=True, slots=True)
class MalformedCount:
    """How many frames of one malformed kind were seen."""

    kind: Malformed
    count: int
    first_detail: str


class MalformedLog:
    """Counts malformed frames per kind; logs a kind the first time, then a summary at most
    every SUMMARY_PERIOD_S while new ones keep coming."""

    def __init__(self, clock: Clock, summary_period_s: float = SUMMARY_PERIOD_S) -> None:
        self._clock = clock
        self._summary_period_ns = round(summary_period_s * 1e9)
        self._counts: dict[Malformed, int] = {}
        self._first: dict[Malformed, str] = {}
        self._total_at_summary = 0
        self._summary_at_ns = clock.monotonic_ns()

    @property
    def total(self) -> int:
        """Malformed frames seen in all."""
        return sum(self._counts.values())

    def counts(self) -> tuple[MalformedCount, ...]:
        """The count of every kind seen, in the order first seen."""
        return tuple(MalformedCount(k, n, self._first[k]) for k, n in self._counts.items())

    def note(self, frame: BadFrame) -> None:
        """Count one malformed frame (logged if it is the first of its kind)."""
        count = self._counts.get(frame.kind, 0) + 1
        self._counts[frame.kind] = count
        if count == 1:
            self._first[frame.kind] = frame.detail
            _log.warning(
                "malformed CAN traffic: %s (%s); further ones are only counted",
                frame.kind.value,
                frame.detail,
                extra={"can_malformed": frame.kind.name, "cob_id": frame.cob_id},
            )
            self._total_at_summary += 1  # said just now; no summary for it alone
        self.summarize()

    def summarize(self) -> None:
        """Log the counts if new frames came since the last summary, at most once a period."""
        now_ns = self._clock.monotonic_ns()
        if now_ns - self._summary_at_ns < self._summary_period_ns:
            return
        total = self.total
        if total != self._total_at_summary:
            said = ", ".join(f"{k.name.lower()} {n}" for k, n in self._counts.items())
            _log.warning(
                "malformed CAN traffic: %d frames in all since start (%s)",
                total,
                said,
            )
            self._total_at_summary = total
        self._summary_at_ns = now_ns
