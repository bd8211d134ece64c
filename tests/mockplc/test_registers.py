"""The register map of DESIGN §4.1 as data."""

from __future__ import annotations

from mockplc import REGISTER_COUNT, REGISTER_MAP, Reg
from mockplc._registers import STATUS_BLOCK_END, WRITABLE_ADDRESSES, decode_points


def test_every_address_has_one_point() -> None:
    addresses = [address for point in REGISTER_MAP for address in point.addresses]
    assert len(addresses) == len(set(addresses))
    assert {point.name for point in REGISTER_MAP} == {reg.name for reg in Reg}
    assert all(point.address == Reg[point.name] for point in REGISTER_MAP)
    assert max(addresses) < REGISTER_COUNT


def test_only_100_to_104_are_writable() -> None:
    request_block = frozenset(range(100, 105))
    assert request_block == WRITABLE_ADDRESSES
    assert all(not point.writable for point in REGISTER_MAP if point.address < STATUS_BLOCK_END)
    assert STATUS_BLOCK_END == 40


def test_every_point_is_documented() -> None:
    assert all(point.doc for point in REGISTER_MAP)


def test_decode_combines_u32_high_word_first() -> None:
    image = [0] * REGISTER_COUNT
    image[Reg.PLC_UPTIME_S], image[Reg.PLC_UPTIME_S + 1] = 0x0001, 0x1170
    decoded = decode_points(image)
    assert decoded["PLC_UPTIME_S"] == 70_000
    assert len(decoded) == len(REGISTER_MAP)
