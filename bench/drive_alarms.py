"""`make bench`: drive faults to their alarms in a whole simulated cell, against the heartbeat
period.

A `cell run --sim` in this process (the launcher, every service its own process, the shipped
300 ms heartbeat timeout). Measured, round by round: a conveyor heartbeat loss injected on the
mock to `drive.conveyor.heartbeat` active, and a gripper EMCY 0x2310 to `drive.gripper.emcy`
active, each two ways: as an alarm subscriber (the console's grant) receives the list, and by
the alarm's own activation time against the injection's. Baselines: the drives' heartbeat
period (0x1017, 100 ms) and the consumer timeout. After each round the drive is re-admitted as
an operator would: the fault cleared, a latched alarm reset, a drive fault reset asked by op1
and signed by sup1. Every loop is bounded.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time
from collections.abc import Callable

import capnp

from bench._support import control, pct, print_table, sim_settings
from cell import AlarmInfo, AlarmState, Feed, schema
from cell._alarmcaps import ActiveAlarms, AlarmViewClient
from cell._launcher import Launcher
from drills._actions import seat
from drills._observe_console import Sessions

HEARTBEAT_PERIOD_MS = 100  # the simulated drives' 0x1017
_WAIT_S = 10.0
_RECOVER_S = 20.0


async def _alarm_view(launcher: Launcher) -> AlarmViewClient:
    """The alarmView capability as the console holds it, through the launcher."""
    wrapper = await launcher._wrap_grant("web", "alarmView")
    return AlarmViewClient(schema.alarms.AlarmView._new_client(wrapper))


async def _first(feed: Feed[ActiveAlarms], wanted: Callable[[AlarmInfo], bool]) -> AlarmInfo:
    async for alarms in feed.follow():
        for alarm in alarms or ():
            if wanted(alarm):
                return alarm
    raise AssertionError("the alarm feed ended")


def _active(key: str) -> Callable[[AlarmInfo], bool]:
    return lambda a: a.key == key and a.state in (AlarmState.UNACK_ACTIVE, AlarmState.ACK_ACTIVE)


async def _round(
    feed: Feed[ActiveAlarms], control_path: str, key: str, kind: str, args: dict[str, object]
) -> tuple[float, float]:
    """(seen by a subscriber, raised by the engine) seconds after one injection."""
    waiter = asyncio.ensure_future(_first(feed, _active(key)))
    wall_ns = time.time_ns()
    t0 = time.perf_counter()
    answer = await control(control_path, {"op": "inject", "kind": kind, "args": args})
    if not answer.get("ok"):
        raise SystemExit(f"bench.drive_alarms: the mock refused {kind}: {answer}")
    alarm = await asyncio.wait_for(waiter, _WAIT_S)
    seen_s = time.perf_counter() - t0
    return seen_s, (alarm.since_ns - wall_ns) / 1e9


async def _readmit(sessions: Sessions, control_path: str, drive: str, kind: str, key: str) -> None:
    """Clear the fault and bring the drive back as at the console (four eyes)."""
    await control(control_path, {"op": "clear", "kind": kind})
    deadline = time.monotonic() + _RECOVER_S
    said = ""
    while time.monotonic() < deadline:
        board = await sessions.get_json("/api/drives")
        state = next(d for d in board["drives"] if d["name"] == drive)
        alarms = await sessions.get_json("/api/alarms")
        latched = any(a["key"] == key and a.get("latched") for a in alarms)
        if board["live"] and not state["problem"] and not latched:
            return
        if latched:
            async with seat(sessions, "sup1"):
                reset = f"/api/alarms/{key}/reset"
                await sessions.call("sup1", "POST", reset, {"comment": "bench"})
        if "fault_reset" in state["actions"]:
            asked = await sessions.call("op1", "POST", f"/api/drives/{drive}/fault-reset", {})
            if asked.status_code != 202 and asked.text != said:
                said = asked.text
                print(f"bench.drive_alarms: fault reset of {drive} refused: {said}", flush=True)
            if asked.status_code == 202:
                async with seat(sessions, "sup1"):
                    await sessions.call(
                        "sup1",
                        "POST",
                        f"/api/approvals/{asked.json()['approval_id']}/approve",
                        {"password": "sup1-sim", "comment": "bench"},
                    )
        await asyncio.sleep(0.3)
    raise SystemExit(
        f"bench.drive_alarms: drive {drive} did not come back in {_RECOVER_S} s: {state}"
    )


async def _bench(rounds: int) -> list[tuple[str, str, str]]:
    settings = sim_settings("bench-drives-")
    timeout_ms = settings.canopen_heartbeat_timeout_ms
    async with Launcher(settings) as launcher:
        view = await _alarm_view(launcher)
        feed: Feed[ActiveAlarms] = Feed(())
        subscription = await view.mirror_into(feed)
        sessions = Sessions(f"http://127.0.0.1:{settings.web_port}")
        control_path = settings.mockplc_control
        cases: tuple[tuple[str, str, str, str, dict[str, object]], ...] = (
            ("heartbeat", "conveyor", "drive-heartbeat-loss", "drive.conveyor.heartbeat", {}),
            ("EMCY 0x2310", "gripper", "drive-emcy", "drive.gripper.emcy", {"code": 0x2310}),
        )
        results: dict[str, tuple[list[float], list[float]]] = {}
        try:
            for label, drive, kind, key, args in cases:
                seen: list[float] = []
                raised: list[float] = []
                for _ in range(rounds):
                    s, r = await _round(feed, control_path, key, kind, {"drive": drive, **args})
                    seen.append(s)
                    raised.append(r)
                    await _readmit(sessions, control_path, drive, kind, key)
                results[label] = (seen, raised)
        finally:
            await subscription.cancel()
            await sessions.aclose()
    period_s = HEARTBEAT_PERIOD_MS / 1000
    rows = [
        ("heartbeat period (baseline)", f"{HEARTBEAT_PERIOD_MS} ms", "1"),
        (
            "heartbeat consumer timeout",
            f"{timeout_ms} ms",
            f"{timeout_ms / HEARTBEAT_PERIOD_MS:.1f}x",
        ),
    ]
    for label, (seen, raised) in results.items():
        for how, values in (("raised (engine time)", raised), ("seen by a subscriber", seen)):
            median_s = statistics.median(values)
            rows.append(
                (
                    f"{label} -> alarm {how}, median (n={len(values)})",
                    f"{median_s * 1000:.0f} ms",
                    f"{median_s / period_s:.2f}x",
                )
            )
            rows.append(
                (
                    f"{label} -> alarm {how}, p90",
                    f"{pct(values, 0.9) * 1000:.0f} ms",
                    f"{pct(values, 0.9) / period_s:.2f}x",
                )
            )
    return rows


def main() -> None:
    """Measure and print the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.drive_alarms", description=__doc__)
    parser.add_argument("--rounds", type=int, default=8, help="rounds per fault (1..50)")
    args = parser.parse_args()
    rounds = max(1, min(args.rounds, 50))
    print_table(asyncio.run(capnp.run(_bench(rounds))))


if __name__ == "__main__":
    main()
