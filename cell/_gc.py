"""The garbage collector runs on the event loop's thread, never on another thread.

pycapnp aborts the whole process when a Cap'n Proto object is finalized off the thread of its
event loop, and CPython runs a collection on whichever thread happens to allocate when the
counts cross their thresholds: a thread-pool worker (`asyncio.to_thread`), a log writer,
canopen's notifier, python-can's reader. Seen in CI ("Fatal Python error: Aborted ...
Garbage-collecting" in a worker thread). So a process that holds capabilities turns automatic
collection off and collects from a task on its loop instead, by the same generational
thresholds; reference counting still frees everything that is not in a cycle, at once.
"""

from __future__ import annotations

import asyncio
import gc

# How often the loop looks whether a collection is due: the counts move with allocations, and
# a tenth of a second of cyclic garbage is small.
CHECK_PERIOD_S = 0.1


def collect_on_the_loop_only() -> None:
    """Turn automatic collection off for this process (idempotent); run `collect_garbage`."""
    gc.disable()


def collect_due() -> int:
    """Run the collection CPython would have run by now, if any; the generation, -1 for none.

    `gc.get_count()` keeps counting while automatic collection is off: allocations since the
    last young collection, young collections since the last middle one, middle since old."""
    young, middle, old = gc.get_count()
    young_max, middle_max, old_max = gc.get_threshold()
    if young_max == 0 or young < young_max:
        return -1
    generation = 0
    if middle >= middle_max:
        generation = 2 if old >= old_max else 1
    gc.collect(generation)
    return generation


async def collect_garbage(period_s: float = CHECK_PERIOD_S) -> None:
    """For ever: collect on this loop's thread whenever a collection is due."""
    collect_on_the_loop_only()
    while True:
        await asyncio.sleep(period_s)
        collect_due()
