"""The alarms service: ISA-18.2 alarm engine, journal and KPIs."""

from alarms._actions import may_act
from alarms._definitions import DEFINITIONS, AlarmDefinition, AlarmInputs, apply_overrides
from alarms._drivedefs import definitions_for, drive_definitions, emcy_priority
from alarms._engine import AlarmEngine, EngineSettings
from alarms._journal import AlarmJournal, JournalStatistics, journal_path, open_journal
from alarms._kpis import compute_kpis
from alarms._service import AlarmService, build
from alarms._snapshots import PointSnapshot, ShelveSnapshot

__all__ = [
    "DEFINITIONS",
    "AlarmDefinition",
    "AlarmEngine",
    "AlarmInputs",
    "AlarmJournal",
    "AlarmService",
    "EngineSettings",
    "JournalStatistics",
    "PointSnapshot",
    "ShelveSnapshot",
    "apply_overrides",
    "build",
    "compute_kpis",
    "definitions_for",
    "drive_definitions",
    "emcy_priority",
    "journal_path",
    "may_act",
    "open_journal",
]
