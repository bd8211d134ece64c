"""`python -m mockplc`: serve in a subprocess, then inject, clear and read status from another."""

from __future__ import annotations

import json
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from pymodbus.client import ModbusTcpClient

from mockplc import Reg, RobotMode, SafetyBit, render_reference
from mockplc._cli import main

ROOT = Path(__file__).resolve().parents[2]


def mockplc(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mockplc", *args],
        capture_output=True,
        text=True,
        timeout=20,
        cwd=ROOT,
        check=False,
    )


@dataclass
class ServedMock:
    process: subprocess.Popen[str]
    ready: dict[str, object]
    control: Path

    def client(self) -> ModbusTcpClient:
        client = ModbusTcpClient("127.0.0.1", port=int(str(self.ready["modbus_port"])), timeout=0.3)
        assert client.connect()  # type: ignore[no-untyped-call]
        return client


def read_line(process: subprocess.Popen[str], timeout_s: float) -> str:
    assert process.stdout is not None
    with selectors.DefaultSelector() as selector:
        selector.register(process.stdout, selectors.EVENT_READ)
        if not selector.select(timeout_s):
            raise AssertionError(f"no ready line within {timeout_s} s")
    return process.stdout.readline()


@pytest.fixture
def served(control_path: Path) -> Iterator[ServedMock]:
    """`python -m mockplc serve` on a free port, as the launcher starts it."""
    process = subprocess.Popen(
        [
            *(sys.executable, "-m", "mockplc", "serve", "--address", "127.0.0.1", "--port", "0"),
            *("--control", str(control_path), "--seed", "1", "--can-port", "0"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        ready = json.loads(read_line(process, timeout_s=10))
        yield ServedMock(process, ready, control_path)
    finally:
        if process.poll() is None:
            process.kill()
        process.communicate(timeout=5)


def test_serve_inject_status_clear_and_stop(served: ServedMock) -> None:
    assert served.ready["msg"] == "ready" and served.ready["service"] == "mockplc"
    assert served.ready["modbus_address"] == "127.0.0.1"
    assert served.ready["can_address"] == "127.0.0.1" and served.ready["can_bus"] == "can0"
    assert isinstance(served.ready["can_port"], int) and served.ready["can_port"] > 0
    control = str(served.control)

    injected = mockplc("inject", "estop", "--control", control)
    assert injected.returncode == 0, injected.stderr
    assert injected.stdout.strip() == "ok: estop circuit=0"
    with served.client() as client:
        safety = client.read_holding_registers(Reg.SAFETY_STATUS, count=1, device_id=1)
        assert not safety.registers[0] & SafetyBit.ESTOP_OK
        assert safety.registers[0] & SafetyBit.SAFETY_RESET_REQUIRED

    status = mockplc("status", "--control", control)
    assert status.returncode == 0
    reply = json.loads(status.stdout)
    assert [fault["kind"] for fault in reply["faults"]] == ["estop"]
    assert reply["registers"]["ROBOT_MODE"] == RobotMode.SAFETY_STOP

    refused = mockplc("inject", "safety-reset", "--control", control)
    assert refused.returncode == 1
    assert refused.stderr.strip() == (
        "mockplc: error: safety reset refused, cause still present: e-stop circuit 0 pressed"
    )
    assert mockplc("clear", "estop", "--control", control).stdout.strip() == "ok: estop cleared"
    assert mockplc("inject", "safety-reset", "--control", control).returncode == 0
    assert mockplc("inject", "latency", "200", "--control", control).returncode == 0
    cleared = mockplc("clear", "--all", "--control", control)
    assert cleared.stdout.strip() == "ok: cleared latency"

    started_s = time.monotonic()
    served.process.send_signal(signal.SIGTERM)
    _, stderr = served.process.communicate(timeout=5)
    # Ended by its own handler, inside the 3 s the launcher grants before it kills.
    assert time.monotonic() - started_s < 3.0
    assert served.process.returncode == 0
    logs = [json.loads(line) for line in stderr.splitlines()]
    assert {entry["service"] for entry in logs} == {"mockplc"}
    assert [entry["msg"] for entry in logs if entry["msg"] in ("ready", "stopped")] == [
        "ready",
        "stopped",
    ]
    assert any(entry["msg"] == "safety_trip" and entry["stop_cause"] == "ESTOP" for entry in logs)
    assert not served.control.exists()


def test_local_start_and_the_journal(served: ServedMock) -> None:
    control = str(served.control)
    started = mockplc("inject", "local-start", "--control", control)
    assert started.returncode == 0, started.stderr
    assert started.stdout.strip() == "ok: local-start program=1"  # nothing selected: 1
    with served.client() as client:
        mode = client.read_holding_registers(Reg.ROBOT_MODE, count=1, device_id=1)
        assert mode.registers == [RobotMode.RUNNING]
    refused = mockplc("inject", "local-start", "4", "--control", control)
    assert refused.returncode == 1
    assert refused.stderr == "mockplc: error: local start refused: program 1 is already running\n"

    journal = mockplc("journal", "--control", control)
    assert journal.returncode == 0, journal.stderr
    entries = [json.loads(line) for line in journal.stdout.splitlines()]
    assert [(e["index"], e["source"], e["program"], e["result"]) for e in entries] == [
        (1, "local", 1, "OK"),
        (2, "local", 4, "NOT_ALLOWED"),
    ]
    since = mockplc("journal", "--since", "1", "--control", control)
    assert [json.loads(line) for line in since.stdout.splitlines()] == entries[1:]
    assert mockplc("journal", "--since", "2", "--control", control).stdout == ""

    status = json.loads(mockplc("status", "--control", control).stdout)
    assert status["journal"] == {"total": 2, "newest": entries}


def test_no_mock_running_is_one_clear_line(control_path: Path) -> None:
    result = mockplc("inject", "estop", "--control", str(control_path))
    assert result.returncode == 2
    assert result.stderr == f"mockplc: error: no mock PLC is running at {control_path}\n"
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["inject", "meteor"], "unknown fault kind 'meteor'"),
        (["inject", "latency"], "latency: missing argument latency_ms"),
        (["inject", "latency", "soon"], "latency_ms must be an integer"),
        (["inject", "chatter", "window", "20"], "signal must be one of"),
        (["inject", "modbus-exception", "99"], "code must be one of"),
        (["clear"], "clear takes one fault kind or --all"),
        (["clear", "meteor"], "unknown fault kind 'meteor'"),
        (["clear", "local-start"], "local-start is a momentary button press"),
        (["inject", "local-start", "7"], "program must be in 1..6"),
        (["journal", "--since", "-1"], "must be 0 or more"),
        (["journal", "--since", "latest"], "must be a journal index"),
        (["serve", "--port", "70000"], "port must be 0..65535"),
        (["launch"], "invalid choice: 'launch'"),
    ],
)
def test_usage_errors_exit_2_with_one_line(
    argv: list[str], message: str, control_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exited:
        raise SystemExit(main([*argv, "--control", str(control_path)]))
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("mockplc: error: ") and message in err


def test_kinds_and_docs(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["kinds"]) == 0
    kinds = capsys.readouterr().out
    assert "chatter door|part-sensor|light-curtain [FREQUENCY_HZ]" in kinds
    assert "local-start [PROGRAM]" in kinds
    assert main(["docs"]) == 0
    assert capsys.readouterr().out == render_reference()
