"""The CAN journal: every frame the simulated drives received that was addressed to them.

Frames arrive on canopen's notifier threads and are read from the event loop, so the journal
has a lock of its own. It keeps the newest entries; the index goes on counting past the bound.
"""

from __future__ import annotations

import enum
import itertools
import threading
from collections import deque
from dataclasses import dataclass

CAN_JOURNAL_CAPACITY = 10_000


class FrameKind(enum.StrEnum):
    """What a received frame was, by its COB-ID."""

    SDO = "sdo"
    RPDO = "rpdo"
    NMT = "nmt"
    SYNC = "sync"


@dataclass(frozen=True, slots=True)
class CanFrameRecord:
    """One received frame, decoded as far as the drive understood it."""

    cob_id: int
    node: int
    drive: str
    kind: FrameKind
    data: bytes
    # Why the drive did not act on it (missing, nmt-stopped, not-operational); "" if it did.
    dropped: str = ""
    # SDO: the request's command ("upload", "download", "segment", "abort", "block").
    sdo_command: str = ""
    # SDO initiate requests and aborts: the object addressed; an expedited download's value, an
    # abort's abort code.
    od_index: int | None = None
    od_subindex: int | None = None
    value: int | None = None
    # RPDO1: the controlword it carried.
    controlword: int | None = None
    # NMT: the command specifier (0x01 start, 0x02 stop, 0x80 pre-op, 0x81, 0x82 resets).
    nmt_command: int | None = None


@dataclass(frozen=True, slots=True)
class CanJournalEntry:
    """A record with its running index and when it was received (the bus's wall clock)."""

    index: int
    wall_time_s: float
    record: CanFrameRecord

    def to_json(self) -> dict[str, object]:
        """The entry as the control protocol sends it."""
        record = self.record
        entry: dict[str, object] = {
            "index": self.index,
            "time_s": round(self.wall_time_s, 6),
            "cob_id": record.cob_id,
            "node": record.node,
            "drive": record.drive,
            "kind": record.kind.value,
            "data": record.data.hex(),
            "dropped": record.dropped or None,
        }
        if record.kind is FrameKind.SDO:
            entry.update(
                sdo_command=record.sdo_command,
                write=record.sdo_command == "download",
                od_index=record.od_index,
                od_subindex=record.od_subindex,
                value=record.value,
            )
        elif record.kind is FrameKind.RPDO:
            entry["controlword"] = record.controlword
        elif record.kind is FrameKind.NMT:
            entry["nmt_command"] = record.nmt_command
        return entry


class CanJournal:
    """The newest `capacity` received frames; thread-safe."""

    def __init__(self, capacity: int = CAN_JOURNAL_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError("the CAN journal must hold at least one entry")
        self._entries: deque[CanJournalEntry] = deque(maxlen=capacity)
        self._total = 0
        self._lock = threading.Lock()

    @property
    def total(self) -> int:
        """How many frames were ever recorded: the index of the newest, 0 when none."""
        with self._lock:
            return self._total

    def record(self, record: CanFrameRecord, wall_time_s: float) -> None:
        """Append one received frame."""
        with self._lock:
            self._total += 1
            self._entries.append(CanJournalEntry(self._total, wall_time_s, record))

    def since(self, index: int) -> tuple[CanJournalEntry, ...]:
        """The kept entries with an index above `index`, oldest first."""
        with self._lock:
            wanted = max(0, min(self._total - index, len(self._entries)))
            newest_first = tuple(itertools.islice(reversed(self._entries), wanted))
        return newest_first[::-1]


def _sdo_command(first_byte: int) -> str:
    # The client command specifier, bits 5..7 of the first byte (CiA 301 7.2.4.3).
    return {0: "segment", 1: "download", 2: "upload", 4: "abort", 5: "block", 6: "block"}.get(
        first_byte >> 5, "unknown"
    )


def decode_frame(cob_id: int, data: bytes, node: int, drive: str) -> CanFrameRecord | None:
    """The record of a frame if it is addressed to `node` (or to every node), else None."""
    if cob_id == 0x000:
        if len(data) < 2 or data[1] not in (0, node):
            return None
        return CanFrameRecord(cob_id, node, drive, FrameKind.NMT, data, nmt_command=data[0])
    if cob_id == 0x080:
        return CanFrameRecord(cob_id, node, drive, FrameKind.SYNC, data)
    if cob_id == 0x200 + node:
        controlword = int.from_bytes(data[:2], "little") if len(data) >= 2 else None
        return CanFrameRecord(cob_id, node, drive, FrameKind.RPDO, data, controlword=controlword)
    if cob_id != 0x600 + node:
        return None
    command = _sdo_command(data[0]) if data else "unknown"
    if command not in ("download", "upload", "abort") or len(data) < 4:
        return CanFrameRecord(cob_id, node, drive, FrameKind.SDO, data, sdo_command=command)
    value = None
    expedited, size_given = data[0] & 0x02, data[0] & 0x01
    if command == "download" and expedited and len(data) == 8:
        unused = (data[0] >> 2) & 0x03 if size_given else 0
        value = int.from_bytes(data[4 : 8 - unused], "little")
    elif command == "abort" and len(data) == 8:
        value = int.from_bytes(data[4:8], "little")
    return CanFrameRecord(
        cob_id,
        node,
        drive,
        FrameKind.SDO,
        data,
        sdo_command=command,
        od_index=int.from_bytes(data[1:3], "little"),
        od_subindex=data[3],
        value=value,
    )
