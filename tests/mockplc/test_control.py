"""The local control socket: newline-delimited JSON, mode 0600, one mock per path."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import stat
import time
from collections.abc import Mapping
from pathlib import Path

import pytest
from pymodbus.client import AsyncModbusTcpClient

from mockplc import (
    JOURNAL_CAPACITY,
    Command,
    CommandJournal,
    CommandRecord,
    CommandResult,
    CommandSource,
    ControlPathError,
    ControlUnavailableError,
    MockPlc,
    MockPlcConfig,
    Reg,
    RobotMode,
    RunCounters,
    SafetyBit,
    default_control_path,
    request_control,
)
from mockplc._control import ControlServer
from tests.mockplc_client import MockPlc as MockPlcClient

from .conftest import UNIT, wait_until


async def ask(path: Path, request: dict[str, object]) -> dict[str, object]:
    # The blocking client (the CLI's) in a thread, so the mock keeps serving on this loop.
    return await asyncio.to_thread(request_control, path, request)


async def test_socket_is_private(mock_plc: MockPlc, control_path: Path) -> None:
    assert mock_plc.control_path == control_path
    socket_mode = (await asyncio.to_thread(control_path.lstat)).st_mode
    assert stat.S_ISSOCK(socket_mode) and stat.S_IMODE(socket_mode) == 0o600
    directory_mode = (await asyncio.to_thread(control_path.parent.lstat)).st_mode
    assert stat.S_IMODE(directory_mode) & 0o077 == 0


async def test_inject_status_clear(
    mock_plc: MockPlc, client: AsyncModbusTcpClient, control_path: Path
) -> None:
    reply = await ask(control_path, {"op": "inject", "kind": "estop", "args": {"circuit": 1}})
    assert reply == {"ok": True}
    status = await ask(control_path, {"op": "status"})
    assert status["ok"] is True
    assert status["faults"] == [
        {"kind": "estop", "args": {"circuit": 1}, "active_for_s": pytest.approx(0, abs=1)}
    ]
    registers = status["registers"]
    assert isinstance(registers, dict)
    assert not registers["SAFETY_STATUS"] & SafetyBit.ESTOP_OK
    assert registers["ESTOP_CIRCUITS"] == 0b101
    assert status["modbus"] == {
        "address": "127.0.0.1",
        "port": mock_plc.modbus_address[1],
        "unit": 1,
    }

    read = await client.read_holding_registers(Reg.SAFETY_STATUS, count=1, device_id=UNIT)
    assert not read.registers[0] & SafetyBit.ESTOP_OK

    assert await ask(control_path, {"op": "clear", "kind": "estop"}) == {
        "ok": True,
        "was_active": True,
    }
    opened = await ask(control_path, {"op": "inject", "kind": "guard-open", "args": {}})
    assert opened == {"ok": True}
    reset = await ask(control_path, {"op": "inject", "kind": "safety-reset"})
    assert reset["ok"] is False and reset["refused"] is True
    assert reset["remaining_causes"] == ["guard door 0 open"]
    assert await ask(control_path, {"op": "clear", "all": True}) == {
        "ok": True,
        "cleared": ["guard-open"],
    }
    assert (await ask(control_path, {"op": "inject", "kind": "safety-reset"}))["ok"] is True

    async def reset_done() -> bool:
        read = await client.read_holding_registers(Reg.SAFETY_STATUS, count=1, device_id=UNIT)
        return not read.registers[0] & SafetyBit.SAFETY_RESET_REQUIRED

    await wait_until(reset_done, what="SAFETY_RESET_REQUIRED cleared")


async def test_journal_and_status_show_the_commands_executed(
    mock_plc: MockPlc, control_path: Path
) -> None:
    assert await ask(control_path, {"op": "journal"}) == {"ok": True, "entries": [], "next": 0}
    started = await ask(control_path, {"op": "inject", "kind": "local-start", "args": {}})
    assert started == {"ok": True, "program": 1, "index": 1}
    again = await ask(control_path, {"op": "inject", "kind": "local-start", "args": {}})
    assert again["ok"] is False and again["refused"] is True
    assert again["error"] == "local start refused: program 1 is already running"

    journal = await ask(control_path, {"op": "journal", "since": 0})
    assert journal["next"] == 2
    entries = journal["entries"]
    assert isinstance(entries, list)
    assert [(e["index"], e["source"], e["command_name"], e["result"]) for e in entries] == [
        (1, "local", "START", "OK"),
        (2, "local", "START", "NOT_ALLOWED"),
    ]
    assert entries[0]["mode_before"] == "IDLE" and entries[0]["mode_after"] == "RUNNING"
    assert entries[1]["counters_before"] == {"cycle_count": 0, "parts_good": 0, "parts_bad": 0}
    assert await ask(control_path, {"op": "journal", "since": 1}) == {
        "ok": True,
        "entries": entries[1:],
        "next": 2,
    }
    assert (await ask(control_path, {"op": "journal", "since": 2}))["entries"] == []
    status = await ask(control_path, {"op": "status"})
    assert status["journal"] == {"total": 2, "newest": entries}


async def test_the_tests_client_reads_the_journal(mock_plc: MockPlc, control_path: Path) -> None:
    cell_plc = MockPlcClient(str(control_path), *mock_plc.modbus_address)
    await asyncio.to_thread(cell_plc.inject, "local-start", program=4)
    (entry,) = await asyncio.to_thread(cell_plc.journal)
    assert (entry["index"], entry["source"], entry["program"]) == (1, "local", 4)
    assert await asyncio.to_thread(cell_plc.journal, 1) == []


async def test_a_full_journal_fits_in_one_reply_to_the_command_line_client(
    control_path: Path,
) -> None:
    journal = CommandJournal()
    stop = CommandRecord(
        CommandSource.SUPERVISOR,
        Command.STOP,
        CommandResult.NOT_ALLOWED,
        RobotMode.SAFETY_STOP,
        RobotMode.SAFETY_STOP,
        seq=65535,
        counters_before=RunCounters(65535, 65535, 65535),
    )
    for _ in range(JOURNAL_CAPACITY):
        journal.record(stop, wall_time_ns=time.time_ns(), monotonic_ns=time.monotonic_ns())
    entries = [entry.to_json() for entry in journal.since(0)]

    async def answer(request: Mapping[str, object]) -> dict[str, object]:
        return {"ok": True, "entries": entries, "next": journal.total}

    server = ControlServer(control_path, answer)
    await server.start()
    try:
        reply = await ask(control_path, {"op": "journal"})  # several MiB on one line
    finally:
        await server.aclose()
    assert reply["entries"] == entries and reply["next"] == JOURNAL_CAPACITY


@pytest.mark.parametrize(
    ("request_line", "error"),
    [
        (b"not json\n", "request is not JSON"),
        (b"[1, 2]\n", "request must be a JSON object"),
        (b'{"op": "reboot"}\n', "unknown op 'reboot'"),
        (b'{"op": "inject", "kind": "meteor"}\n', "unknown fault kind 'meteor'"),
        (b'{"op": "inject", "kind": "latency", "args": {"latency_ms": "x"}}\n', "integer"),
        (b'{"op": "inject", "kind": "estop", "args": [1]}\n', "'args' must be a JSON object"),
        (b'{"op": "clear"}\n', "clear needs a string 'kind' or all=true"),
        (b'{"op": "clear", "kind": "safety-reset"}\n', "nothing to clear"),
        (b'{"op": "journal", "since": -1}\n', "'since' must be a non-negative integer"),
        (b'{"op": "journal", "since": "3"}\n', "'since' must be a non-negative integer"),
        (b'{"op": "journal", "since": true}\n', "'since' must be a non-negative integer"),
    ],
)
async def test_bad_requests_get_an_error_and_the_mock_lives_on(
    mock_plc: MockPlc, control_path: Path, request_line: bytes, error: str
) -> None:
    reader, writer = await asyncio.open_unix_connection(str(control_path))
    try:
        writer.write(request_line)
        reply = json.loads(await reader.readline())
        assert reply["ok"] is False and error in reply["error"]
        writer.write(b'{"op": "status"}\n')  # the same connection still answers
        assert json.loads(await reader.readline())["ok"] is True
    finally:
        writer.close()


async def test_no_mock_at_the_path(control_path: Path) -> None:
    with pytest.raises(ControlUnavailableError, match="no mock PLC is running"):
        await ask(control_path, {"op": "status"})


async def test_a_second_mock_on_the_same_path_is_refused(
    mock_plc: MockPlc, control_path: Path
) -> None:
    with pytest.raises(ControlPathError, match="already running"):
        async with MockPlc(MockPlcConfig(port=0, control_path=control_path)):
            pass
    assert (await ask(control_path, {"op": "status"}))["ok"] is True


async def test_stale_socket_is_replaced_and_removed_on_close(control_path: Path) -> None:
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(control_path))
    stale.close()  # a socket file nobody listens on, as a killed mock leaves behind
    async with MockPlc(MockPlcConfig(port=0, control_path=control_path)):
        assert (await ask(control_path, {"op": "status"}))["ok"] is True
    assert not await asyncio.to_thread(control_path.exists)


async def test_unsafe_directories_are_refused(tmp_path: Path) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    with pytest.raises(ControlPathError, match="writable by others"):
        async with MockPlc(MockPlcConfig(port=0, control_path=shared / "control.sock")):
            pass
    regular = tmp_path / "control.sock"
    regular.write_text("not a socket")
    with pytest.raises(ControlPathError, match="not a socket"):
        async with MockPlc(MockPlcConfig(port=0, control_path=regular)):
            pass


def test_default_control_path(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_RUNTIME_DIR", "/run/user/1000")
    assert default_control_path() == Path("/run/user/1000/cell-mockplc.sock")
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert default_control_path() == Path(f"/tmp/cell-mockplc-{os.getuid()}/control.sock")
