"""`make bench`: the OPC UA PLC link against the Modbus one, as ratios in one run.

For each link a simulated cell runs with `plc_protocol` set; the e-stop is injected at a random
point of the poll cycle and timed to the snapshot reaching a subscriber through the launcher.
Baselines: a bare asyncua read of the mock's `Status` array and a bare pymodbus read of the
same 40 registers, both measured here. Every loop is bounded.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import statistics
import time

import capnp
from asyncua import Client, ua
from pymodbus.client import AsyncModbusTcpClient

from bench._support import (
    estop_latencies,
    free_port,
    pct,
    print_table,
    safety_state,
    sim_settings,
)
from cell._launcher import Launcher

_NAMESPACE_URI = "urn:cell-supervisor:mockplc"


async def _bare_asyncua_read(endpoint: str, count: int) -> float:
    client = Client(endpoint, timeout=2)
    await client.connect()
    try:
        ns = await client.get_namespace_index(_NAMESPACE_URI)
        read = ua.ReadParameters(
            NodesToRead=[
                ua.ReadValueId(NodeId=ua.NodeId("Status", ns), AttributeId=ua.AttributeIds.Value)
            ]
        )
        samples: list[float] = []
        for _ in range(count):
            t0 = time.perf_counter()
            await client.uaclient.read(read)
            samples.append(time.perf_counter() - t0)
        return statistics.median(samples)
    finally:
        await client.disconnect()


async def _bare_modbus_read(port: int, count: int) -> float:
    client = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=0.5, retries=0)
    await client.connect()
    samples: list[float] = []
    for _ in range(count):
        t0 = time.perf_counter()
        await client.read_holding_registers(0, count=40, device_id=1)
        samples.append(time.perf_counter() - t0)
    client.close()
    return statistics.median(samples)


async def _bench(rounds: int) -> list[tuple[str, str, str]]:
    rows: list[tuple[str, str, str]] = []
    results: dict[str, list[float]] = {}
    bare: dict[str, float] = {}
    poll_s = 0.0
    for protocol in ("modbus", "opcua"):
        settings = dataclasses.replace(
            sim_settings(f"cell-bench-{protocol}-"),
            plc_protocol=protocol,
            mockplc_opcua_port=free_port(),
        )
        poll_s = settings.poll_period_ms / 1000
        async with Launcher(settings) as launcher:
            if protocol == "opcua":
                endpoint = f"opc.tcp://127.0.0.1:{settings.mockplc_opcua_port}/"
                bare["opcua"] = await _bare_asyncua_read(endpoint, 300)
            bare["modbus"] = await _bare_modbus_read(settings.plc_port, 300)
            results[protocol] = await estop_latencies(
                await safety_state(launcher),
                settings.mockplc_control,
                poll_s,
                rounds,
                ready_timeout_s=15,
            )
    base = bare["opcua"]
    rows.append(("bare asyncua read of Status[40] (baseline)", f"{base * 1e3:.3f} ms", "1.00"))
    rows.append(
        (
            "bare pymodbus read, 40 registers",
            f"{bare['modbus'] * 1e3:.3f} ms",
            f"{bare['modbus'] / base:.2f} x asyncua read",
        )
    )
    rows.append(("poll period = publishing interval", f"{poll_s * 1e3:.0f} ms", ""))
    modbus_median = statistics.median(results["modbus"])
    for protocol, samples in results.items():
        median_s, p99_s = statistics.median(samples), pct(samples, 0.99)
        rows.append(
            (
                f"{protocol}: e-stop to subscriber, median (n={len(samples)})",
                f"{median_s * 1e3:.1f} ms",
                f"{median_s / poll_s:.2f} x poll, {median_s / modbus_median:.2f} x modbus",
            )
        )
        rows.append(
            (
                f"{protocol}: e-stop to subscriber, p99 (n={len(samples)})",
                f"{p99_s * 1e3:.1f} ms",
                f"{p99_s / poll_s:.2f} x poll",
            )
        )
    return rows


def main() -> None:
    """Run both links and print the table."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=50, help="e-stops per link")
    args = parser.parse_args()
    print_table(asyncio.run(capnp.run(_bench(max(5, min(args.rounds, 1000))))))


if __name__ == "__main__":
    main()
