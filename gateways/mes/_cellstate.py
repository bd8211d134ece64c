"""The cell's state in the address space, written from the cell status and safety feeds.

MachineryItemState, MachineryOperationMode and the supervisor object's variables follow every
change of either feed at once, and the PLC data age is written at least every `CELL_REFRESH_S`
even when nothing else changes.
"""

from __future__ import annotations

import asyncio
import dataclasses
from typing import TYPE_CHECKING, Any

from asyncua import Node, ua

from cell import CellMode, CellStatus, Clock, Feed, RobotMode, SafetySnapshot
from gateways.mes._addressspace import MesNodes

# The vendor object's data age is written at least this often when nothing else changes.
CELL_REFRESH_S = 1.0


class _CellStateWriter:
    """The cell-state loop of `MesServer`."""

    if TYPE_CHECKING:
        # What the writer uses of `MesServer`.
        _clock: Clock

        @property
        def nodes(self) -> MesNodes: ...

    async def follow_cell(self, status: Feed[CellStatus], safety: Feed[SafetySnapshot]) -> None:
        """Keep MachineryItemState, MachineryOperationMode and the vendor object current: at
        once on every change of either feed, and the data age at least once a second."""
        changed = asyncio.Event()

        async def watch(feed: Feed[Any]) -> None:
            async for _ in feed.follow():
                changed.set()

        shown: tuple[CellStatus, SafetySnapshot] | None = None
        last_write_ns = 0
        async with asyncio.TaskGroup() as group:
            group.create_task(watch(status))
            group.create_task(watch(safety))
            while True:
                changed.clear()
                # A newer check of the same snapshot is not news; the age is refreshed below.
                now = (status.latest, _content(safety.latest))
                stale_s = (self._clock.monotonic_ns() - last_write_ns) / 1e9
                if now != shown or stale_s >= CELL_REFRESH_S:
                    await self.show_cell(status.latest, safety.latest)
                    shown, last_write_ns = now, self._clock.monotonic_ns()
                waiter = asyncio.ensure_future(changed.wait())
                timer = asyncio.ensure_future(self._clock.sleep(CELL_REFRESH_S))
                try:
                    await asyncio.wait({waiter, timer}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    waiter.cancel()
                    timer.cancel()

    async def show_cell(self, status: CellStatus, safety: SafetySnapshot) -> None:
        """Write one reading of the cell's status and safety."""
        nodes = self.nodes
        item_state = item_state_of(status, safety)
        await nodes.item_state.show(item_state)
        await nodes.operation_mode.show(operation_mode_of(safety.mode))
        vendor = nodes.supervisor_nodes
        # The live age of the PLC data: what the snapshot said, plus the time since it was said.
        age_ms = safety.age_ms_at(self._clock.monotonic_ns())
        writes: list[tuple[Node, ua.Variant]] = [
            (vendor.cell_state, ua.Variant(item_state, ua.VariantType.String)),
            (vendor.robot_mode, ua.Variant(status.robot_mode.value, ua.VariantType.String)),
            (
                vendor.active_program,
                ua.Variant(min(max(status.active_program, 0), 0xFFFF), ua.VariantType.UInt16),
            ),
            (vendor.safety_ok, ua.Variant(safety.ok, ua.VariantType.Boolean)),
            (
                vendor.safety_reasons,
                ua.Variant([r.text for r in safety.reasons], ua.VariantType.String),
            ),
            (vendor.safety_stop_cause, ua.Variant(safety.stop_cause.value, ua.VariantType.String)),
            (vendor.safety_mode, ua.Variant(safety.mode.value, ua.VariantType.String)),
            (vendor.plc_link_up, ua.Variant(status.link_up, ua.VariantType.Boolean)),
            (
                vendor.plc_data_age_ms,
                ua.Variant(min(max(age_ms, 0), 0xFFFF_FFFF), ua.VariantType.UInt32),
            ),
        ]
        for node, value in writes:
            await node.write_value(value)


def _content(safety: SafetySnapshot) -> SafetySnapshot:
    """The snapshot without when it was checked: what a change of it means."""
    return dataclasses.replace(safety, checked_at_mono_ns=0, age_ms=0, taken_at_ns=0)


def item_state_of(status: CellStatus, safety: SafetySnapshot) -> str:
    """MachineryItemState (OPC 40001-1): NotAvailable, OutOfService, NotExecuting, Executing."""
    if not status.link_up or status.robot_mode is RobotMode.DISCONNECTED:
        return "NotAvailable"
    if status.faulted or not safety.ok or status.robot_mode is RobotMode.FAULT:
        return "OutOfService"
    if status.program_running and not status.program_paused:
        return "Executing"
    return "NotExecuting"


def operation_mode_of(mode: CellMode) -> str:
    """MachineryOperationMode: automatic is Processing, the manual modes are Setup."""
    return {
        CellMode.AUTO: "Processing",
        CellMode.T1: "Setup",
        CellMode.T2: "Setup",
        CellMode.UNKNOWN: "None",
    }[mode]
