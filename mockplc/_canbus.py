"""The mock's CAN side: its virtual bus, the two simulated drives, the journal, socketcand.

`MockPlc` holds one `CanFace`; the face starts the drives on a virtual channel of its own (so
two mocks in one process never share a bus), serves the bus by socketcand when a port is
configured, and tells the cell what its drives' ready and fault contacts would say.
"""

from __future__ import annotations

import asyncio
import itertools
import os
from collections.abc import Iterable
from dataclasses import replace

from mockplc._canjournal import CAN_JOURNAL_CAPACITY, CanJournal, CanJournalEntry
from mockplc._celltypes import DriveReadiness
from mockplc._drive402 import State402
from mockplc._drives import DRIVES, DriveFaults, DriveSnapshot, SimulatedDrive
from mockplc._faults import ActiveFault
from mockplc._faulttypes import FaultKind
from mockplc._socketcand import SocketcandServer, SocketcandStatistics

_channels = itertools.count(1)


class CanFace:
    """The simulated drives on the mock's own bus, and the socketcand endpoint to it."""

    def __init__(
        self,
        *,
        host: str,
        port: int | None,
        bus_name: str,
        journal_capacity: int = CAN_JOURNAL_CAPACITY,
    ) -> None:
        self._channel = f"mockplc-{os.getpid()}-{next(_channels)}"
        self._journal = CanJournal(journal_capacity)
        self._drives = {
            spec.name: SimulatedDrive(spec, self._channel, self._journal) for spec in DRIVES
        }
        self._server = (
            None if port is None else SocketcandServer(host, port, bus_name, self._channel)
        )

    @property
    def address(self) -> tuple[str, int] | None:
        """The socketcand endpoint (host, bound port); None when not served."""
        return None if self._server is None else self._server.address

    @property
    def bus_name(self) -> str | None:
        """The bus name socketcand clients open; None when not served."""
        return None if self._server is None else self._server.bus_name

    @property
    def journal(self) -> CanJournal:
        """Every frame the drives received, addressed to them."""
        return self._journal

    async def start(self) -> None:
        """Power the drives on and open the socketcand endpoint."""
        if self._server is not None:
            await self._server.start()
        for drive in self._drives.values():
            drive.start()

    async def aclose(self) -> None:
        """Stop serving and power the drives off; safe to call twice."""
        if self._server is not None:
            await self._server.aclose()
        # Leaving the bus joins canopen's notifier thread: off the event loop.
        await asyncio.gather(*(asyncio.to_thread(drive.close) for drive in self._drives.values()))

    def snapshots(self) -> tuple[DriveSnapshot, ...]:
        """Every drive's state now, conveyor first."""
        return tuple(drive.snapshot() for drive in self._drives.values())

    def journal_since(self, index: int) -> tuple[CanJournalEntry, ...]:
        """The CAN journal's entries above `index`."""
        return self._journal.since(index)

    def statistics(self) -> SocketcandStatistics | None:
        """The socketcand server's counters; None when not served."""
        return None if self._server is None else self._server.statistics()

    def readiness(self) -> tuple[DriveReadiness, DriveReadiness]:
        """What the PLC reads of (conveyor, gripper): enabled, not enabled, or fault."""
        return _readiness(self._drives["conveyor"]), _readiness(self._drives["gripper"])

    def follow_cell(self, conveyor_running: bool) -> None:
        """Whether the cell runs the conveyor now; its drive's velocity follows."""
        self._drives["conveyor"].follow_cell(conveyor_running)

    def apply_faults(self, active: Iterable[ActiveFault]) -> None:
        """Put the drive faults among `active` in force, and lift those that are not."""
        wanted = {name: DriveFaults() for name in self._drives}
        for fault in active:
            name = str(fault.args.get("drive", ""))
            if name not in wanted:
                continue
            current = wanted[name]
            if fault.kind is FaultKind.DRIVE_EMCY:
                current = replace(current, emcy_code=int(fault.args["code"]))
            elif fault.kind is FaultKind.DRIVE_FAULT:
                current = replace(current, silent_fault=True)
            elif fault.kind is FaultKind.DRIVE_HEARTBEAT_LOSS:
                current = replace(current, heartbeat_lost=True)
            elif fault.kind is FaultKind.DRIVE_MISSING:
                current = replace(current, missing=True)
            wanted[name] = current
        for name, faults in wanted.items():
            self._drives[name].set_faults(faults)


def _readiness(drive: SimulatedDrive) -> DriveReadiness:
    missing, state = drive.condition()
    if missing or state in (State402.FAULT, State402.FAULT_REACTION_ACTIVE):
        return DriveReadiness.FAULT
    if state is State402.OPERATION_ENABLED:
        return DriveReadiness.ENABLED
    return DriveReadiness.NOT_ENABLED
