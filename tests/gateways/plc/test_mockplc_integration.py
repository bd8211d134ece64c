"""The PLC gateway against the real mock PLC over Modbus TCP on 127.0.0.1.

Every wait is a poll for a condition with a bounded timeout; nothing sleeps a fixed time.
"""

from __future__ import annotations

import logging
import statistics
import time

import pytest

from cell import Actor, CommandKind, CommandOutcome, RobotMode, SafetyReason
from gateways.plc import SafetyLimits
from gateways.plc._registers import ACTIVE_PROGRAM, CMD_SEQ, ROBOT_MODE
from tests.gateways.plc.conftest import Gateway, MockPlcProcess, eventually

pytestmark = pytest.mark.timeout(60)
OPERATOR = Actor("web", "carol", "hmi-1")


async def test_poll_reaches_ok_within_one_second(gateway: Gateway) -> None:
    snapshot = await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok")
    took_ms = (time.monotonic_ns() - gateway.started_ns) / 1e6
    print(f"\nok after {took_ms:.0f} ms from gateway start")
    assert snapshot.link_up and snapshot.reasons == ()
    assert snapshot.source.startswith("modbus://127.0.0.1:")
    # Published on change only: a few snapshots on the way up, not one per poll.
    assert len(gateway.safety) <= 4
    assert gateway.poller.statistics().polls >= 1


async def test_select_and_start_over_the_real_handshake(
    gateway: Gateway, mock_plc: MockPlcProcess
) -> None:
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok")
    await eventually(lambda: gateway.poller.status.cmd_enabled, timeout_s=1.0, what="ready")
    started = time.perf_counter()
    selected = await gateway.executor.execute(
        CommandKind.SELECT_PROGRAM, gateway.frame(), program=2
    )
    select_ms = (time.perf_counter() - started) * 1000
    assert selected.outcome is CommandOutcome.ACCEPTED, selected.detail
    started = time.perf_counter()
    running = await gateway.executor.execute(CommandKind.START, gateway.frame())
    start_ms = (time.perf_counter() - started) * 1000
    assert running.outcome is CommandOutcome.ACCEPTED, running.detail
    print(f"\nselect {select_ms:.1f} ms, start {start_ms:.1f} ms")
    registers = await mock_plc.registers(0, 40)
    assert registers[ROBOT_MODE.address] == 3
    assert registers[ACTIVE_PROGRAM.address] == 2
    await eventually(
        lambda: gateway.poller.status.robot_mode is RobotMode.RUNNING,
        timeout_s=1.0,
        what="the poller sees running",
    )
    assert [entry.result for entry in gateway.ledger.entries] == [
        "dispatched",
        "accepted",
        "dispatched",
        "accepted",
    ]
    stopped = await gateway.executor.stop(OPERATOR, "end of test")
    assert stopped.accepted and stopped.detail == "The robot stopped."
    assert (await mock_plc.registers(ROBOT_MODE.address, 1)) == [2]


async def test_estop_is_seen_and_a_start_then_writes_nothing(
    gateway: Gateway, mock_plc: MockPlcProcess
) -> None:
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok")
    selected = await gateway.executor.execute(
        CommandKind.SELECT_PROGRAM, gateway.frame(), program=2
    )
    assert selected.accepted, selected.detail
    await mock_plc.inject("estop")
    snapshot = await gateway.until_safety(
        lambda s: SafetyReason.ESTOP in s.reasons, timeout_s=1.0, what="estop"
    )
    assert not snapshot.ok
    cmd_seq_before = await mock_plc.registers(CMD_SEQ.address, 1)
    result = await gateway.executor.execute(CommandKind.START, gateway.frame())
    assert result.outcome is CommandOutcome.REJECTED_UNSAFE
    assert "Emergency stop pressed" in result.detail
    assert await mock_plc.registers(CMD_SEQ.address, 1) == cmd_seq_before
    assert gateway.ledger.entries[-1].result == "rejected_unsafe"
    # Physical recovery: release, press reset; the robot is idle and needs a fresh selection.
    await mock_plc.clear("estop")
    await mock_plc.inject("safety-reset")
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok after reset")
    assert (await mock_plc.registers(ACTIVE_PROGRAM.address, 1)) == [0]


