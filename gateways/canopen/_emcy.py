"""EMCY codes in words: the error code classes of CiA 301 and the drive codes of CiA 402.

The table is ours, written from the code classes the two profiles define; a code it does not
name is told by its nearest class ("Current, device output side (0x2399)"), so no EMCY ever
reaches an operator as a bare number.
"""

from __future__ import annotations

from dataclasses import dataclass

EMCY_NO_ERROR = 0x0000


@dataclass(frozen=True, slots=True)
class EmcyCode:
    """One row of the table: a code (or the head of a class) and what it means."""

    code: int
    words: str


# Classes first (the code with its low digits zero), then the codes inside them; lookup goes
# from the exact code to its 0xFFF0, 0xFF00 and 0xF000 class heads.
EMCY_CODES: tuple[EmcyCode, ...] = (
    EmcyCode(0x0000, "Error reset or no error"),
    EmcyCode(0x1000, "Generic error"),
    EmcyCode(0x2000, "Current"),
    EmcyCode(0x2100, "Current, device input side"),
    EmcyCode(0x2200, "Current inside the device"),
    EmcyCode(0x2300, "Current, device output side"),
    EmcyCode(0x2310, "Continuous over-current"),
    EmcyCode(0x2320, "Short circuit or earth leakage"),
    EmcyCode(0x2330, "Earth leakage"),
    EmcyCode(0x2340, "Short circuit"),
    EmcyCode(0x3000, "Voltage"),
    EmcyCode(0x3100, "Mains voltage"),
    EmcyCode(0x3110, "Mains over-voltage"),
    EmcyCode(0x3120, "Mains under-voltage"),
    EmcyCode(0x3130, "Mains phase failure"),
    EmcyCode(0x3200, "Voltage inside the device"),
    EmcyCode(0x3210, "DC link over-voltage"),
    EmcyCode(0x3220, "DC link under-voltage"),
    EmcyCode(0x3300, "Output voltage"),
    EmcyCode(0x3310, "Output over-voltage"),
    EmcyCode(0x4000, "Temperature"),
    EmcyCode(0x4100, "Ambient temperature"),
    EmcyCode(0x4110, "Ambient over-temperature"),
    EmcyCode(0x4200, "Device temperature"),
    EmcyCode(0x4210, "Device over-temperature"),
    EmcyCode(0x4300, "Drive temperature"),
    EmcyCode(0x4310, "Drive over-temperature"),
    EmcyCode(0x4400, "Supply temperature"),
    EmcyCode(0x5000, "Device hardware"),
    EmcyCode(0x5100, "Device hardware supply"),
    EmcyCode(0x5400, "Power section"),
    EmcyCode(0x6000, "Device software"),
    EmcyCode(0x6100, "Internal software"),
    EmcyCode(0x6200, "User software"),
    EmcyCode(0x6300, "Data set"),
    EmcyCode(0x7000, "Additional modules"),
    EmcyCode(0x7100, "Power"),
    EmcyCode(0x7110, "Brake chopper"),
    EmcyCode(0x7120, "Motor"),
    EmcyCode(0x7121, "Motor blocked"),
    EmcyCode(0x7300, "Sensor"),
    EmcyCode(0x7500, "Communication"),
    EmcyCode(0x7600, "Data storage"),
    EmcyCode(0x8000, "Monitoring"),
    EmcyCode(0x8100, "Communication"),
    EmcyCode(0x8110, "CAN overrun, objects lost"),
    EmcyCode(0x8120, "CAN in error passive mode"),
    EmcyCode(0x8130, "Life guard or heartbeat error"),
    EmcyCode(0x8140, "Recovered from bus off"),
    EmcyCode(0x8150, "CAN-ID collision"),
    EmcyCode(0x8200, "Protocol error"),
    EmcyCode(0x8210, "PDO not processed, length error"),
    EmcyCode(0x8220, "PDO length exceeded"),
    EmcyCode(0x8250, "RPDO timeout"),
    EmcyCode(0x8300, "Torque control"),
    EmcyCode(0x8311, "Excess torque"),
    EmcyCode(0x8400, "Velocity speed controller"),
    EmcyCode(0x8500, "Position controller"),
    EmcyCode(0x8600, "Positioning controller"),
    EmcyCode(0x8611, "Following error"),
    EmcyCode(0x8612, "Reference limit"),
    EmcyCode(0x9000, "External error"),
    EmcyCode(0xF000, "Additional functions"),
    EmcyCode(0xFF00, "Device specific"),
)

_WORDS = {row.code: row.words for row in EMCY_CODES}
_CLASS_MASKS = (0xFFF0, 0xFF00, 0xF000)

# Bits of the error register (0x1001) an EMCY carries, CiA 301.
ERROR_REGISTER_BITS: tuple[tuple[int, str], ...] = (
    (0x01, "generic"),
    (0x02, "current"),
    (0x04, "voltage"),
    (0x08, "temperature"),
    (0x10, "communication"),
    (0x20, "device profile specific"),
    (0x80, "manufacturer specific"),
)


def emcy_text(code: int) -> str:
    """The EMCY error code in words; a code the table lacks is named by its class and number."""
    code &= 0xFFFF
    words = _WORDS.get(code)
    if words is not None:
        return words
    for mask in _CLASS_MASKS:
        words = _WORDS.get(code & mask)
        if words is not None:
            return f"{words} (0x{code:04X})"
    # 0xA000..0xEFFF: no class is defined there.
    return f"Unknown error class (0x{code:04X})"


def error_register_words(register: int) -> tuple[str, ...]:
    """The error register's set bits in words, generic first."""
    return tuple(words for bit, words in ERROR_REGISTER_BITS if register & bit)
