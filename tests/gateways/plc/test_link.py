"""ModbusPlcLink against the real mock PLC: requests, error translation, outages, reconnects."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import pytest

from cell import SystemClock
from gateways.plc import (
    ModbusPlcLink,
    PlcExceptionResponse,
    PlcLinkError,
    PlcTimeoutError,
)
from tests.conftest import free_port
from tests.gateways.plc.conftest import MockPlcProcess, eventually, launch_mock_plc

pytestmark = pytest.mark.timeout(60)


def test_a_timeout_is_a_link_error_and_a_builtin_timeout() -> None:
    assert issubclass(PlcTimeoutError, PlcLinkError)
    assert issubclass(PlcTimeoutError, TimeoutError)


async def test_reads_and_writes(mock_plc: MockPlcProcess) -> None:
    async with ModbusPlcLink(mock_plc.host, mock_plc.port, clock=SystemClock()) as link:
        assert link.is_up
        image = await link.read_status_block()
        assert len(image) == 40
        assert image[0] == 0x0100
        await link.write_block(100, [4321])
        assert await link.read_back(100, 1) == (4321,)
        stats = link.statistics()
        assert stats.up and stats.requests >= 4 and stats.failures == 0


async def test_a_refused_write_is_an_exception_response_and_the_link_stays_up(
    mock_plc: MockPlcProcess,
) -> None:
    async with ModbusPlcLink(mock_plc.host, mock_plc.port, clock=SystemClock()) as link:
        with pytest.raises(PlcExceptionResponse) as refused:
            await link.write_block(10, [0xFFFF])  # SAFETY_STATUS is read-only
        assert refused.value.exception_code == 2
        assert refused.value.function_code == 0x90
        assert refused.value.exception_text == "illegal data address"
        assert link.is_up
        assert len(await link.read_status_block()) == 40


async def test_bad_arguments_are_programming_errors(mock_plc: MockPlcProcess) -> None:
    async with ModbusPlcLink(mock_plc.host, mock_plc.port, clock=SystemClock()) as link:
        with pytest.raises(ValueError):
            await link.read_back(0, 0)
        with pytest.raises(ValueError):
            await link.write_block(100, [0x10000])
        with pytest.raises(ValueError):
            await link.write_block(100, [])


async def test_a_slow_answer_is_a_timeout_and_the_link_reconnects(
    mock_plc: MockPlcProcess,
) -> None:
    async with ModbusPlcLink(mock_plc.host, mock_plc.port, clock=SystemClock()) as link:
        await mock_plc.inject("latency", "500")
        started = time.monotonic()
        with pytest.raises(PlcTimeoutError):
            await link.read_status_block()
        waited_ms = (time.monotonic() - started) * 1000
        assert 280 <= waited_ms <= 450, waited_ms
        assert not link.is_up
        started = time.monotonic()
        with pytest.raises(PlcLinkError, match="down"):
            await link.read_status_block()
        assert time.monotonic() - started < 0.01  # no waiting during an outage
        await mock_plc.clear("latency")
        await eventually(lambda: link.is_up, timeout_s=3.0, what="reconnect")
        assert len(await link.read_status_block()) == 40


async def test_starting_before_the_plc(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """A gateway up before its PLC fails fast meanwhile and connects once the PLC appears."""
    caplog.set_level(logging.INFO, logger="gateways.plc")
    port = free_port()
    async with ModbusPlcLink(
        "127.0.0.1", port, clock=SystemClock(), reconnect_delay_max_s=0.4
    ) as link:
        assert not link.is_up
        for _ in range(20):
            started = time.monotonic()
            with pytest.raises(PlcLinkError):
                await link.read_status_block()
            assert time.monotonic() - started < 0.01
        async with launch_mock_plc(tmp_path / "mockplc.log", port=port):
            await eventually(lambda: link.is_up, timeout_s=3.0, what="connect")
            assert len(await link.read_status_block()) == 40
            assert link.reconnects == 1
            messages = [r.getMessage() for r in caplog.records if r.name == "gateways.plc._link"]
    assert sum("down" in message for message in messages) == 1, messages
    assert sum("recovered" in message for message in messages) == 1, messages


async def test_aclose_is_idempotent(mock_plc: MockPlcProcess) -> None:
    link = ModbusPlcLink(mock_plc.host, mock_plc.port, clock=SystemClock())
    async with link:
        pass
    await link.aclose()
    assert not link.is_up
    with pytest.raises(PlcLinkError):
        await link.read_status_block()