async def test_drop_link_is_link_down_logged_once_and_recovers(
    gateway: Gateway, mock_plc: MockPlcProcess, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="gateways.plc")
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok")
    await mock_plc.inject("drop-link")
    snapshot = await gateway.until_safety(lambda s: not s.link_up, timeout_s=1.0, what="link down")
    assert snapshot.reasons == (SafetyReason.LINK_DOWN,)
    # Ride out several failed reconnect attempts and polls before healing the link.
    failures = gateway.link.statistics().failures
    await eventually(
        lambda: gateway.link.statistics().failures >= failures + 3,
        timeout_s=3.0,
        what="reconnect attempts",
    )
    assert gateway.poller.statistics().failures >= 10
    await mock_plc.clear("drop-link")
    await gateway.until_safety(lambda s: s.ok, timeout_s=4.0, what="ok after recovery")
    link_records = [r for r in caplog.records if r.name == "gateways.plc._link"]
    down = [r for r in link_records if r.levelno == logging.WARNING]
    up = [r for r in link_records if "recovered" in r.getMessage()]
    assert len(down) == 1, [r.getMessage() for r in down]
    assert len(up) == 1 and up[0].levelno == logging.INFO
    print(f"\n{down[0].getMessage()}\n{up[0].getMessage()}")
    assert gateway.link.statistics().reconnects == 1
    # Down once and up once as the subscribers saw it, not once per failed poll.
    assert sum(not s.link_up for _, s in gateway.safety) == 1


async def test_modbus_exception_is_named_as_such_and_commands_carry_the_code(
    gateway: Gateway, mock_plc: MockPlcProcess
) -> None:
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok")
    await mock_plc.inject("modbus-exception", "4")
    snapshot = await gateway.until_safety(
        lambda s: not s.ok, timeout_s=1.0, what="not ok on exceptions"
    )
    # The PLC answers, refusing: not "no link", and the exception is named.
    assert snapshot.reasons == (SafetyReason.PLC_READ_REFUSED,)
    assert snapshot.link_up
    assert "Modbus exception 4 (server device failure)" in snapshot.detail
    assert gateway.poller.view().read_exception_code == 4
    start = await gateway.executor.execute(CommandKind.START, gateway.frame())
    assert start.outcome is CommandOutcome.REJECTED_UNSAFE
    assert "PLC refuses the status read" in start.detail
    assert start.modbus_exception_code == 4
    # A stop is still tried (withholding it is never safer) and the PLC's refusal is reported.
    stop = await gateway.executor.stop(OPERATOR, "operator")
    assert stop.outcome is CommandOutcome.REFUSED_BY_PLC
    assert stop.modbus_exception_code == 4
    assert gateway.link.is_up  # the TCP link itself never broke
    await mock_plc.clear("modbus-exception")
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok after clear")


@pytest.mark.parametrize(
    ("kind", "reason"),
    [
        ("freeze-heartbeat", SafetyReason.PLC_HEARTBEAT_STALE),
        ("freeze-safety-heartbeat", SafetyReason.SAFETY_PLC_HEARTBEAT_STALE),
    ],
)
async def test_frozen_heartbeat_is_detected(
    gateway: Gateway, mock_plc: MockPlcProcess, kind: str, reason: SafetyReason
) -> None:
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok")
    count = len(gateway.safety)
    injected_ns = time.monotonic_ns()
    await mock_plc.send({"op": "inject", "kind": kind, "args": {}})
    await gateway.until_safety(lambda s: reason in s.reasons, timeout_s=1.0, what=str(reason))
    seen_ns = next(t for t, s in gateway.safety[count:] if reason in s.reasons)
    took_ms = (seen_ns - injected_ns) / 1e6
    threshold_ms = SafetyLimits().heartbeat_stale_after_ns / 1e6
    print(f"\n{kind}: stale after {took_ms:.0f} ms (threshold {threshold_ms:.0f} ms)")
    # Never before the threshold (less one poll and one PLC scan of phase); how long after it
    # depends on the machine, which the 1 s wait above bounds.
    assert took_ms >= threshold_ms - 30


async def test_blackhole_is_link_down_via_timeouts(
    gateway: Gateway, mock_plc: MockPlcProcess, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="gateways.plc")
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok")
    injected = time.monotonic()
    await mock_plc.send({"op": "inject", "kind": "blackhole", "args": {}})
    stale = await gateway.until_safety(lambda s: not s.ok, timeout_s=1.0, what="not ok")
    stale_ms = (time.monotonic() - injected) * 1000
    # Not ok before the link's own timeout: a silent PLC cannot keep an old "ok" alive.
    assert stale.reasons == (SafetyReason.DATA_STALE,)
    await gateway.until_safety(lambda s: not s.link_up, timeout_s=1.0, what="link down")
    down_ms = (time.monotonic() - injected) * 1000
    print(f"\nblackhole: data stale after {stale_ms:.0f} ms, link down after {down_ms:.0f} ms")
    await eventually(lambda: gateway.link.statistics().failures >= 3, timeout_s=5.0, what="retries")
    await mock_plc.clear("blackhole")
    await gateway.until_safety(lambda s: s.ok, timeout_s=4.0, what="ok after blackhole")
    warnings = [
        r for r in caplog.records if r.name == "gateways.plc._link" and r.levelno >= logging.WARNING
    ]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]


