"""`make bench`: the CANopen gateway's reaction times, as ratios against the heartbeat period.

The real mock (`python -m mockplc serve --can-port 0`) serves its simulated drives over
socketcand; the gateway's bus side (`DriveSupervisor` and its command executor) runs in this
process. Measured: a heartbeat loss (the mock's producer stopped) to the board's
`heartbeat_lost`, an EMCY (injected) to the board's last EMCY, and the gateway's SDO round trip
(to_thread, bounded, per-node lock) against a bare canopen SDO upload in the same process.
Times start when the mock's control socket confirms the injection. Every loop is bounded.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import statistics
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import canopen
from canopen.objectdictionary import ObjectDictionary

from bench._support import control, pct, print_table
from cell import (
    Actor,
    CellMode,
    CellStatus,
    CommandFrame,
    DriveAction,
    DriveBoard,
    RobotMode,
    SafetySnapshot,
    StopCause,
    SystemClock,
)
from gateways.canopen import BusConfig, CellView, DriveCommandExecutor, DriveSupervisor

HEARTBEAT_TIMEOUT_MS = 300
NODES = (("conveyor", 2), ("gripper", 3))
WAIT_S = 3.0


@contextlib.asynccontextmanager
async def _mock(control_path: Path) -> AsyncIterator[tuple[str, int, str]]:
    process = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "mockplc",
        "serve",
        "--port",
        "0",
        "--can-port",
        "0",
        "--control",
        str(control_path),
        "--log-level",
        "warning",
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.DEVNULL,
    )
    try:
        assert process.stdout is not None
        ready = json.loads(await asyncio.wait_for(process.stdout.readline(), 20))
        yield ready["can_address"], int(ready["can_port"]), ready.get("can_bus", "can0")
    finally:
        process.terminate()
        await process.wait()


def _cell(clock: SystemClock) -> CellView:
    safety = SafetySnapshot(
        revision=1,
        ok=True,
        reasons=(),
        stop_cause=StopCause.NONE,
        mode=CellMode.AUTO,
        age_ms=0,
        source="bench",
        taken_at_ns=clock.wall_ns(),
        event_counter=0,
        link_up=True,
        checked_at_mono_ns=clock.monotonic_ns(),
    )
    status = dataclasses.replace(
        CellStatus.unknown(), revision=1, link_up=True, robot_mode=RobotMode.IDLE
    )
    return CellView(safety, 0, status)


class _Frames:
    def __init__(self, clock: SystemClock) -> None:
        self._clock = clock
        self._seq = 0

    def next(self) -> CommandFrame:
        self._seq += 1
        now = self._clock.monotonic_ns()
        return CommandFrame(
            self._seq, now, now + 5_000_000_000, CellMode.AUTO, Actor("bench"), "", 1
        )


async def _until(probe: Callable[[], bool], what: str) -> float:
    deadline = time.monotonic() + WAIT_S
    while not probe():
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {what} within {WAIT_S} s")
        await asyncio.sleep(0.0005)
    return time.monotonic()


def _bare_sdo(host: str, port: int, bus: str, count: int) -> list[float]:
    network = canopen.Network()
    # TCP_NODELAY as the gateway's bus has it, so the two differ only in the gateway's layers.
    network.connect(interface="socketcand", host=host, port=port, channel=bus, tcp_tune=True)
    try:
        node = canopen.RemoteNode(2, ObjectDictionary())  # type: ignore[no-untyped-call]
        network.add_node(node)
        node.sdo.MAX_RETRIES = 1
        samples: list[float] = []
        for _ in range(count):
            t0 = time.perf_counter()
            node.sdo.upload(0x6041, 0)
            samples.append(time.perf_counter() - t0)
        return samples
    finally:
        network.disconnect()


async def _bench(rounds: int) -> list[tuple[str, str, str]]:
    logging.getLogger("canopen").setLevel(logging.CRITICAL)
    logging.getLogger("can").setLevel(logging.CRITICAL)
    logging.getLogger("gateways.canopen").setLevel(logging.ERROR)
    clock = SystemClock()
    control_path = Path(tempfile.mkdtemp(prefix="bench-can-")) / "control.sock"
    loss: list[float] = []
    # From the last heartbeat heard to the board's heartbeat_lost: the timeout plus our delay.
    detect: list[float] = []
    emcy: list[float] = []
    async with _mock(control_path) as (host, port, bus):
        # Before the gateway connects: one client on the bus, as the gateway is later.
        bare_sdo = await asyncio.to_thread(_bare_sdo, host, port, bus, 300)
        board: list[DriveBoard] = []

        async def on_board(b: DriveBoard) -> None:
            board[:] = [b]

        async with DriveSupervisor(
            BusConfig("socketcand", bus, host, port),
            clock,
            NODES,
            heartbeat_timeout_ms=HEARTBEAT_TIMEOUT_MS,
            sdo_timeout_s=0.3,
            on_board=on_board,
        ) as supervisor:
            executor = DriveCommandExecutor(
                supervisor, clock, lambda: _cell(clock), _null_ledger, data_age_limit_ms=500
            )
            frames = _Frames(clock)
            tracker = supervisor.tracker("conveyor")
            assert tracker is not None and tracker.identity is not None
            period_ms = tracker.identity.heartbeat_producer_ms or 100

            def drive(name: str) -> object:
                return board[0].drive(name) if board else None

            for _ in range(rounds):
                await control(
                    str(control_path),
                    {"op": "inject", "kind": "drive-heartbeat-loss", "args": {"drive": "conveyor"}},
                )
                t0 = time.monotonic()
                t1 = await _until(
                    lambda: getattr(drive("conveyor"), "heartbeat_lost", False), "loss"
                )
                loss.append(t1 - t0)
                last_ns = tracker.heartbeat_at_ns or 0
                detect.append(t1 - last_ns / 1e9)
                await control(str(control_path), {"op": "clear", "kind": "drive-heartbeat-loss"})
                await _until(
                    lambda: getattr(drive("conveyor"), "heartbeat_fresh", False), "heartbeat"
                )
                await executor.execute(DriveAction.FAULT_RESET, frames.next(), "conveyor")

                await control(
                    str(control_path),
                    {
                        "op": "inject",
                        "kind": "drive-emcy",
                        "args": {"drive": "gripper", "code": 0x2310},
                    },
                )
                t0 = time.monotonic()
                t1 = await _until(lambda: getattr(drive("gripper"), "faulted", False), "EMCY")
                emcy.append(t1 - t0)
                await control(str(control_path), {"op": "clear", "kind": "drive-emcy"})
                await executor.execute(DriveAction.FAULT_RESET, frames.next(), "gripper")
            gateway_sdo: list[float] = []
            for _ in range(300):
                t0 = time.perf_counter()
                await supervisor.bus.upload(2, 0x6041, 0)
                gateway_sdo.append(time.perf_counter() - t0)
    period_s = period_ms / 1000
    timeout_s = HEARTBEAT_TIMEOUT_MS / 1000
    bare = statistics.median(bare_sdo)
    rows = [
        ("heartbeat period (0x1017 of the simulated drives)", f"{period_ms} ms", "1.00"),
        (
            "heartbeat consumer timeout",
            f"{HEARTBEAT_TIMEOUT_MS} ms",
            f"{timeout_s / period_s:.2f} x period",
        ),
    ]
    for name, samples in (
        ("heartbeat loss to board heartbeat_lost", loss),
        ("EMCY to board (in words)", emcy),
    ):
        median_s, p99_s = statistics.median(samples), pct(samples, 0.99)
        rows.append(
            (
                f"{name}, median (n={len(samples)})",
                f"{median_s * 1e3:.1f} ms",
                f"{median_s / period_s:.2f} x period",
            )
        )
        rows.append(
            (
                f"{name}, p99 (n={len(samples)})",
                f"{p99_s * 1e3:.1f} ms",
                f"{p99_s / period_s:.2f} x period",
            )
        )
    for q, label in ((0.5, "median"), (0.99, "p99")):
        over_s = pct(detect, q) - timeout_s
        rows.append(
            (
                f"last heartbeat to heartbeat_lost beyond the timeout, {label}",
                f"{over_s * 1e3:.1f} ms",
                f"{over_s / period_s:.3f} x period",
            )
        )
    rows.append(("bare canopen SDO upload 0x6041 (baseline)", f"{bare * 1e3:.3f} ms", "1.00"))
    gateway = statistics.median(gateway_sdo)
    rows.append(
        (
            "gateway SDO upload 0x6041, median (n=300)",
            f"{gateway * 1e3:.3f} ms",
            f"{gateway / bare:.2f} x bare",
        )
    )
    rows.append(
        (
            "gateway SDO upload 0x6041, p99 (n=300)",
            f"{pct(gateway_sdo, 0.99) * 1e3:.3f} ms",
            f"{pct(gateway_sdo, 0.99) / bare:.2f} x bare",
        )
    )
    return rows


async def _null_ledger(_entry: object) -> int:
    return 1


def main() -> None:
    """Run the measurements and print the table."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=20, help="heartbeat losses and EMCYs")
    args = parser.parse_args()
    print_table(asyncio.run(_bench(max(3, min(args.rounds, 200)))))


if __name__ == "__main__":
    main()
