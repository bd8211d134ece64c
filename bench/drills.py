"""`python -m bench.drills`: the standard drill library's wall time, drill by drill, as ratios.

Baselines, measured in this run: a bare `cell run --sim` from start to "cell ready" (what every
fresh cell of the runner costs) and the PLC poll period. Then the whole library, as CI runs it
(`python -m drills run --all`, one shared cell where the drills allow it), and each drill's own
time from its report. `--make-test-s N` (a measured `make test` on this machine) adds the
library's share of it. One run of each; bounded by the runner's own limits.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench._support import print_table
from cell import Settings
from drills._cellproc import fresh_cell

_READY_TIMEOUT_S = 90.0
_LIBRARY_TIMEOUT_S = 900.0


def _cell_start_s(work: Path) -> float:
    """Seconds from `cell run --sim` to its "cell ready" line: the drill runner's own fresh cell."""

    async def start() -> float:
        started = time.monotonic()
        async with fresh_cell(work):
            return time.monotonic() - started

    return asyncio.run(start())


def _library(report: Path) -> tuple[float, int, str]:
    """The whole library's wall time, its exit status and the last lines it printed."""
    started = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "drills", "run", "--all", "--report", str(report)],
        capture_output=True,
        text=True,
        timeout=_LIBRARY_TIMEOUT_S,
        check=False,
    )
    return time.monotonic() - started, done.returncode, (done.stdout + done.stderr)[-3000:]


def main() -> None:
    """Measure and print the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.drills", description=__doc__)
    parser.add_argument("--make-test-s", type=float, default=None, help="a measured make test")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench-drills-"))
    os.chmod(work, 0o700)
    poll_s = Settings().poll_period_ms / 1000
    start_s = _cell_start_s(work)
    wall_s, status, tail = _library(work / "report")
    if status != 0:
        print(tail, file=sys.stderr)
        raise SystemExit(f"bench.drills: the library did not pass (exit {status})")
    report = json.loads((work / "report" / "report.json").read_text())
    drills = report["drills"]
    durations = sorted(((d["duration_ms"] / 1000, d["name"]) for d in drills), reverse=True)
    rows = [
        ("PLC poll period (baseline)", f"{poll_s * 1000:.0f} ms", "1"),
        ("cell run --sim to ready (baseline)", f"{start_s:.2f} s", f"{start_s / poll_s:.0f} polls"),
        (
            f"whole library, {len(drills)} drills",
            f"{wall_s:.1f} s",
            f"{wall_s / start_s:.1f} cell starts",
        ),
        (
            "drills alone (sum of their reports)",
            f"{sum(d for d, _ in durations):.1f} s",
            f"{sum(d for d, _ in durations) / wall_s:.0%} of the wall time",
        ),
        (
            "mean drill",
            f"{sum(d for d, _ in durations) / len(durations):.2f} s",
            f"{sum(d for d, _ in durations) / len(durations) / poll_s:.0f} polls",
        ),
    ]
    rows += [
        (f"  {name}", f"{seconds:.2f} s", f"{seconds / start_s:.2f} cell starts")
        for seconds, name in durations[:5]
    ]
    if args.make_test_s:
        rows.append(
            ("share of make test", f"{args.make_test_s:.0f} s", f"{wall_s / args.make_test_s:.1%}")
        )
    rows.append(("goal: whole library", "180 s", f"{wall_s / 180:.0%} of it"))
    print_table(rows)


if __name__ == "__main__":
    main()
