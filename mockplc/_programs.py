"""The robot programs the simulated cell knows: how long a cycle takes and what it yields.

`python -m mockplc docs` prints this table for docs/mockplc.md.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ProgramSpec:
    """One robot program: how long a cycle takes and what it yields."""

    number: int
    name: str
    cycle_time_ms: int
    parts_per_cycle: int
    reject_rate: float
    doc: str


PROGRAMS: tuple[ProgramSpec, ...] = (
    ProgramSpec(1, "pick-and-place", 1000, 1, 0.05, "infeed conveyor to fixture"),
    ProgramSpec(2, "palletize", 2000, 4, 0.02, "four parts onto a pallet layer"),
    ProgramSpec(3, "machine-tend", 3000, 1, 0.10, "load and unload a machine"),
    ProgramSpec(4, "inspect", 1500, 2, 0.20, "vision check of two parts, rejects to the chute"),
    ProgramSpec(5, "deburr", 5000, 1, 0.08, "deburring path on one part"),
    ProgramSpec(6, "long-weld", 30000, 1, 0.0, "one long seam, 30 s"),
)
