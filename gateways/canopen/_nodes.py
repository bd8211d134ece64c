"""One drive as the gateway follows it: what its frames and SDO answers said, and when.

`DriveTracker` is pure state on times handed in (the supervisor owns the clock): a heartbeat
moves the NMT state and the heartbeat time, a status PDO or SDO read the statusword, an EMCY
the last emergency; `check` judges the heartbeat against the consumer timeout and latches
`heartbeat_lost` once a heard heartbeat stops, until an approved fault reset clears it.
"""

from __future__ import annotations

from dataclasses import dataclass

from cell import Cia402State, DriveEmcy, DriveSnapshot, NmtState, cia402_state
from cell._drivetypes import NEVER_HEARD_MS
from gateways.canopen._emcy import EMCY_NO_ERROR, emcy_text

# The heartbeat's state byte (CiA 301); 0x00 is the boot-up message.
NMT_BOOT_UP = 0x00
NMT_BY_BYTE = {
    0x00: NmtState.INITIALISING,
    0x04: NmtState.STOPPED,
    0x05: NmtState.OPERATIONAL,
    0x7F: NmtState.PRE_OPERATIONAL,
}
# Device type 0x1000, low word: the device profile number of CiA 402 drives.
CIA402_PROFILE = 0x0192


@dataclass(frozen=True, slots=True)
class DriveIdentity:
    """What the boot round read by SDO from a drive."""

    device_type: int
    name: str
    vendor_id: int
    product_code: int
    revision: int
    serial: int
    heartbeat_producer_ms: int

    @property
    def profile(self) -> int:
        """The device profile number (the device type's low word)."""
        return self.device_type & 0xFFFF

    @property
    def is_drive(self) -> bool:
        """The node says it is a CiA 402 drive."""
        return self.profile == CIA402_PROFILE


class DriveTracker:
    """The gateway's running view of one drive."""

    def __init__(self, name: str, node_id: int, heartbeat_timeout_ms: int) -> None:
        self.name = name
        self.node_id = node_id
        self._timeout_ns = heartbeat_timeout_ms * 1_000_000
        self.identity: DriveIdentity | None = None
        self.present = False
        self.nmt = NmtState.UNKNOWN
        self.statusword: int | None = None
        self.heartbeat_at_ns: int | None = None
        self.heartbeat_lost = False
        self.last_emcy: DriveEmcy | None = None
        self.detail = "not identified yet"

    # -- what the bus says ---------------------------------------------------------------

    def heartbeat(self, state_byte: int, at_ns: int) -> bool:
        """Take a heartbeat; True when the node (re)booted or fell back to pre-operational and
        so needs an NMT start."""
        self.heartbeat_at_ns = at_ns
        self.nmt = NMT_BY_BYTE.get(state_byte, NmtState.UNKNOWN)
        return self.nmt in (NmtState.INITIALISING, NmtState.PRE_OPERATIONAL)

    def status(self, statusword: int) -> None:
        """Take a statusword (from TPDO1 or an SDO read of 0x6041)."""
        self.statusword = statusword & 0xFFFF

    def emergency(self, code: int, error_register: int, wall_ns: int) -> None:
        """Take an EMCY; code 0 (error reset) clears the active one."""
        if code == EMCY_NO_ERROR:
            if self.last_emcy is not None:
                last = self.last_emcy
                self.last_emcy = DriveEmcy(last.code, error_register, last.text, last.at_ns, False)
            return
        self.last_emcy = DriveEmcy(code, error_register, emcy_text(code), wall_ns, True)

    def identified(self, identity: DriveIdentity, statusword: int) -> None:
        """The boot round's SDO reads came back."""
        self.identity = identity
        self.present = True
        self.status(statusword)
        self.detail = (
            f"{identity.name or 'unnamed'} vendor 0x{identity.vendor_id:08X} "
            f"product 0x{identity.product_code:08X}"
        )
        if not identity.is_drive:
            self.detail += f"; device profile {identity.profile} is not CiA 402"

    def missing(self, why: str) -> None:
        """The node did not answer its boot round."""
        self.present = False
        self.detail = why

    # -- judgement -----------------------------------------------------------------------

    def heartbeat_fresh(self, now_ns: int) -> bool:
        """A heartbeat came within the consumer timeout."""
        at = self.heartbeat_at_ns
        return at is not None and now_ns - at <= self._timeout_ns

    def heartbeat_deadline_ns(self) -> int | None:
        """When the heartbeat goes stale if none comes; None when none was ever heard."""
        if self.heartbeat_at_ns is None:
            return None
        return self.heartbeat_at_ns + self._timeout_ns

    def check(self, now_ns: int) -> bool:
        """Latch `heartbeat_lost` if a heard heartbeat has stopped; True when it just did."""
        if self.heartbeat_lost or self.heartbeat_at_ns is None or self.heartbeat_fresh(now_ns):
            return False
        self.heartbeat_lost = True
        return True

    def clear_heartbeat_lost(self, now_ns: int) -> bool:
        """Clear the latch (an approved fault reset) if the heartbeat is fresh again."""
        if self.heartbeat_lost and self.heartbeat_fresh(now_ns):
            self.heartbeat_lost = False
            return True
        return not self.heartbeat_lost

    def snapshot(self, now_ns: int) -> DriveSnapshot:
        """The drive for the board at `now_ns`."""
        at = self.heartbeat_at_ns
        age_ms = NEVER_HEARD_MS if at is None else max(0, (now_ns - at) // 1_000_000)
        statusword = self.statusword
        return DriveSnapshot(
            name=self.name,
            node_id=self.node_id,
            present=self.present,
            nmt=self.nmt,
            state=Cia402State.UNKNOWN if statusword is None else cia402_state(statusword),
            statusword=statusword or 0,
            heartbeat_fresh=self.heartbeat_fresh(now_ns),
            heartbeat_age_ms=age_ms,
            heartbeat_lost=self.heartbeat_lost,
            last_emcy=self.last_emcy,
            detail=self.detail,
        )
