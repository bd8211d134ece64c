"""The service runtime's side of start-up: a process spawned ahead of its turn waits for its
socket, and connects the moment the launcher opens it."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import capnp

from cell._runtime import _connect_to_launcher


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
