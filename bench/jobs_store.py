"""`python -m bench.jobs_store`: the job store's write rate against a bare SQLite insert.

Both run in this process, on the same file system, with WAL and `synchronous=FULL`, one
transaction a write: the baseline inserts one small row per transaction; the job store makes
ISA-95 transitions (Start / RevokeStart alternately, each a job-row update plus a history row),
and count updates (the job row only, as the sequencer writes once a cycle).
"""

from __future__ import annotations

import argparse
import asyncio
import sqlite3
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from cell import Actor, SystemClock
from cell._jobtypes import JobOrder, Transition
from jobs import JobBook, JobStore
from jobs._counting import RunCounters

ACTOR = Actor(service="web", person="bench", terminal="bench")


WARM_UP = 50  # untimed writes first: the first fsyncs of a new file cost more


def _timed(rounds: int, write: Callable[[int], object]) -> list[float]:
    for index in range(WARM_UP):
        write(index)
    times_ms = []
    for index in range(WARM_UP, WARM_UP + rounds):
        started = time.perf_counter()
        write(index)
        times_ms.append((time.perf_counter() - started) * 1000)
    return times_ms


def _bare_insert(folder: Path, rounds: int) -> list[float]:
    db = sqlite3.connect(folder / "bare.sqlite3", isolation_level=None)
    db.execute("PRAGMA journal_mode = WAL")
    db.execute("PRAGMA synchronous = FULL")
    db.execute("CREATE TABLE t (id INTEGER PRIMARY KEY, at_ns INTEGER, text TEXT)")

    def write(index: int) -> None:
        db.execute("BEGIN IMMEDIATE")
        db.execute("INSERT INTO t (at_ns, text) VALUES (?, ?)", (time.time_ns(), f"row {index}"))
        db.execute("COMMIT")

    try:
        return _timed(rounds, write)
    finally:
        db.close()


async def _job_store(folder: Path, rounds: int) -> tuple[list[float], list[float]]:
    clock = SystemClock()
    with JobStore(folder / "jobs" / "jobs.sqlite3") as store:
        book = JobBook(store, clock)
        order = JobOrder(job_order_id="B-1", program=1, runs_planned=100_000, name="bench")
        assert book.store_new(order, ACTOR, start=False).ok

        def transition(index: int) -> None:
            step = Transition.START if index % 2 == 0 else Transition.REVOKE_START
            assert book.apply("B-1", step, ACTOR).ok

        transitions = _timed(rounds, transition)
        record = book.find("B-1")
        assert record is not None
        one_cycle = RunCounters(cycles=1, good=1, bad=0)
        seq = record.seq
        counts = _timed(rounds, lambda _index: book.record_counts(seq, "B-1", one_cycle, None))
    return transitions, counts


def _row(name: str, times_ms: list[float], baseline_ms: float) -> tuple[str, ...]:
    mean = statistics.fmean(times_ms)
    p99 = sorted(times_ms)[int(0.99 * (len(times_ms) - 1))]
    return (
        name,
        str(len(times_ms)),
        f"{mean:.3f}",
        f"{p99:.3f}",
        f"{1000 / mean:.0f}",
        f"{mean / baseline_ms:.2f}x",
    )


def main() -> None:
    """Measure and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=500, help="writes per measurement")
    parser.add_argument("--dir", type=Path, default=None, help="folder to measure in")
    args = parser.parse_args()
    # The book keeps one ledger entry per transition in memory here (nothing drains it).
    rounds = max(10, min(args.rounds, 5000))
    with tempfile.TemporaryDirectory(prefix="cell-bench-jobs-", dir=args.dir) as tmp:
        folder = Path(tmp)
        bare = _bare_insert(folder, rounds)
        transitions, counts = asyncio.run(_job_store(folder, rounds))
    baseline = statistics.fmean(bare)
    rows = [
        ("write", "n", "mean ms", "p99 ms", "per s", "vs bare"),
        _row("bare SQLite insert (FULL)", bare, baseline),
        _row("job transition (row + history)", transitions, baseline),
        _row("job count update (row)", counts, baseline),
    ]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for index, row in enumerate(rows):
        print("  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)))
        if index == 0:
            print("  ".join("-" * width for width in widths))


if __name__ == "__main__":
    main()
