"""The drive supervisor against the real mock's drives over socketcand: boot, heartbeat loss,
EMCY, a missing drive, malformed traffic, a bus that is not there or goes away."""

from __future__ import annotations

import asyncio
import logging
import time
from pathlib import Path

import pytest

from cell import Cia402State, CommandOutcome, DriveAction, NmtState
from gateways.canopen import Malformed
from tests.gateways.canopen.conftest import (
    HEARTBEAT_TIMEOUT_MS,
    CanMock,
    Gateway,
    RawCanClient,
    eventually,
    free_port,
    launch_can_mock,
    run_gateway,
)

pytestmark = [pytest.mark.timeout(90), pytest.mark.usefixtures("quiet_can_logs")]


async def test_drives_boot_to_operational_and_the_board_is_re_sent(
    can_mock: CanMock, gateway: Gateway
) -> None:
    board = gateway.supervisor.board  # as the first round left it, before anything else
    assert board.bus_up and board.revision > 0
    for name, node in (("conveyor", 2), ("gripper", 3)):
        drive = board.drive(name)
        assert drive is not None and drive.node_id == node
        assert drive.present and drive.heartbeat_fresh and drive.healthy, drive
        assert drive.nmt is NmtState.OPERATIONAL
        assert drive.state is Cia402State.SWITCH_ON_DISABLED
        assert drive.detail.startswith("SIM-")
    mock = await can_mock.drives()
    assert {d["nmt_state"] for d in mock.values()} == {"OPERATIONAL"}
    starts = [e for e in await can_mock.journal() if e["kind"] == "nmt"]
    assert {(e["node"], e["nmt_command"]) for e in starts} == {(2, 1), (3, 1)}
    # Re-sent every push period: same revision, the check time and heartbeat ages moved on.
    count = len(gateway.boards)
    await asyncio.sleep(0.55)
    later = gateway.boards[count:]
    assert len(later) >= 4, len(later)
    assert {b.revision for b in later} == {board.revision}
    checks = [b.checked_at_mono_ns for b in later]
    assert checks == sorted(checks) and len(set(checks)) == len(checks)


async def test_heartbeat_loss_latches_within_the_timeout_switches_off_and_needs_a_reset(
    can_mock: CanMock, gateway: Gateway
) -> None:
    assert (
        await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "conveyor")
    ).accepted
    mark = await can_mock.journal_next()
    injected = time.monotonic()
    await can_mock.inject("drive-heartbeat-loss", drive="conveyor")

    def lost() -> object:
        drive = gateway.drive("conveyor")
        return drive is not None and drive.heartbeat_lost

    await eventually(lost, timeout_s=2, what="heartbeat_lost", interval_s=0.001)
    latency_ms = (time.monotonic() - injected) * 1000
    assert latency_ms <= HEARTBEAT_TIMEOUT_MS + 100, latency_ms
    drive = gateway.drive("conveyor")
    assert not drive.healthy and "heartbeat lost" in drive.problem()
    gripper = gateway.drive("gripper")
    assert gripper.healthy  # the other drive goes on

    async def switched_off() -> object:
        entries = await can_mock.journal(mark)
        return [e for e in entries if e["kind"] == "sdo" and e.get("write") and e["node"] == 2]

    writes = await eventually(switched_off, timeout_s=2, what="the switch-off SDO write")
    assert writes[0]["od_index"] == 0x6040 and writes[0]["value"] == 0
    await eventually(
        lambda: gateway.drive("conveyor").state is Cia402State.SWITCH_ON_DISABLED,
        timeout_s=2,
        what="the drive switched off",
    )
    await can_mock.clear("drive-heartbeat-loss")
    await eventually(
        lambda: gateway.drive("conveyor").heartbeat_fresh, timeout_s=2, what="heartbeat back"
    )
    await asyncio.sleep(0.3)
    assert gateway.drive("conveyor").heartbeat_lost, "latched until a reset"
    refused = await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "conveyor")
    assert refused.outcome is CommandOutcome.REJECTED_NOT_READY
    reset = await gateway.executor.execute(DriveAction.FAULT_RESET, gateway.frame(), "conveyor")
    assert reset.accepted, reset.detail
    assert gateway.drive("conveyor").healthy
    back = await gateway.executor.execute(DriveAction.ENABLE, gateway.frame(), "conveyor")
    assert back.accepted, back.detail


async def test_emcy_reaches_the_board_in_words(can_mock: CanMock, gateway: Gateway) -> None:
    injected = time.monotonic()
    await can_mock.inject("drive-emcy", drive="gripper", code=0x2310)

    def emcy() -> object:
        drive = gateway.drive("gripper")
        return drive is not None and drive.last_emcy is not None and drive.faulted

    await eventually(emcy, timeout_s=2, what="the EMCY on the board", interval_s=0.001)
    latency_ms = (time.monotonic() - injected) * 1000
    drive = gateway.drive("gripper")
    assert drive.last_emcy.code == 0x2310
    assert drive.last_emcy.text == "Continuous over-current"
    assert drive.last_emcy.active and drive.last_emcy.error_register & 0x03 == 0x03
    assert "Continuous over-current" in drive.problem()
    assert latency_ms < 500, latency_ms
    assert gateway.drive("conveyor").healthy


