"""OpcUaPlcLink against the mock's real OPC UA server on 127.0.0.1: the same memory as Modbus,
the write rules, outages and reconnects, and the staleness bound on an injected clock."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from pathlib import Path

import pytest

from cell import (
    Clock,
    CommandKind,
    CommandOutcome,
    ConfigError,
    FakeClock,
    SafetyReason,
    SystemClock,
    load_settings,
)
from gateways.plc import (
    CommandExecutor,
    ModbusPlcLink,
    OpcUaPlcLink,
    PlcLinkError,
    PlcPoller,
    PlcStatusRefusal,
    PlcTimeoutError,
)
from gateways.plc._registers import CMD_SEQ, PLC_HEARTBEAT, PLC_SCAN_TIME_MS, PLC_UPTIME_S
from gateways.plc._service import opcua_endpoint
from tests.gateways.plc.conftest import Gateway, Ledger, MockPlcProcess, eventually, launch_mock_plc

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
async def opcua_plc(tmp_path: Path) -> AsyncIterator[MockPlcProcess]:
    """The mock PLC as a subprocess serving Modbus and OPC UA on free ports."""
    async with launch_mock_plc(tmp_path / "mockplc.log", opcua_port=0) as plc:
        assert plc.opcua_endpoint.startswith("opc.tcp://127.0.0.1:")
        yield plc


def _link(plc: MockPlcProcess, clock: Clock | None = None) -> OpcUaPlcLink:
    return OpcUaPlcLink(plc.opcua_endpoint, clock=clock or SystemClock(), allow_no_security=True)


def test_no_security_is_refused_unless_allowed() -> None:
    with pytest.raises(ValueError, match="SignAndEncrypt"):
        OpcUaPlcLink("opc.tcp://127.0.0.1:4841/", clock=SystemClock(), allow_no_security=False)


async def test_the_status_block_is_the_modbus_read_of_the_same_memory(
    opcua_plc: MockPlcProcess,
) -> None:
    await opcua_plc.inject("freeze-heartbeat")
    await opcua_plc.inject("freeze-safety-heartbeat")
    async with (
        _link(opcua_plc) as link,
        ModbusPlcLink(opcua_plc.host, opcua_plc.port, clock=SystemClock()) as modbus,
    ):
        assert link.is_up
        over_opcua = await link.read_status_block()
        over_modbus = await modbus.read_status_block()
        moving = {PLC_SCAN_TIME_MS.address, PLC_UPTIME_S.address, PLC_UPTIME_S.address + 1}
        assert len(over_opcua) == 40
        assert over_opcua[0] == 0x0100
        assert [w for i, w in enumerate(over_opcua) if i not in moving] == [
            w for i, w in enumerate(over_modbus) if i not in moving
        ]
        assert await link.read_back(PLC_HEARTBEAT.address, 1) == (over_opcua[2],)
        # A write over OPC UA is read back over both.
        await link.write_block(100, [4321])
        assert await link.read_back(100, 1) == (4321,)
        assert await modbus.read_back(100, 1) == (4321,)


async def test_only_100_to_104_are_writable(opcua_plc: MockPlcProcess) -> None:
    async with _link(opcua_plc) as link:
        with pytest.raises(PlcStatusRefusal) as refused:
            await link.write_block(10, [0xFFFF])  # SAFETY_STATUS is read-only
        assert refused.value.status_name == "BadNotWritable"
        assert refused.value.exception_code == 0
        assert "OPC UA status BadNotWritable" in refused.value.refusal_text
        assert link.is_up
        await link.write_block(101, [3, 0, 77, 100])
        assert await link.read_back(101, 4) == (3, 0, 77, 100)
        with pytest.raises(ValueError):
            await link.write_block(100, [0x10000])


async def test_drop_link_is_down_logged_once_then_reconnects(
    opcua_plc: MockPlcProcess, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="gateways.plc")
    async with _link(opcua_plc) as link:
        await opcua_plc.inject("drop-link")
        await eventually(lambda: not link.is_up, timeout_s=2.0, what="link down")
        with pytest.raises(PlcLinkError, match="down"):
            await link.read_status_block()
        failures = link.statistics().failures
        await eventually(
            lambda: link.statistics().failures >= failures + 2, timeout_s=3.0, what="retries"
        )
        await opcua_plc.clear("drop-link")
        await eventually(lambda: link.is_up, timeout_s=5.0, what="reconnect")
        assert len(await link.read_status_block()) == 40
        assert link.reconnects == 1
    messages = [r.getMessage() for r in caplog.records if r.name == "gateways.plc._opcua_link"]
    assert sum(" down: " in m for m in messages) == 1, messages
    assert sum("recovered" in m for m in messages) == 1, messages


async def test_blackhole_is_stale_within_the_bound_on_an_injected_clock(
    opcua_plc: MockPlcProcess,
) -> None:
    clock = FakeClock()
    async with _link(opcua_plc, clock) as link:
        assert link.is_up
        await opcua_plc.send({"op": "inject", "kind": "blackhole", "args": {}})

        # Wait (on the real clock) until no publish gets through any more.
        async def silent() -> bool:
            before = link.publishes
            await asyncio.sleep(0.15)
            return link.publishes == before

        for _ in range(20):
            if await silent():
                break
        else:
            raise AssertionError("publishes kept arriving through the blackhole")
        image = await link.read_status_block()  # still fresh on the fake clock
        await clock.advance(0.1)
        # Past the fresh window a read waits for the next publish instead of answering.
        reading = asyncio.create_task(link.read_status_block())
        await clock.advance(0.3)
        assert not reading.done() and link.is_up
        await clock.advance(0.11)  # 0.51 s of silence: past the 0.5 s bound
        with pytest.raises(PlcTimeoutError, match="no data change or keep-alive"):
            await reading
        assert not link.is_up
        assert len(image) == 40


async def test_a_gateway_on_opcua_gives_the_modbus_semantics(opcua_plc: MockPlcProcess) -> None:
    """The poller and the unchanged command executor on the OPC UA link."""
    clock = SystemClock()
    safety: list[object] = []

    async def on_safety(snapshot: object) -> None:
        safety.append(snapshot)

    async def on_status(value: object) -> None:
        pass

    async with (
        _link(opcua_plc) as link,
        PlcPoller(
            link, clock, source=link.address, on_safety=on_safety, on_status=on_status
        ) as poller,
    ):
        ledger = Ledger()
        executor = CommandExecutor(link, clock, poller.view, ledger)
        gateway = Gateway(link, poller, executor, ledger, clock)  # type: ignore[arg-type]
        await gateway.until_safety(lambda s: s.ok, timeout_s=3.0, what="ok over OPC UA")
        await eventually(lambda: poller.status.cmd_enabled, timeout_s=2.0, what="ready")
        selected = await executor.execute(CommandKind.SELECT_PROGRAM, gateway.frame(), program=2)
        assert selected.outcome is CommandOutcome.ACCEPTED, selected.detail
        await opcua_plc.inject("estop")
        snapshot = await gateway.until_safety(
            lambda s: SafetyReason.ESTOP in s.reasons, timeout_s=1.0, what="estop"
        )
        assert snapshot.source.startswith("opc.tcp://")
        seq_before = await link.read_back(CMD_SEQ.address, 1)
        start = await executor.execute(CommandKind.START, gateway.frame())
        assert start.outcome is CommandOutcome.REJECTED_UNSAFE
        assert await link.read_back(CMD_SEQ.address, 1) == seq_before
        await opcua_plc.clear("estop")
        await opcua_plc.inject("safety-reset")
        await gateway.until_safety(lambda s: s.ok, timeout_s=2.0, what="ok after reset")
        # A silent PLC: DATA_STALE first (before the link gives up), then LINK_DOWN.
        await opcua_plc.send({"op": "inject", "kind": "blackhole", "args": {}})
        stale = await gateway.until_safety(lambda s: not s.ok, timeout_s=1.0, what="not ok")
        assert stale.reasons == (SafetyReason.DATA_STALE,)
        await gateway.until_safety(lambda s: not s.link_up, timeout_s=2.0, what="link down")
        await opcua_plc.clear("blackhole")
        await gateway.until_safety(lambda s: s.ok, timeout_s=6.0, what="ok after blackhole")


def test_config_refuses_opcua_outside_sim_and_finds_the_mock_in_sim() -> None:
    with pytest.raises(ConfigError, match="SignAndEncrypt"):
        load_settings(None, {"sim": False, "plc_protocol": "opcua"})
    settings = load_settings(None, {"sim": True, "plc_protocol": "opcua"})
    assert opcua_endpoint(settings) == "opc.tcp://127.0.0.1:4841/"
    custom = load_settings(None, {"sim": True, "plc_opcua_endpoint": "opc.tcp://192.0.2.10:4840/"})
    assert opcua_endpoint(custom) == "opc.tcp://192.0.2.10:4840/"


async def test_cut_frames_break_the_link_without_a_traceback_in_the_log(
    opcua_plc: MockPlcProcess, caplog: pytest.LogCaptureFixture
) -> None:
    """Frames cut short make asyncua's client fail to decode a publish answer; it logs that
    with a traceback unless the link turns it into one line (the break is logged by the link)."""
    caplog.set_level(logging.INFO)
    async with _link(opcua_plc) as link:
        for cut in (1, 7, 1):
            await opcua_plc.inject("truncate", str(cut))
            await eventually(lambda: not link.is_up, timeout_s=3.0, what="link down")
            await asyncio.sleep(0.5)
            await opcua_plc.clear("truncate")
            await eventually(lambda: link.is_up, timeout_s=8.0, what="reconnect")
    with_traceback = [f"{r.name}: {r.getMessage()}" for r in caplog.records if r.exc_info]
    assert not with_traceback, with_traceback
