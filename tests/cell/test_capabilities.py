"""Capabilities across real processes: grants, revocation on a crash, fresh grants, refusals.

The test holds capabilities the way a service of the named row would: it asks the running
launcher for that row's wrapper. That is the test-only way to reach `CellCommand` until the
approval service can be driven end to end.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import os
import signal
import time
from typing import Any

import pytest

from cell import (
    Actor,
    CapabilityRevoked,
    CellCommandClient,
    CellMode,
    CommandFrame,
    CommandKind,
    CommandOutcome,
    RemoteFailure,
    SafetyReason,
    SafetyStateClient,
    ServiceUnavailable,
    schema,
)
from cell._launcher import Launcher
from cell._launcher_host import _Host
from cell.audit import ledger_paths, search, verify
from tests.mockplc_client import MockPlc

pytestmark = pytest.mark.timeout(120)


async def _holder_cap(launcher: Launcher, holder: str, capability: str) -> Any:
    wrapper = await launcher._wrap_grant(holder, capability)
    return schema.CAPABILITY_INTERFACES[capability]._new_client(wrapper)


async def _safety(launcher: Launcher, holder: str = "alarms") -> SafetyStateClient:
    return SafetyStateClient(await _holder_cap(launcher, holder, "safetyState"))


async def _wait_safety(client: SafetyStateClient, ok: bool, timeout_s: float = 5.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        snapshot = await client.current()
        if snapshot.ok is ok:
            return snapshot
        await asyncio.sleep(0.02)
    raise AssertionError(f"safety never became ok={ok}; last {snapshot}")


def _frame(
    seq: int, revision: int, *, deadline_s: float = 2.0, mode: CellMode = CellMode.AUTO
) -> CommandFrame:
    now = time.monotonic_ns()
    return CommandFrame(
        seq=seq,
        issued_ns=now,
        deadline_ns=now + int(deadline_s * 1e9),
        mode=mode,
        source=Actor(service="cell.approval", person="op1", terminal="test"),
        approval_id=f"test-{seq}",
        safety_revision=revision,
    )


async def test_a_killed_gateway_is_restarted_and_old_capabilities_are_revoked(
    launcher: Launcher,
) -> None:
    old = await _safety(launcher)
    await _wait_safety(old, ok=True)
    first_pid = launcher.statistics()["services"]["gateways.plc"]["pid"]  # type: ignore[index]
    os.kill(first_pid, signal.SIGKILL)

    with pytest.raises(
        CapabilityRevoked, match=r"capability revoked: safetyState from gateways\.plc"
    ):
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            # Until the launcher has noticed the death, a call may still meet the broken
            # connection; from then on every call through the old wrapper is refused as revoked.
            with contextlib.suppress(ServiceUnavailable):
                await old.current()
            await asyncio.sleep(0.01)

    await launcher.wait_up("gateways.plc", 20)
    fresh = await _safety(launcher)
    await _wait_safety(fresh, ok=True)
    services = launcher.statistics()["services"]
    assert services["gateways.plc"]["generation"] == 2  # type: ignore[index]
    assert services["gateways.plc"]["pid"] != first_pid  # type: ignore[index]
    with pytest.raises(CapabilityRevoked):
        await old.current()  # a stale handle stays dead; it never reaches the new instance

    paths = ledger_paths(launcher._settings.state_dir)
    crashes = search(paths.db, action_prefix="service.crash")
    restarts = search(paths.db, action_prefix="service.restart")
    assert [r.parameters["service"] for r in crashes] == ["gateways.plc"]
    assert crashes[0].parameters["exit_code"] == -signal.SIGKILL
    assert [r.parameters["service"] for r in restarts] == ["gateways.plc"]
    assert verify(paths.db, paths.key).ok


async def test_no_command_reaches_the_plc_while_safety_is_not_ok(
    launcher: Launcher, mock_plc: MockPlc
) -> None:
    safety = await _safety(launcher, holder="cell.approval")
    command = CellCommandClient(await _holder_cap(launcher, "cell.approval", "cellCommand"))
    snapshot = await _wait_safety(safety, ok=True)
    seq_before = mock_plc.registers(103, 1)[0]

    mock_plc.inject("estop")
    unsafe = await _wait_safety(safety, ok=False)
    assert SafetyReason.ESTOP in unsafe.reasons
    results = [
        await command.execute(CommandKind.SELECT_PROGRAM, _frame(10, unsafe.revision), program=2),
        await command.execute(CommandKind.START, _frame(11, unsafe.revision)),
        # A frame made while it was still safe is stale now that safety has degraded.
        await command.execute(CommandKind.START, _frame(12, snapshot.revision)),
    ]
    assert [r.outcome for r in results] == [
        CommandOutcome.REJECTED_UNSAFE,
        CommandOutcome.REJECTED_UNSAFE,
        CommandOutcome.REJECTED_STALE_SAFETY,
    ]
    assert mock_plc.registers(103, 1)[0] == seq_before, "a command was written to the PLC"

    paths = ledger_paths(launcher._settings.state_dir)
    rejected = [
        r for r in search(paths.db, source="gateways.plc", limit=100) if "rejected" in r.result
    ]
    assert len(rejected) == 3
    assert {r.result for r in rejected} == {"rejected_unsafe", "rejected_stale_safety"}
    assert all(r.person == "op1" for r in rejected)
    assert [r.seq for r in rejected] == sorted(r.ledger_seq for r in results)  # type: ignore[attr-defined]


async def test_late_and_replayed_frames_are_rejected_and_recorded(
    launcher: Launcher, mock_plc: MockPlc
) -> None:
    safety = await _safety(launcher, holder="cell.approval")
    command = CellCommandClient(await _holder_cap(launcher, "cell.approval", "cellCommand"))
    snapshot = await _wait_safety(safety, ok=True)
    late = _frame(20, snapshot.revision, deadline_s=-0.001)
    accepted = await command.execute(
        CommandKind.SELECT_PROGRAM, _frame(21, snapshot.revision), program=2
    )
    replayed = await command.execute(
        CommandKind.SELECT_PROGRAM, _frame(21, snapshot.revision), program=2
    )
    wrong_mode = _frame(22, snapshot.revision, mode=CellMode.T1)
    results = [
        await command.execute(CommandKind.SELECT_PROGRAM, late, program=2),
        accepted,
        replayed,
        await command.execute(CommandKind.SELECT_PROGRAM, wrong_mode, program=2),
    ]
    assert [r.outcome for r in results] == [
        CommandOutcome.REJECTED_LATE,
        CommandOutcome.ACCEPTED,
        CommandOutcome.REJECTED_REPLAYED,
        CommandOutcome.REJECTED_WRONG_MODE,
    ]
    assert mock_plc.registers(23, 1)[0] == 2  # PROG_SEL_ACK: the accepted one arrived, once
    paths = ledger_paths(launcher._settings.state_dir)
    for result in results:
        record = search(paths.db, source="gateways.plc", limit=1000)
        assert any(r.seq == result.ledger_seq and r.result == result.outcome.value for r in record)


async def test_a_service_cannot_get_or_serve_what_its_row_does_not_say(launcher: Launcher) -> None:
    web = launcher._instances["web"]
    host = schema.host.ServiceHost._new_client(_Host(launcher, web))
    for capability in ("cellCommand", "driveCommand", "approvalRequests", "auditMinter"):
        with pytest.raises(Exception, match="holds no"):
            await host.regrant(capability)
    bundle = schema.host.Capabilities.new_message()
    bundle.cellCommand = await _holder_cap(launcher, "cell.approval", "cellCommand")
    with pytest.raises(Exception, match="may not serve"):
        await host.export(bundle)
    assert "cellCommand" not in web.exports


async def test_revoked_error_is_clear_and_typed(launcher: Launcher) -> None:
    wrapper, revoker = await _revocable_safety(launcher)
    client = SafetyStateClient(schema.safety.SafetyState._new_client(wrapper))
    assert (await client.current()).source
    revoker.revoke("test cut")
    with pytest.raises(CapabilityRevoked) as caught:
        await client.current()
    assert "Traceback" not in str(caught.value)
    assert str(caught.value).startswith("capability revoked: ")
    assert "test cut" in str(caught.value)
    assert not isinstance(caught.value, RemoteFailure)


async def _revocable_safety(launcher: Launcher) -> Any:
    from cell._membrane import revocable

    target = launcher._instances["gateways.plc"].exports["safetyState"]
    return revocable(schema.safety.SafetyState, target, "safetyState for a test")


async def test_a_late_stop_frame_with_a_reused_seq_is_executed_by_the_plc(
    launcher: Launcher, mock_plc: MockPlc
) -> None:
    """A stop is never refused for its frame: past its deadline, its seq already used, the
    PLC still executes it (checked on the mock's own journal), and the ledger says what the
    frame checks would have said."""
    safety = await _safety(launcher, holder="cell.approval")
    command = CellCommandClient(await _holder_cap(launcher, "cell.approval", "cellCommand"))
    snapshot = await _wait_safety(safety, ok=True)
    home = await command.execute(CommandKind.HOME, _frame(50, snapshot.revision))
    assert home.accepted, home.detail
    mock_plc.request({"op": "inject", "kind": "local-start", "args": {"program": 5}})
    # The approval service's guard would stop this hand start too; the frame goes first.
    issued = time.monotonic_ns() - 5_000_000_000
    stale = dataclasses.replace(
        _frame(50, snapshot.revision), issued_ns=issued, deadline_ns=issued + 1_000_000_000
    )
    before = max((e["index"] for e in mock_plc.journal()), default=0)
    result = await command.execute(CommandKind.STOP, stale)
    assert result.accepted, result.detail
    stops = [e for e in mock_plc.journal(since=before) if e["command_name"] == "STOP"]
    assert stops and stops[0]["result"] == "OK" and stops[0]["source"] == "supervisor"
    paths = ledger_paths(launcher._settings.state_dir)
    entry = next(
        r
        for r in reversed(search(paths.db, action_prefix="cell.command.stop"))
        if r.result == "accepted" and r.parameters.get("frame_seq") == 50
    )
    assert entry.parameters["frame_seq_reused"] is True
    assert entry.parameters["frame_late_ms"] >= 3900
