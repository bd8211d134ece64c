"""A Modbus master that is not pymodbus (Debian's mbpoll) reads the map and is refused writes."""

from __future__ import annotations

import asyncio
import re
import shutil

import pytest

from mockplc import MockPlc, Reg

MBPOLL = shutil.which("mbpoll")


@pytest.fixture
def mbpoll() -> str:
    if MBPOLL is None:
        pytest.fail("mbpoll is not installed: `make setup` installs it (apt-get install mbpoll)")
    return MBPOLL


async def run_mbpoll(
    mbpoll: str, plc: MockPlc, *values: str, reference: int, count: int = 1
) -> tuple[int, str, str]:
    """Read `count` registers from `reference`, or write `values` there (mbpoll's syntax)."""
    host, port = plc.modbus_address
    # -0: 0-based references as in the map; -1: poll once; -t 4: holding registers.
    command = [mbpoll, "-m", "tcp", "-a", "1", "-0", "-1", "-t", "4", "-o", "1"]
    command += ["-p", str(port), "-r", str(reference)]
    command += [host, *values] if values else ["-c", str(count), host]
    process = await asyncio.create_subprocess_exec(
        *command, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    stdout, stderr = await asyncio.wait_for(process.communicate(), timeout=10)
    assert process.returncode is not None
    return process.returncode, stdout.decode(), stderr.decode()


async def test_mbpoll_reads_registers_0_to_39(mbpoll: str, mock_plc: MockPlc) -> None:
    code, stdout, stderr = await run_mbpoll(mbpoll, mock_plc, reference=0, count=40)
    assert code == 0, stderr
    values = {int(a): int(v) for a, v in re.findall(r"^\[(\d+)\]:\s+(\d+)", stdout, re.M)}
    assert sorted(values) == list(range(40))
    assert values[Reg.MAP_VERSION] == 0x0100
    assert values[Reg.SAFETY_STATUS] ^ values[Reg.SAFETY_STATUS_INV] == 0xFFFF


async def test_mbpoll_write_to_address_0_is_refused(mbpoll: str, mock_plc: MockPlc) -> None:
    code, _, stderr = await run_mbpoll(mbpoll, mock_plc, "5", reference=0)
    assert code != 0
    assert "Illegal data address" in stderr  # Modbus exception 2
    assert mock_plc.registers()[Reg.MAP_VERSION] == 0x0100
    assert mock_plc.statistics().writes_refused == 1


async def test_mbpoll_may_write_the_speed_override(mbpoll: str, mock_plc: MockPlc) -> None:
    code, stdout, stderr = await run_mbpoll(mbpoll, mock_plc, "40", reference=104)
    assert code == 0, stderr
    assert "Written 1 references" in stdout
    assert mock_plc.registers()[Reg.SPEED_OVERRIDE_PCT] == 40
