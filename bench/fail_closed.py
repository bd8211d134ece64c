"""`python -m bench.fail_closed`: how fast the cell fails closed, as ratios of its own limits.

On a simulated cell (every service a real process, the mock PLC over Modbus TCP):

- a frozen PLC gateway (SIGSTOP) to a consumer's copy reading SAFETY UNKNOWN: a SafetyMirror
  in this process, subscribed through the launcher as every service is, against the
  data-age limit (the bound is the limit plus one poll);
- a hand start at the cell's panel with no lease to the STOP, against the guard's 0.3 s settle;
- what the per-poll safety pushes cost: the CPU of the gateway and of every consumer per
  second, with the pushes on and then paused (the gateway's test hook), as a share of a core.

Every loop is bounded; the cell runs at the production data-age limit of 200 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import os
import signal
import statistics
import time
from typing import Any

import capnp

from bench._support import control, pct, print_table, safety_state, sim_settings
from cell._feed import Feed
from cell._launcher import Launcher
from cell._mirror import SafetyMirror, unknown_safety
from cell._types import SafetyReason, SafetySnapshot

CLK_TCK = os.sysconf("SC_CLK_TCK")
CONSUMERS = ("cell.approval", "jobs", "alarms", "gateways.mes", "web")


def _cpu_s(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()  # noqa: SIM115
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _pids(launcher: Launcher) -> dict[str, int]:
    services = launcher.statistics()["services"]
    assert isinstance(services, dict)
    return {name: int(info["pid"]) for name, info in services.items()}


async def _journal(path: str, since: int) -> list[dict[str, Any]]:
    answer = await control(path, {"op": "journal", "since": since})
    return list(answer["entries"])


async def _newest(path: str) -> int:
    return int((await control(path, {"op": "journal", "since": 2**62}))["next"])


async def _wait(predicate: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = await predicate()
        if value:
            return value
        await asyncio.sleep(0.005)
    raise TimeoutError(what)


async def _freeze_detection(launcher: Launcher, limit_ms: int, rounds: int) -> list[float]:
    safety = await safety_state(launcher)
    feed: Feed[SafetySnapshot] = Feed(unknown_safety())
    mirror = SafetyMirror(feed, _MonotonicClock(), limit_ms)
    subscription = await safety.mirror_into(mirror)
    watch = asyncio.ensure_future(mirror.watch())
    latencies: list[float] = []
    try:
        for _ in range(rounds):
            await _wait(lambda: _true(mirror.live and feed.latest.ok), 10, "safe")
            await asyncio.sleep(0.05)
            pid = _pids(launcher)["gateways.plc"]
            t0 = time.monotonic()
            os.kill(pid, signal.SIGSTOP)
            try:
                await _wait(
                    lambda: _true(SafetyReason.STREAM_LOST in feed.latest.reasons), 5, "unknown"
                )
                latencies.append(time.monotonic() - t0)
            finally:
                os.kill(pid, signal.SIGCONT)
    finally:
        watch.cancel()
        await subscription.cancel()
    return latencies


async def _true(value: bool) -> bool:
    return value


class _MonotonicClock:
    def wall_ns(self) -> int:
        return time.time_ns()

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)


async def _hand_start_to_stop(path: str, rounds: int) -> list[float]:
    latencies: list[float] = []
    for _ in range(rounds):
        since = await _newest(path)
        answer = await control(
            path, {"op": "inject", "kind": "local-start", "args": {"program": 1}}
        )
        if not answer.get("ok"):
            await asyncio.sleep(0.5)
            continue

        async def stopped(since: int = since) -> Any:
            entries = await _journal(path, since)
            starts = [e for e in entries if e["source"] == "local"]
            stops = [e for e in entries if e["command_name"] == "STOP"]
            return (starts[0], stops[0]) if starts and stops else None

        start, stop = await _wait(stopped, 5, "the guard's stop")
        latencies.append((stop["monotonic_ns"] - start["monotonic_ns"]) / 1e9)
        await asyncio.sleep(0.3)
    return latencies


async def _cpu_per_s(launcher: Launcher, seconds: float) -> dict[str, float]:
    pids = _pids(launcher)
    before = {name: _cpu_s(pid) for name, pid in pids.items()}
    await asyncio.sleep(seconds)
    return {name: (_cpu_s(pid) - before[name]) / seconds for name, pid in pids.items()}


async def _bench(rounds: int) -> list[tuple[str, str, str]]:
    settings = dataclasses.replace(sim_settings("cell-bench-fc-"), plc_data_age_limit_ms=200)
    os.environ["CELL_TEST_HOOKS"] = "1"  # the gateway's push pause, for the cost baseline
    limit_ms = settings.plc_data_age_limit_ms
    poll_s = settings.poll_period_ms / 1000
    rows: list[tuple[str, str, str]] = []
    async with Launcher(settings) as launcher:
        path = settings.mockplc_control
        await asyncio.sleep(2.0)  # every consumer subscribed and settled
        on = await _cpu_per_s(launcher, 10.0)
        os.kill(_pids(launcher)["gateways.plc"], signal.SIGUSR1)
        await asyncio.sleep(1.0)
        off = await _cpu_per_s(launcher, 10.0)
        os.kill(_pids(launcher)["gateways.plc"], signal.SIGUSR2)
        total_on, total_off = sum(on.values()), sum(off.values())
        rows.append(
            (
                "idle cell CPU, safety pushed every poll",
                f"{total_on * 100:.1f} % core",
                f"{total_on / max(total_off, 1e-9):.2f} x paused",
            )
        )
        rows.append(
            ("idle cell CPU, pushes paused (baseline)", f"{total_off * 100:.1f} % core", "")
        )
        for name in ("gateways.plc", *CONSUMERS):
            rows.append(
                (
                    f"  {name}: on / paused",
                    f"{on[name] * 100:.1f} / {off[name] * 100:.1f} %",
                    "",
                )
            )
        await asyncio.sleep(2.0)

        frozen = await _freeze_detection(launcher, limit_ms, max(3, rounds // 5))
        rows.append(
            (
                f"frozen gateway to consumer UNKNOWN, median (n={len(frozen)})",
                f"{statistics.median(frozen) * 1e3:.0f} ms",
                f"{statistics.median(frozen) * 1e3 / limit_ms:.2f} x limit",
            )
        )
        rows.append(
            (
                "  max (bound: limit + one poll)",
                f"{max(frozen) * 1e3:.0f} ms",
                f"{max(frozen) / (limit_ms / 1000 + poll_s):.2f} x bound",
            )
        )

        hand = await _hand_start_to_stop(path, max(3, rounds // 5))
        rows.append(
            (
                f"hand start to the guard's STOP, median (n={len(hand)})",
                f"{statistics.median(hand) * 1e3:.0f} ms",
                f"{statistics.median(hand) / 0.3:.2f} x settle",
            )
        )
        rows.append(("  p90", f"{pct(hand, 0.9) * 1e3:.0f} ms", ""))
    return rows


def main() -> None:
    """Run the measurements and print the table."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=20, help="repetitions per measurement")
    args = parser.parse_args()
    print_table(asyncio.run(capnp.run(_bench(max(5, min(args.rounds, 200))))))


if __name__ == "__main__":
    main()
