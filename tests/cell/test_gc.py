"""Garbage is collected on the event loop's thread only (cell/_gc.py): a worker thread that
allocates never runs a collection, so no Cap'n Proto object is finalized off its loop."""

from __future__ import annotations

import asyncio
import gc
import threading
from collections.abc import Iterator

import pytest

from cell._gc import collect_due, collect_garbage, collect_on_the_loop_only


class _Cycle:
    """An object in a reference cycle that notes the thread that finalizes it."""

    finalized_on: list[str] = []

    def __init__(self) -> None:
        self.me = self

    def __del__(self) -> None:
        _Cycle.finalized_on.append(threading.current_thread().name)


@pytest.fixture(autouse=True)
def _fresh() -> Iterator[None]:
    _Cycle.finalized_on.clear()
    collect_on_the_loop_only()
    gc.collect()
    yield
    _kept.clear()
    gc.collect()


# What the workers allocate stays alive until the test ends: allocations minus deallocations
# is what moves the collector's young count.
_kept: list[object] = []


def _litter_in_a_worker(cycles: int, allocations: int) -> None:
    def work() -> None:
        for _ in range(cycles):
            _Cycle()
        # Past the young threshold: CPython would have collected here, on this thread.
        _kept.append([[] for _ in range(allocations)])

    worker = threading.Thread(target=work, name="worker")
    worker.start()
    worker.join()


def test_a_worker_that_allocates_past_the_thresholds_collects_nothing() -> None:
    _litter_in_a_worker(50, 20 * gc.get_threshold()[0])
    assert _Cycle.finalized_on == []
    assert gc.get_count()[0] >= gc.get_threshold()[0]


def test_the_due_collection_runs_on_the_calling_thread() -> None:
    _litter_in_a_worker(50, 2 * gc.get_threshold()[0])
    assert collect_due() >= 0
    assert _Cycle.finalized_on == ["MainThread"] * 50


def test_nothing_is_collected_before_a_collection_is_due() -> None:
    gc.collect()
    _Cycle()
    assert collect_due() == -1
    assert _Cycle.finalized_on == []


def test_the_older_generations_follow_the_young_ones() -> None:
    young_max, middle_max, _ = gc.get_threshold()
    seen = set()
    for _ in range(middle_max + 1):
        _kept.append([[] for _ in range(young_max + 10)])
        seen.add(collect_due())
    assert {0, 1} <= seen


async def test_the_loop_task_collects_what_a_worker_left() -> None:
    task = asyncio.create_task(collect_garbage(period_s=0.01))
    try:
        await asyncio.to_thread(_litter_in_a_worker, 20, 2 * gc.get_threshold()[0])
        for _ in range(200):
            if len(_Cycle.finalized_on) == 20:
                break
            await asyncio.sleep(0.01)
    finally:
        task.cancel()
    assert _Cycle.finalized_on == ["MainThread"] * 20
