"""EMCY codes in words: the CiA 301 / 402 classes, and a code the table lacks by its class."""

from __future__ import annotations

import pytest

from gateways.canopen import EMCY_CODES, emcy_text, error_register_words


@pytest.mark.parametrize(
    ("code", "words"),
    [
        (0x0000, "Error reset or no error"),
        (0x1000, "Generic error"),
        (0x2310, "Continuous over-current"),
        (0x2320, "Short circuit or earth leakage"),
        (0x3110, "Mains over-voltage"),
        (0x3120, "Mains under-voltage"),
        (0x3210, "DC link over-voltage"),
        (0x3220, "DC link under-voltage"),
        (0x4210, "Device over-temperature"),
        (0x7121, "Motor blocked"),
        (0x8110, "CAN overrun, objects lost"),
        (0x8120, "CAN in error passive mode"),
        (0x8130, "Life guard or heartbeat error"),
        (0x8140, "Recovered from bus off"),
        (0x8611, "Following error"),
        (0x9000, "External error"),
        (0xF000, "Additional functions"),
        (0xFF00, "Device specific"),
    ],
)
def test_known_codes_read_in_words(code: int, words: str) -> None:
    assert emcy_text(code) == words


@pytest.mark.parametrize(
    ("code", "words"),
    [
        (0x2399, "Current, device output side (0x2399)"),  # nearest: the 0x2300 class
        (0x2315, "Continuous over-current (0x2315)"),  # inside the 0x2310 group
        (0x3001, "Voltage (0x3001)"),
        (0x5123, "Device hardware supply (0x5123)"),
        (0x6ABC, "Device software (0x6ABC)"),
        (0x8F00, "Monitoring (0x8F00)"),
        (0xFF42, "Device specific (0xFF42)"),
        (0xF123, "Additional functions (0xF123)"),
        (0xA000, "Unknown error class (0xA000)"),
    ],
)
def test_an_unknown_code_is_told_by_its_class_and_number(code: int, words: str) -> None:
    assert emcy_text(code) == words


def test_every_class_head_of_cia301_is_in_the_table() -> None:
    heads = {row.code for row in EMCY_CODES}
    for head in (0x0000, 0x1000, 0x2000, 0x2100, 0x2200, 0x2300, 0x3000, 0x4000, 0x5000):
        assert head in heads
    for head in (0x6000, 0x7000, 0x8000, 0x9000, 0xF000, 0xFF00):
        assert head in heads
    assert len(heads) == len(EMCY_CODES), "a code twice in the table"


def test_error_register_bits_in_words() -> None:
    assert error_register_words(0x00) == ()
    assert error_register_words(0x03) == ("generic", "current")
    assert error_register_words(0x91) == ("generic", "communication", "manufacturer specific")
