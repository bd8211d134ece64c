"""`python -m bench.confinement`: what the OS confinement costs, confined against unconfined.

In one run, cells started alternately confined (every service: no_new_privs, seccomp, Landlock;
as root, each as its own user) and `--unconfined` (the same processes and users, no seccomp or
Landlock): the time `cell run --sim` takes to be ready, and the select-program path through
CellCommand (the gateway's syscalls, its ledger append, the Modbus write and read-back), and a
bare Cap'n Proto call answered by the gateway (free of the PLC's scan phase, which moves the
select path's median by milliseconds from cell to cell), each as a median, with the difference
as a ratio and in absolute terms. Goal (issue 11): < 5 % and
< 0.2 ms. Every loop is bounded.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import statistics
import time

import capnp

from bench._support import print_table, safety_state, select_durations, sim_settings
from cell._launcher import Launcher


async def _one_cell(confine: bool, rounds: int) -> tuple[float, list[float], list[float]]:
    settings = dataclasses.replace(sim_settings("cell-bench-conf-"), security_confine=confine)
    async with Launcher(settings) as launcher:
        ready_s = launcher.ready_after_s
        safety = await safety_state(launcher)
        await select_durations(launcher, safety, 20)  # warm the path
        selects = await select_durations(launcher, safety, rounds, first_seq=100)
        # Free of the PLC's scan phase: a Cap'n Proto call answered by the confined gateway
        # (its seccomp filter and Landlock domain on every syscall of the round trip).
        calls: list[float] = []
        for _ in range(rounds * 5):
            t0 = time.perf_counter()
            await safety.current()
            calls.append(time.perf_counter() - t0)
        return ready_s, selects, calls


async def _bench(cells: int, rounds: int) -> list[tuple[str, str, str]]:
    ready: dict[bool, list[float]] = {True: [], False: []}
    select: dict[bool, list[float]] = {True: [], False: []}
    call: dict[bool, list[float]] = {True: [], False: []}
    await _one_cell(True, 20)  # a first cell pays for cold caches: not counted
    for index in range(cells * 2):
        # ABBA order, so a drift of the machine over the run falls on both kinds alike.
        confine = index % 4 in (0, 3)
        ready_s, durations, calls = await _one_cell(confine, rounds)
        ready[confine].append(ready_s)
        select[confine].extend(durations)
        call[confine].extend(calls)
    rows: list[tuple[str, str, str]] = []
    for what, values, unit, scale in (
        ("cell run --sim to ready", ready, "s", 1.0),
        ("select program, end to end", select, "ms", 1e3),
        ("safetyState.current() to the gateway", call, "ms", 1e3),
    ):
        base = statistics.median(values[False])
        confined = statistics.median(values[True])
        n = len(values[True])
        rows.append(
            (f"{what}, unconfined (baseline), median (n={n})", f"{base * scale:.3f} {unit}", "1.00")
        )
        rows.append(
            (
                f"{what}, confined, median (n={n})",
                f"{confined * scale:.3f} {unit}",
                f"{confined / base:.3f} x ({(confined - base) * 1e3:+.3f} ms)",
            )
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cells", type=int, default=3, help="cells of each kind (alternating)")
    parser.add_argument("--rounds", type=int, default=200, help="selections per cell")
    args = parser.parse_args()
    rows = asyncio.run(capnp.run(_bench(args.cells, args.rounds)))
    print_table(rows)


if __name__ == "__main__":
    main()
