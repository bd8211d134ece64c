"""The service runtime's side of start-up: a process spawned ahead of its turn waits for its
socket, and connects the moment the launcher opens it."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import capnp
import pytest

from cell import Settings
from cell._runtime import _connect_to_launcher
from tests.conftest import ROOT


async def test_a_process_spawned_early_connects_once_its_socket_exists(tmp_path: Path) -> None:
    path = tmp_path / "service.sock"
    accepted = asyncio.Event()

    async def on_connect(_stream: Any) -> None:
        accepted.set()

    async with capnp.kj_loop():
        connecting = asyncio.ensure_future(_connect_to_launcher(path))
        await asyncio.sleep(0.1)
        assert not connecting.done(), "connected to a socket that does not exist"
        server = await capnp.AsyncIoStream.create_unix_server(on_connect, str(path))
        try:
            await asyncio.wait_for(connecting, 5)
            await asyncio.wait_for(accepted.wait(), 5)
        finally:
            server.close()


def test_a_process_waiting_for_its_turn_ends_at_once_on_sigterm(tmp_path: Path) -> None:
    # The launcher gives up on a start (the mock PLC's port is taken, say) and stops the
    # processes it spawned ahead: they must end, not sit out its grace period and be killed.
    settings = tmp_path / "settings.json"
    settings.write_text(Settings(sim=True, state_dir=str(tmp_path / "state")).to_json())
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gateways.mes",
            "--host-socket",
            str(tmp_path / "never.sock"),
            "--settings",
            str(settings),
        ],
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            process.wait(timeout=4)  # it loads its model, then waits for a socket never made
        process.send_signal(signal.SIGTERM)
        # Ended by its own handler (0), not by the signal (-15); still waiting would time out.
        assert process.wait(timeout=10) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.stderr is not None
    assert "Traceback" not in process.stderr.read()
