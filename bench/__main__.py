"""`make bench`: measure the simulated cell and print a table of ratios against baselines.

Baselines, measured in this process and run: the PLC poll period, a bare pymodbus read of the
status block, and a bare Cap'n Proto round trip to the ledger. Every loop is bounded.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import time
from pathlib import Path

import capnp
from pymodbus.client import AsyncModbusTcpClient

from bench._support import (
    estop_latencies,
    pct,
    print_table,
    reset_latched_alarms,
    safety_state,
    select_durations,
    sim_settings,
)
from cell import Actor, schema
from cell._approvalcaps import ApprovalDeskClient, ApprovalRequestsClient
from cell._approvaltypes import ApprovalAction, ApprovalRequest, Signature
from cell._launcher import Launcher
from cell.approval import default_hasher


def _rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


async def _bench(rounds: int) -> list[tuple[str, str, str]]:
    rows: list[tuple[str, str, str]] = []
    settings = sim_settings("cell-bench-")
    started = time.monotonic()
    async with Launcher(settings) as launcher:
        ready_s = time.monotonic() - started
        poll_s = settings.poll_period_ms / 1000
        rows.append(
            ("cell run --sim to ready", f"{ready_s:.2f} s", f"{ready_s / poll_s:.0f} polls")
        )

        # Baseline 1: a bare pymodbus read of the 40-register status block.
        client = AsyncModbusTcpClient("127.0.0.1", port=settings.plc_port, timeout=0.5, retries=0)
        await client.connect()
        bare: list[float] = []
        for _ in range(300):
            t0 = time.perf_counter()
            await client.read_holding_registers(0, count=40, device_id=1)
            bare.append(time.perf_counter() - t0)
        client.close()
        bare_read_s = statistics.median(bare)
        rows.append(
            ("bare pymodbus read, 40 registers (baseline)", f"{bare_read_s * 1e3:.3f} ms", "1.00")
        )

        # Safety reaction: PLC bit change (the mock's acknowledgement of the injection) to the
        # snapshot arriving at a subscriber in another process hop, through the launcher.
        safety = await safety_state(launcher)
        latencies = await estop_latencies(
            safety, settings.mockplc_control, poll_s, rounds, ready_timeout_s=10
        )
        median_s, p99_s = statistics.median(latencies), pct(latencies, 0.99)
        rows.append(("poll period (baseline)", f"{poll_s * 1e3:.0f} ms", "1.00"))
        rows.append(
            (
                f"safety: e-stop to subscriber, median (n={rounds})",
                f"{median_s * 1e3:.1f} ms",
                f"{median_s / poll_s:.2f} x poll",
            )
        )
        rows.append(
            (
                f"safety: e-stop to subscriber, p99 (n={rounds})",
                f"{p99_s * 1e3:.1f} ms",
                f"{p99_s / poll_s:.2f} x poll",
            )
        )

        # Command path: a program selection through CellCommand (launcher hop, frame checks,
        # ledger append, FC16 write, read-back, ack wait) against the bare read.
        durations = await select_durations(launcher, safety, rounds)
        med = statistics.median(durations)
        rows.append(
            (
                f"select program, end to end, median (n={rounds})",
                f"{med * 1e3:.1f} ms",
                f"{med / bare_read_s:.0f} x bare read",
            )
        )

        # The e-stops latched their alarm, which holds every approval until a person resets
        # it: the supervisor does, at the console, as after a real e-stop.
        await reset_latched_alarms(f"http://127.0.0.1:{settings.web_port}")

        # Approval to program running: from the second person's signature (password check
        # included) to the lease's run() answered, which the gateway answers once ROBOT_MODE is
        # running on the PLC.
        requests = ApprovalRequestsClient(
            schema.approval.ApprovalRequests._new_client(
                await launcher._wrap_grant("jobs", "approvalRequests")
            )
        )
        desk = ApprovalDeskClient(
            schema.approval.ApprovalDesk._new_client(
                await launcher._wrap_grant("web", "approvalDesk")
            )
        )
        approval_rounds = max(5, rounds // 2)
        approve_to_running: list[float] = []
        signing: list[float] = []
        for n in range(approval_rounds):
            asked = await requests.ask(
                ApprovalRequest(
                    action=ApprovalAction.RUN_PROGRAM,
                    job_order_id=f"bench-{n}",
                    program=1,
                    runs=1,
                    # As jobs relays an operator's start: the grant is jobs', `via` one it
                    # relays for (a `cli` via through jobs' grant is refused as forged).
                    requester=Actor("web", "op1", "bench"),
                    via="web",
                )
            )
            if not asked.accepted or asked.ticket is None:
                raise RuntimeError(f"ask refused in the bench: {asked.reason}")
            t0 = time.perf_counter()
            decision = await desk.sign(asked.approval_id, Signature("op2", "op2-sim", "approve"))
            t_signed = time.perf_counter()
            if not decision.accepted:
                raise RuntimeError(f"sign refused in the bench: {decision.reason}")
            grant = await asked.ticket.lease()
            if grant.lease is None:
                raise RuntimeError(f"no lease in the bench: {grant.reason}")
            result = await grant.lease.run()
            t1 = time.perf_counter()
            if not result.accepted:
                raise RuntimeError(f"run refused in the bench: {result}")
            approve_to_running.append(t1 - t0)
            signing.append(t_signed - t0)
            await grant.lease.finish()
        med, p99 = statistics.median(approve_to_running), pct(approve_to_running, 0.99)
        rows.append(
            (
                f"approve to program running, median (n={approval_rounds})",
                f"{med * 1e3:.0f} ms",
                f"{med / poll_s:.1f} x poll",
            )
        )
        rows.append(
            (
                f"approve to program running, p99 (n={approval_rounds})",
                f"{p99 * 1e3:.0f} ms",
                f"{p99 / poll_s:.1f} x poll",
            )
        )
        rows.append(
            (
                "  of which the signature (sim: argon2id 8 MiB, 1 pass)",
                f"{statistics.median(signing) * 1e3:.0f} ms",
                "",
            )
        )
        # What a real cell's signature adds instead: the production hash, checked here.
        production = default_hasher()
        stored = production.hash("op2-sim")
        checks = []
        for _ in range(5):
            started = time.perf_counter()
            production.verify(stored, "op2-sim")
            checks.append(time.perf_counter() - started)
        rows.append(
            (
                "  production password check (argon2id 64 MiB, 3 passes)",
                f"{statistics.median(checks) * 1e3:.0f} ms",
                "",
            )
        )

        info = launcher.statistics()
        services = info["services"]
        assert isinstance(services, dict)
        for name, service in services.items():
            rows.append((f"RSS {name}", f"{_rss_kib(service['pid']) / 1024:.1f} MiB", ""))
        mock_pid = info["mockplc_pid"]
        if isinstance(mock_pid, int) and mock_pid:
            rows.append(("RSS mockplc", f"{_rss_kib(mock_pid) / 1024:.1f} MiB", ""))
        rows.append(("RSS launcher", f"{_rss_kib(os.getpid()) / 1024:.1f} MiB", ""))
    return rows


def main() -> None:
    """Run the benchmarks and print the table."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=50, help="repetitions per measurement")
    args = parser.parse_args()
    print_table(asyncio.run(capnp.run(_bench(max(5, min(args.rounds, 1000))))))


if __name__ == "__main__":
    main()