async def test_a_missing_drive_at_start_is_logged_once_retried_and_comes_back(
    can_mock: CanMock, caplog: pytest.LogCaptureFixture
) -> None:
    await can_mock.inject("drive-missing", drive="gripper")
    await asyncio.sleep(0.4)  # its last heartbeat ages out
    mark = await can_mock.journal_next()
    started = time.monotonic()
    with caplog.at_level(logging.INFO, logger="gateways.canopen"):
        async with run_gateway(can_mock.config()) as gateway:
            start_s = time.monotonic() - started
            assert start_s < 2.5, start_s  # the first round is bounded
            gripper = gateway.drive("gripper")
            assert not gripper.present and "missing" in gripper.problem()
            assert gateway.drive("conveyor").healthy  # never blocked by the other
            await asyncio.sleep(3.5)  # retries after 1 s and 2 s more
            asked = [
                e
                for e in await can_mock.journal(mark)
                if e["kind"] == "sdo" and e["node"] == 3 and e["od_index"] == 0x1000
            ]
            assert len(asked) >= 3, asked  # the first round and two retries at least
            missing_lines = [r for r in caplog.records if "missing" in r.getMessage()]
            assert len(missing_lines) == 1, [r.getMessage() for r in missing_lines]
            await can_mock.clear("drive-missing")
            await eventually(
                lambda: gateway.drive("gripper").healthy, timeout_s=3, what="gripper back"
            )
            assert gateway.drive("gripper").nmt is NmtState.OPERATIONAL
    assert any("answers again" in r.getMessage() for r in caplog.records)


async def test_malformed_traffic_is_counted_logged_once_and_survived(
    can_mock: CanMock, gateway: Gateway, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="gateways.canopen"):
        async with RawCanClient(can_mock.host, can_mock.can_port, can_mock.bus) as raw:
            for _ in range(20):
                await raw.send(0x702, b"")  # heartbeat without its state byte
                await raw.send(0x083, b"\x10\x23\x03")  # EMCY of 3 bytes
                await raw.send(0x705, b"\x05")  # a node nobody configured
                await raw.send(0x182, b"\x37")  # a status PDO of one byte
                await raw.send(0x18FF0002, b"\x01", extended=True)

            def counted() -> object:
                stats = gateway.supervisor.statistics()
                counts = {c.kind: c.count for c in stats.malformed}
                return counts if len(counts) >= 5 and min(counts.values()) >= 20 else None

            counts = await eventually(counted, timeout_s=3, what="every malformed frame counted")
    assert counts[Malformed.HEARTBEAT_LENGTH] == 20
    assert counts[Malformed.EMCY_LENGTH] == 20
    assert counts[Malformed.UNKNOWN_NODE] >= 20
    assert counts[Malformed.TPDO_SHORT] == 20
    assert counts[Malformed.EXTENDED_ID] == 20
    lines = [r.getMessage() for r in caplog.records if "malformed" in r.getMessage()]
    assert len(lines) == 5, lines
    # And the gateway lives on: heartbeats still counted, both drives healthy, bus up.
    before = gateway.supervisor.statistics().heartbeats
    await asyncio.sleep(0.35)
    stats = gateway.supervisor.statistics()
    assert stats.heartbeats >= before + 4 and stats.tap_failures == 0 and stats.bus_up
    assert gateway.drive("conveyor").healthy and gateway.drive("gripper").healthy


async def test_a_bus_that_is_not_there_yet_is_waited_for_then_dropped_and_back(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from gateways.canopen import BusConfig

    port = free_port()
    config = BusConfig("socketcand", "can0", "127.0.0.1", port)
    with caplog.at_level(logging.INFO, logger="gateways.canopen"):
        async with run_gateway(config) as gateway:
            board = gateway.supervisor.board
            assert not board.bus_up and "CAN bus down" in board.detail
            assert all(not d.present for d in board.drives)
            await asyncio.sleep(1.0)  # a few reconnect attempts, silently
            down_lines = [r for r in caplog.records if "down" in r.getMessage()]
            assert len(down_lines) == 1, [r.getMessage() for r in down_lines]
            async with launch_can_mock(tmp_path / "mock.log", port):
                await eventually(
                    lambda: all(d.healthy for d in gateway.supervisor.board.drives),
                    timeout_s=8,
                    what="both drives healthy once the bus is there",
                )
            # The mock is gone: the bus is down and the heartbeats latch lost.
            await eventually(
                lambda: not gateway.supervisor.board.bus_up, timeout_s=2, what="bus down"
            )
            await eventually(
                lambda: all(d.heartbeat_lost for d in gateway.supervisor.board.drives),
                timeout_s=2,
                what="heartbeats lost",
            )
            async with launch_can_mock(tmp_path / "mock2.log", port):
                await eventually(
                    lambda: (
                        gateway.supervisor.board.bus_up
                        and all(
                            d.present and d.heartbeat_fresh for d in gateway.supervisor.board.drives
                        )
                    ),
                    timeout_s=8,
                    what="the bus and drives back",
                )
            assert gateway.supervisor.statistics().connects == 2
