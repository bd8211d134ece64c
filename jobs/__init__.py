"""The jobs service: ISA-95 job orders, their store and the sequencer that runs them."""

from jobs._book import BookStatistics, FollowerTooSlow, JobBook
from jobs._control import JobOrderControl
from jobs._count_keeper import CountStatistics
from jobs._machine import CELL_TABLE, ENTRY, TABLE, CellMove, Move, plan
from jobs._model import InterruptCause, JobRecord, order_problems, validate_order
from jobs._sequencer import Sequencer, SequencerStatistics
from jobs._service import build, store_path
from jobs._store import JobStore, JobStoreError, StoreStatistics

__all__ = [
    "CELL_TABLE",
    "ENTRY",
    "TABLE",
    "BookStatistics",
    "CellMove",
    "CountStatistics",
    "FollowerTooSlow",
    "InterruptCause",
    "JobBook",
    "JobOrderControl",
    "JobRecord",
    "JobStore",
    "JobStoreError",
    "Move",
    "Sequencer",
    "SequencerStatistics",
    "StoreStatistics",
    "build",
    "order_problems",
    "plan",
    "store_path",
    "validate_order",
]
