"""What the benchmarks share: free loopback ports, percentiles, the mock PLC's control socket,
and settings for a simulated cell in a fresh temporary state directory."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import tempfile
from pathlib import Path
from typing import Any

from cell import Settings


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on right now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    """The q-quantile by nearest rank (q=0.99 of 100 values is the largest)."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


async def control(path: str, message: dict[str, object]) -> dict[str, Any]:
    """One request to the mock PLC's control socket, and its answer."""
    reader, writer = await asyncio.open_unix_connection(path)
    writer.write(json.dumps(message).encode() + b"\n")
    await writer.drain()
    answer = json.loads(await reader.readline())
    writer.close()
    return dict(answer)


def sim_settings(prefix: str) -> Settings:
    """A simulated cell on free ports, its state in a new temporary directory."""
    work = Path(tempfile.mkdtemp(prefix=prefix))
    control_dir = Path(f"/tmp/{prefix}{os.getpid()}")
    control_dir.mkdir(mode=0o700, exist_ok=True)
    return Settings(
        sim=True,
        state_dir=str(work / "state"),
        web_port=free_port(),
        opcua_port=free_port(),
        plc_port=free_port(),
        mockplc_control=str(control_dir / "control.sock"),
    )
