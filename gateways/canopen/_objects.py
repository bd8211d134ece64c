"""The CANopen objects the gateway reads, as data, and the SDO reads of them.

Every object has its index, subindex and type in one table; the boot round reads the identity
objects (CiA 301) and the statusword and TPDO1 mapping (CiA 402) through it.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from typing import Protocol

from gateways.canopen._bus import SdoRefused
from gateways.canopen._nodes import DriveIdentity


class SdoPort(Protocol):
    """What the reads need of the bus: one SDO upload."""

    async def upload(self, node_id: int, index: int, subindex: int = 0) -> bytes:
        """Read one object."""
        ...


class Kind(enum.Enum):
    """How an object's bytes read."""

    U8 = "<B"
    U16 = "<H"
    U32 = "<I"
    TEXT = "text"


@dataclass(frozen=True, slots=True)
class CanObject:
    """One object of a drive's object dictionary."""

    name: str
    index: int
    subindex: int
    kind: Kind
    # A drive may lack it (an abort is not a missing drive).
    optional: bool = False


DEVICE_TYPE = CanObject("device type", 0x1000, 0, Kind.U32)
DEVICE_NAME = CanObject("manufacturer device name", 0x1008, 0, Kind.TEXT, optional=True)
HEARTBEAT_PRODUCER = CanObject("producer heartbeat time", 0x1017, 0, Kind.U16, optional=True)
VENDOR_ID = CanObject("vendor-ID", 0x1018, 1, Kind.U32)
PRODUCT_CODE = CanObject("product code", 0x1018, 2, Kind.U32, optional=True)
REVISION = CanObject("revision number", 0x1018, 3, Kind.U32, optional=True)
SERIAL = CanObject("serial number", 0x1018, 4, Kind.U32, optional=True)
TPDO1_MAP_COUNT = CanObject("TPDO1 mapped objects", 0x1A00, 0, Kind.U8, optional=True)
TPDO1_MAP_FIRST = CanObject("TPDO1 first mapped object", 0x1A00, 1, Kind.U32, optional=True)
CONTROLWORD = CanObject("controlword", 0x6040, 0, Kind.U16)
STATUSWORD = CanObject("statusword", 0x6041, 0, Kind.U16)
# The mapping entry of the statusword, 16 bits: index, subindex, length in bits.
STATUSWORD_MAPPING = 0x60410010


async def read(port: SdoPort, node_id: int, obj: CanObject) -> int | str | None:
    """One object's value; None for an optional one the drive refuses (SDO abort)."""
    try:
        raw = await port.upload(node_id, obj.index, obj.subindex)
    except SdoRefused:
        if obj.optional:
            return None
        raise
    if obj.kind is Kind.TEXT:
        return raw.rstrip(b"\0").decode("ascii", "replace")
    size = struct.calcsize(obj.kind.value)
    return int(struct.unpack(obj.kind.value, raw[:size].ljust(size, b"\0"))[0])


async def _number(port: SdoPort, node_id: int, obj: CanObject) -> int:
    value = await read(port, node_id, obj)
    return value if isinstance(value, int) else 0


async def read_identity(port: SdoPort, node_id: int) -> DriveIdentity:
    """The boot round's identity reads: device type, name, identity, heartbeat time."""
    device_type = await _number(port, node_id, DEVICE_TYPE)
    name = await read(port, node_id, DEVICE_NAME)
    return DriveIdentity(
        device_type=device_type,
        name=name if isinstance(name, str) else "",
        vendor_id=await _number(port, node_id, VENDOR_ID),
        product_code=await _number(port, node_id, PRODUCT_CODE),
        revision=await _number(port, node_id, REVISION),
        serial=await _number(port, node_id, SERIAL),
        heartbeat_producer_ms=await _number(port, node_id, HEARTBEAT_PRODUCER),
    )


async def read_statusword(port: SdoPort, node_id: int) -> int:
    """The statusword (0x6041) by SDO."""
    return await _number(port, node_id, STATUSWORD)


async def statusword_mapped_first(port: SdoPort, node_id: int) -> bool:
    """TPDO1 maps the statusword first (0x1A00:1), as the gateway reads its bytes 0-1.

    A drive that does not say (the mapping refused) is taken on the standard first mapping."""
    count = await read(port, node_id, TPDO1_MAP_COUNT)
    if count is None:
        return True
    if count == 0:
        return False
    first = await read(port, node_id, TPDO1_MAP_FIRST)
    return first is None or first == STATUSWORD_MAPPING
