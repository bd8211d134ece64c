"""The mock's hostile answers for the PLC fuzzer: garbage images, reads of the wrong length and
storms of Modbus exceptions, seen by a real Modbus client."""

from __future__ import annotations

import struct

import pytest
from pymodbus.client import AsyncModbusTcpClient

from mockplc import MockPlc, Reg, RobotMode
from mockplc._faulttypes import MODBUS_EXCEPTION_CODES, WRONG_LENGTH_VARIANTS
from mockplc._proxy import bend_read_answer

from .conftest import UNIT, wait_until

pytestmark = pytest.mark.timeout(30)


async def _status(client: AsyncModbusTcpClient) -> list[int]:
    reply = await client.read_holding_registers(0, count=40, device_id=UNIT)
    assert not reply.isError(), reply
    return list(reply.registers)


def _sound(image: list[int]) -> bool:
    return image[Reg.MAP_VERSION] == 0x0100 and image[Reg.SAFETY_STATUS] ^ image[16] == 0xFFFF


async def test_garbage_image_serves_random_words_then_the_cell_again(
    mock_plc: MockPlc, client: AsyncModbusTcpClient
) -> None:
    assert _sound(await _status(client))
    await mock_plc.inject("garbage-image", variant="random", seed=7)
    seen = {tuple(await _status(client)) for _ in range(5)}
    assert not any(_sound(list(image)) for image in seen)
    await wait_until(
        lambda: _distinct(client, seen), timeout_s=1.0, what="a new garbage block per scan"
    )
    # The request block is the supervisor's, untouched by the garbage.
    assert not (await client.write_registers(Reg.SUP_HEARTBEAT, [321], device_id=UNIT)).isError()
    heartbeat = await client.read_holding_registers(Reg.SUP_HEARTBEAT, count=1, device_id=UNIT)
    assert heartbeat.registers == [321]
    await mock_plc.inject("garbage-image", variant="zeros")
    assert await _status(client) == [0] * 40
    await mock_plc.inject("garbage-image", variant="ones")
    assert await _status(client) == [0xFFFF] * 40
    await mock_plc.clear("garbage-image")
    image = await wait_until(lambda: _sound_image(client), what="the sound image back")
    assert image[Reg.ROBOT_MODE] == RobotMode.IDLE  # the cell ran on underneath


async def _distinct(client: AsyncModbusTcpClient, seen: set[tuple[int, ...]]) -> bool:
    before = len(seen)
    seen.add(tuple(await _status(client)))
    return len(seen) > before


async def _sound_image(client: AsyncModbusTcpClient) -> list[int] | None:
    image = await _status(client)
    return image if _sound(image) else None


@pytest.mark.parametrize(
    ("variant", "registers"), [("short", 39), ("long", 41), ("empty", 0)], ids=str
)
async def test_wrong_length_answers_a_read_with_another_count(
    mock_plc: MockPlc, client: AsyncModbusTcpClient, variant: str, registers: int
) -> None:
    await mock_plc.inject("wrong-length", variant=variant)
    reply = await client.read_holding_registers(0, count=40, device_id=UNIT)
    assert not reply.isError() and len(reply.registers) == registers
    # Writes pass as they are.
    written = await client.write_registers(Reg.SUP_HEARTBEAT, [5], device_id=UNIT)
    assert not written.isError()
    await mock_plc.clear("wrong-length")
    assert len(await _status(client)) == 40


def _read_answer(words: list[int]) -> bytes:
    pdu = bytes([3, 2 * len(words)]) + struct.pack(f">{len(words)}H", *words)
    return struct.pack(">HHHB", 9, 0, 1 + len(pdu), 1) + pdu


@pytest.mark.parametrize("variant", WRONG_LENGTH_VARIANTS)
def test_a_bent_answer_stays_a_well_formed_frame(variant: str) -> None:
    frame = _read_answer([1, 2, 3])
    bent = bend_read_answer(frame, variant)
    assert bent[:4] == frame[:4] and bent[6] == 1  # same transaction and unit
    (length,) = struct.unpack(">H", bent[4:6])
    assert length == len(bent) - 6, "the MBAP length counts what is sent"
    sent = len(bent) - 9
    claimed = bent[8]
    expected = {"short": (4, 4), "long": (8, 8), "odd": (7, 7), "lying": (6, 16), "empty": (0, 0)}
    assert (sent, claimed) == expected[variant]


def test_only_a_whole_read_answer_is_bent() -> None:
    write_answer = struct.pack(">HHHBBHH", 1, 0, 6, 1, 16, 100, 1)
    exception = struct.pack(">HHHBBB", 1, 0, 3, 1, 0x83, 2)
    two_frames = _read_answer([1]) + _read_answer([2])
    for frame in (write_answer, exception, two_frames, b"\x00\x01"):
        assert bend_read_answer(frame, "short") == frame


async def test_an_exception_storm_refuses_with_codes_drawn_from_its_seed(
    mock_plc: MockPlc, client: AsyncModbusTcpClient
) -> None:
    async def codes(count: int) -> list[int]:
        found = []
        for _ in range(count):
            reply = await client.read_holding_registers(0, count=40, device_id=UNIT)
            found.append(reply.exception_code if reply.isError() else 0)
        return found

    await mock_plc.inject("exception-storm", seed=11)
    first = await codes(30)
    assert 0 not in first and set(first) <= set(MODBUS_EXCEPTION_CODES) and len(set(first)) > 3
    await mock_plc.inject("exception-storm", seed=11)  # reseeded: the same draws again
    assert await codes(30) == first
    await mock_plc.inject("exception-storm", rate=0.5, seed=3)
    mixed = await codes(60)
    assert 0 in mixed and any(mixed)
    await mock_plc.clear("exception-storm")
    assert await codes(5) == [0] * 5
