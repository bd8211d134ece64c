"""The jobs service: ISA-95 job orders, their store and the sequencer that runs them."""

from jobs._book import BookStatistics, JobBook
from jobs._book_followers import FollowerTooSlow
from jobs._control import JobOrderControl
from jobs._count_keeper import CountStatistics
from jobs._machine import CELL_TABLE, ENTRY, TABLE, CellMove, Move, plan
from jobs._model import InterruptCause, JobRecord, order_problems, validate_order
from jobs._sequencer import Sequencer, SequencerStatistics
from jobs._service import build, store_path
from jobs._store import JobStore, StoreStatistics
from jobs._store_schema import JobStoreError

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
