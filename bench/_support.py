"""What the benchmarks share: free loopback ports, percentiles, the mock PLC's control socket,
settings for a simulated cell in a fresh temporary state directory, the e-stop-to-subscriber
measurement and the printed table."""

from __future__ import annotations

import asyncio
import json
import os
import random
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

from cell import Actor, CellCommandClient, CellMode, CommandFrame, CommandKind, Settings, schema
from cell._caps import SafetyStateClient
from cell._feed import Feed
from cell._launcher import Launcher
from cell._mirror import unknown_safety


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on right now."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    """The q-quantile by nearest rank (q=0.99 of 100 values is the largest)."""
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def print_table(rows: list[tuple[str, str, str]]) -> None:
    """Print (measurement, value, ratio) rows as one aligned table."""
    width = max(len(r[0]) for r in rows)
    print(f"{'measurement':<{width}}  {'value':>12}  ratio")
    for name, value, ratio in rows:
        print(f"{name:<{width}}  {value:>12}  {ratio}")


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
        mockplc_can_port=free_port(),
        mockplc_control=str(control_dir / "control.sock"),
    )


async def safety_state(launcher: Launcher) -> SafetyStateClient:
    """The safetyState capability as the alarm service holds it, through the launcher."""
    wrapper = await launcher._wrap_grant("alarms", "safetyState")
    return SafetyStateClient(schema.safety.SafetyState._new_client(wrapper))


async def estop_latencies(
    safety: SafetyStateClient, control_path: str, poll_s: float, rounds: int, ready_timeout_s: float
) -> list[float]:
    """Seconds from each injected e-stop to its snapshot reaching a subscriber of `safety`.

    The first wait for a safe cell is bounded by `ready_timeout_s`; every later wait by 5 s.
    """
    feed = Feed(unknown_safety())
    subscription = await safety.mirror_into(feed)

    async def wait_feed(ok: bool, timeout_s: float = 5.0) -> float:
        deadline = time.perf_counter() + timeout_s
        async for snapshot in feed.follow():
            if snapshot.ok is ok:
                return time.perf_counter()
            if time.perf_counter() > deadline:
                raise TimeoutError(f"safety never became ok={ok}")
        raise AssertionError("feed ended")

    await asyncio.wait_for(wait_feed(True), ready_timeout_s)
    latencies: list[float] = []
    phase = random.Random(7)
    for _ in range(rounds):
        # Inject at a random point of the poll cycle, not right after a poll.
        await asyncio.sleep(phase.uniform(0, poll_s))
        waiter = asyncio.ensure_future(wait_feed(False))
        t0 = time.perf_counter()
        await control(control_path, {"op": "inject", "kind": "estop", "args": {}})
        latencies.append(await asyncio.wait_for(waiter, 5) - t0)
        await control(control_path, {"op": "clear", "kind": "estop"})
        await control(control_path, {"op": "inject", "kind": "safety-reset", "args": {}})
        await asyncio.wait_for(wait_feed(True), 5)
    await subscription.cancel()
    return latencies


async def select_durations(
    launcher: Launcher, safety: SafetyStateClient, rounds: int, first_seq: int = 1
) -> list[float]:
    """Seconds of each program selection through CellCommand, as cell.approval holds it: the
    launcher hop, the gateway's frame checks, its ledger append, the FC16 write, the read-back
    and the PLC's acknowledgement."""
    wrapper = await launcher._wrap_grant("cell.approval", "cellCommand")
    command = CellCommandClient(schema.cell.CellCommand._new_client(wrapper))
    durations: list[float] = []
    current = await safety.current()
    for seq in range(first_seq, first_seq + rounds):
        now = time.monotonic_ns()
        frame = CommandFrame(
            seq=seq,
            issued_ns=now,
            deadline_ns=now + 2_000_000_000,
            mode=CellMode.AUTO,
            source=Actor("bench", "bench"),
            approval_id=f"bench-{seq}",
            safety_revision=current.revision,
        )
        t0 = time.perf_counter()
        result = await command.execute(CommandKind.SELECT_PROGRAM, frame, program=1 + seq % 5)
        durations.append(time.perf_counter() - t0)
        if not result.accepted:
            raise RuntimeError(f"select refused in the bench: {result}")
    return durations


async def reset_latched_alarms(console_url: str) -> None:
    """Reset every latched alarm as the sim's supervisor at the console (seat, then reset)."""
    from drills._actions import seat
    from drills._observe_console import Sessions

    sessions = Sessions(console_url)
    try:
        for alarm in await sessions.get_json("/api/alarms"):
            if alarm.get("latched"):
                async with seat(sessions, "sup1"):
                    path = f"/api/alarms/{alarm['key']}/reset"
                    await sessions.call("sup1", "POST", path, {"comment": "bench"})
    finally:
        await sessions.aclose()