async def test_every_estop_trips_safety_and_the_reset_clears_it(
    gateway: Gateway, mock_plc: MockPlcProcess
) -> None:
    """Seven e-stops in a row: each one seen as ESTOP, each reset seen as ok again.

    How fast is measured in `python -m bench` (e-stop to subscriber, against the poll period),
    not here: a test does not depend on how busy the machine is. This prints what it saw.
    """
    samples_ms = []
    for _ in range(7):
        await gateway.until_safety(lambda s: s.ok, timeout_s=2.0, what="ok")
        count = len(gateway.safety)
        sent_ns = time.monotonic_ns()
        await mock_plc.send({"op": "inject", "kind": "estop", "args": {"circuit": 0}})

        def tripped(since: int = count) -> bool:
            return any(SafetyReason.ESTOP in s.reasons for _, s in gateway.safety[since:])

        await eventually(tripped, timeout_s=2.0, what="estop")
        seen_ns = next(t for t, s in gateway.safety[count:] if SafetyReason.ESTOP in s.reasons)
        samples_ms.append((seen_ns - sent_ns) / 1e6)
        await mock_plc.send({"op": "clear", "kind": "estop"})
        await mock_plc.send({"op": "inject", "kind": "safety-reset", "args": {}})
    await gateway.until_safety(lambda s: s.ok, timeout_s=2.0, what="ok after the last reset")
    print(
        f"\nestop -> on_safety: median {statistics.median(samples_ms):.1f} ms, "
        f"max {max(samples_ms):.1f} (poll 20 ms, scan 10 ms, n={len(samples_ms)})"
    )


async def test_an_answer_that_does_not_decode_breaks_the_link_in_one_line_without_a_traceback(
    gateway: Gateway, mock_plc: MockPlcProcess, caplog: pytest.LogCaptureFixture
) -> None:
    """A read answered with a byte count that lies makes pymodbus raise inside asyncio's
    transport callback; that is the PLC's fault, told once as the link's break, not a traceback
    from asyncio for every reconnect."""
    caplog.set_level(logging.INFO)
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok")
    await mock_plc.inject("wrong-length", "lying")
    await gateway.until_safety(lambda s: not s.ok, timeout_s=2.0, what="not ok")
    failures = gateway.link.statistics().failures
    await eventually(
        lambda: gateway.link.statistics().failures >= failures + 3,
        timeout_s=5.0,
        what="several answers that do not decode",
    )
    assert not gateway.poller.safety.ok
    await mock_plc.clear("wrong-length")
    await gateway.until_safety(lambda s: s.ok, timeout_s=5.0, what="ok after the fault")
    with_traceback = [r for r in caplog.records if r.exc_info]
    assert not with_traceback, [f"{r.name}: {r.getMessage()}" for r in with_traceback]
    down = [
        r.getMessage()
        for r in caplog.records
        if r.name == "gateways.plc._link" and r.levelno == logging.WARNING
    ]
    assert len(down) == 1 and "does not decode" in down[0], down


@pytest.mark.parametrize("variant", ["short", "long", "odd", "empty"])
async def test_a_read_answered_with_the_wrong_length_is_a_corrupt_image(
    gateway: Gateway, mock_plc: MockPlcProcess, variant: str
) -> None:
    """One register short or long, none, or a byte count with half a register (which pymodbus
    reads as 40 registers, dropping the odd byte): never a trusted image."""
    await gateway.until_safety(lambda s: s.ok, timeout_s=1.0, what="ok")
    await mock_plc.inject("wrong-length", variant)
    snapshot = await gateway.until_safety(
        lambda s: SafetyReason.IMAGE_CORRUPT in s.reasons, timeout_s=2.0, what="image corrupt"
    )
    assert not snapshot.ok
    await mock_plc.clear("wrong-length")
    await gateway.until_safety(lambda s: s.ok, timeout_s=5.0, what="ok after the fault")
