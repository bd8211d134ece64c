"""The simulated CANopen drives: canopen `LocalNode`s from the mock's own EDS, one CiA 402 each.

Each drive sits on the mock's python-can `virtual` bus through a canopen network of its own,
whose `notify` is the one door every received frame passes: it is journalled there, and
dropped there when the drive is unplugged or its NMT state does not take it. NMT, the heartbeat
producer and the cyclic TPDO are the drive's own (canopen's `NmtSlave` neither reboots on a
reset command nor can be kept from beating); SDO is canopen's `SdoServer`.

canopen calls in on its notifier thread, the mock's event loop calls in to inject faults and
read state: everything that touches a drive holds its lock, and nothing here touches asyncio.
"""

from __future__ import annotations

import enum
import functools
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import can
import canopen
from canopen.network import PeriodicMessageTask
from canopen.objectdictionary import ObjectDictionary, ODVariable

from mockplc._canjournal import CanJournal, FrameKind, decode_frame
from mockplc._drive402 import CONTROLWORD_FAULT_RESET, DriveStateMachine, State402

_log = logging.getLogger("mockplc.drives")

EDS_PATH = Path(__file__).resolve().parent / "eds" / "sim-drive-402.eds"
# How often canopen's notifier thread wakes to see whether it should stop.
_NOTIFIER_CYCLE_S = 0.01


class NmtState(enum.IntEnum):
    """The NMT states a drive can be in, by the value its heartbeat carries."""

    INITIALISING = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


_NMT_NAMES = {
    NmtState.INITIALISING: "INITIALISING",
    NmtState.STOPPED: "STOPPED",
    NmtState.OPERATIONAL: "OPERATIONAL",
    NmtState.PRE_OPERATIONAL: "PRE-OPERATIONAL",
}
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMM = (
    0x01,
    0x02,
    0x80,
    0x81,
    0x82,
)


@dataclass(frozen=True, slots=True)
class DriveSpec:
    """One simulated drive: its name in faults and docs, node id, device name and serial."""

    name: str
    node_id: int
    device_name: str
    serial_number: int
    doc: str


DRIVES: tuple[DriveSpec, ...] = (
    DriveSpec("conveyor", 2, "SIM-CONVEYOR", 0x5C0002, "infeed conveyor drive (velocity mode)"),
    DriveSpec("gripper", 3, "SIM-GRIPPER", 0x5C0003, "electric gripper drive"),
)
DRIVE_NAMES: tuple[str, ...] = tuple(spec.name for spec in DRIVES)


@dataclass(frozen=True, slots=True)
class DriveFaults:
    """The mock's faults in force on one drive."""

    # drive-emcy: the error code (0: none).
    emcy_code: int = 0
    # drive-fault: FAULT by statusword only, no EMCY.
    silent_fault: bool = False
    heartbeat_lost: bool = False
    missing: bool = False


@dataclass(frozen=True, slots=True)
class DriveSnapshot:
    """What a drive is doing now, as the `drives` control op reports it."""

    name: str
    node_id: int
    nmt_state: NmtState
    state: State402
    statusword: int
    heartbeat: bool
    missing: bool
    emcy_code: int
    error_register: int
    fault_present: bool
    velocity_actual: int
    target_velocity: int

    def to_json(self) -> dict[str, object]:
        """The snapshot as JSON."""
        return {
            "name": self.name,
            "node": self.node_id,
            "nmt_state": _NMT_NAMES[self.nmt_state],
            "state": self.state.value,
            "statusword": self.statusword,
            "heartbeat": self.heartbeat,
            "missing": self.missing,
            "emcy_code": self.emcy_code,
            "error_register": self.error_register,
            "fault_present": self.fault_present,
            "velocity_actual": self.velocity_actual,
            "target_velocity": self.target_velocity,
        }


@functools.cache
def object_dictionary(node_id: int) -> ObjectDictionary:
    """The drives' object dictionary for one node id, read from the EDS once per process.

    Shared by every drive with that node id (a mock per test in one process): a `LocalNode`
    keeps its values in its own data store and only reads the dictionary's definitions.
    """
    return canopen.import_od(str(EDS_PATH), node_id)


def error_register_for(code: int) -> int:
    """The error register (0x1001) an EMCY code sets, by the code's class (CiA 301 7.5.2.2)."""
    register = 0x01  # generic error, set with any error
    if code & 0xF000 == 0x2000:
        register |= 0x02  # current
    elif code & 0xF000 == 0x3000:
        register |= 0x04  # voltage
    elif code & 0xF000 == 0x4000:
        register |= 0x08  # temperature
    elif code & 0xFF00 == 0x8100:
        register |= 0x10  # communication
    elif code & 0xFF00 == 0xFF00:
        register |= 0x80  # manufacturer specific
    return register


class _DriveNetwork(canopen.Network):
    """A canopen network whose every received frame first passes the drive's gate."""

    def __init__(self, bus: can.BusABC, gate: Callable[[int, bytes, float], bool]) -> None:
        super().__init__(bus)
        self.NOTIFIER_CYCLE = _NOTIFIER_CYCLE_S
        self._gate = gate

    def notify(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._gate(can_id, bytes(data), timestamp):
            super().notify(can_id, data, timestamp)


class SimulatedDrive:
    """One CiA 402 drive on the mock's virtual CAN bus."""

    def __init__(self, spec: DriveSpec, channel: str, journal: CanJournal) -> None:
        self.spec = spec
        self._journal = journal
        self._lock = threading.RLock()
        self._machine = DriveStateMachine()
        self._faults = DriveFaults()
        self._nmt = NmtState.INITIALISING
        self._heartbeat_task: PeriodicMessageTask | None = None
        self._heartbeat_period_ms = 0
        self._tpdo_running = False
        self._emcy_sent = False
        self._cell_moving = False
        self._closed = False
        self._node = canopen.LocalNode(spec.node_id, object_dictionary(spec.node_id))
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self._network = _DriveNetwork(bus, self._receive)
        self._network.add_node(self._node)
        # The drive runs NMT itself (see the module docstring): canopen's NmtSlave stays idle.
        # Its write hook would restart the heartbeat on any SDO write of 0x1017, even while
        # drive-heartbeat-loss holds it off; LocalNode offers no way to remove it but its list.
        self._network.unsubscribe(0, self._node.nmt.on_command)
        self._node._write_callbacks.remove(self._node.nmt.on_write)
        # canopen 2.4.1 leaves these three unannotated.
        self._node.add_write_callback(self._on_sdo_write)  # type: ignore[no-untyped-call]
        self._node.tpdo.read(from_od=True)  # type: ignore[no-untyped-call]
        self._node.rpdo.read(from_od=True)  # type: ignore[no-untyped-call]
        self._node.rpdo[1].add_callback(self._on_rpdo)

    # -- life --------------------------------------------------------------------------------

    def start(self) -> None:
        """Connect to the bus and power on: boot-up frame, pre-operational, heartbeats."""
        self._network.connect()
        with self._lock:
            self._power_on()

    def close(self) -> None:
        """Stop every periodic frame and leave the bus; safe to call twice."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._stop_heartbeat()
            self._stop_tpdo()
        self._network.disconnect()

    # -- what the mock reads and sets --------------------------------------------------------

    def snapshot(self) -> DriveSnapshot:
        """The drive's state now."""
        with self._lock:
            return DriveSnapshot(
                name=self.spec.name,
                node_id=self.spec.node_id,
                nmt_state=self._nmt,
                state=self._machine.state,
                statusword=self._machine.statusword,
                heartbeat=self._heartbeat_task is not None,
                missing=self._faults.missing,
                emcy_code=self._faults.emcy_code,
                error_register=self._get(0x1001),
                fault_present=self._machine.fault_present,
                velocity_actual=self._get(0x606C),
                target_velocity=self._get(0x60FF),
            )

    def condition(self) -> tuple[bool, State402]:
        """Whether the drive is missing, and its CiA 402 state: what the cell reads each scan."""
        with self._lock:
            return self._faults.missing, self._machine.state

    def follow_cell(self, moving: bool) -> None:
        """The cell drives the motor now (or not): velocity actual follows the target or 0."""
        with self._lock:
            self._cell_moving = moving
            self._update_motion()

    def set_faults(self, faults: DriveFaults) -> None:
        """Put the mock's faults for this drive in force (edges act, levels hold)."""
        with self._lock:
            old, self._faults = self._faults, faults
            if faults.missing and not old.missing:
                _log.info("drive unplugged", extra={"fields": {"drive": self.spec.name}})
                self._stop_heartbeat()
                self._stop_tpdo()
                self._nmt = NmtState.INITIALISING
            if faults.emcy_code and faults.emcy_code != old.emcy_code:
                self._raise_emcy(faults.emcy_code)
            if faults.silent_fault and not old.silent_fault:
                self._machine.fault()
            if not (faults.emcy_code or faults.silent_fault):
                self._machine.fault_gone()
            if old.missing and not faults.missing:
                _log.info("drive plugged in again", extra={"fields": {"drive": self.spec.name}})
                self._power_on()
            self._sync_heartbeat()
            self._publish()

    # -- NMT, heartbeat, PDO -----------------------------------------------------------------

    def _power_on(self) -> None:
        """Power-on or an NMT reset: defaults, boot-up frame, pre-operational (CiA 301 7.3.2)."""
        self._stop_tpdo()
        self._stop_heartbeat()
        self._node.data_store.clear()
        self._set(0x1008, self.spec.device_name)
        self._set(0x1018, self.spec.serial_number, 4)
        self._machine.boot()
        self._emcy_sent = False
        self._nmt = NmtState.INITIALISING
        if self._faults.missing:
            return
        self._send(0x700 + self.spec.node_id, b"\x00")
        self._nmt = NmtState.PRE_OPERATIONAL
        if self._faults.emcy_code:
            self._raise_emcy(self._faults.emcy_code)  # found again by the drive's self-test
        elif self._faults.silent_fault:
            self._machine.fault()
        self._sync_heartbeat()
        self._publish()

    def _on_nmt(self, command: int) -> None:
        if command in (NMT_RESET_NODE, NMT_RESET_COMM):
            self._power_on()
            return
        new = {
            NMT_START: NmtState.OPERATIONAL,
            NMT_STOP: NmtState.STOPPED,
            NMT_PRE_OPERATIONAL: NmtState.PRE_OPERATIONAL,
        }.get(command)
        if new is None:
            return
        self._nmt = new
        self._sync_heartbeat()
        self._publish()

    def _sync_heartbeat(self) -> None:
        period_ms = self._get(0x1017)
        wanted = not (self._faults.missing or self._faults.heartbeat_lost) and period_ms > 0
        if not wanted or self._nmt is NmtState.INITIALISING:
            self._stop_heartbeat()
            return
        if self._heartbeat_task is not None and period_ms == self._heartbeat_period_ms:
            self._heartbeat_task.update(bytes([self._nmt]))
            return
        self._stop_heartbeat()
        self._heartbeat_period_ms = period_ms
        self._heartbeat_task = self._network.send_periodic(
            0x700 + self.spec.node_id, bytes([self._nmt]), period_ms / 1000
        )

    def _stop_heartbeat(self) -> None:
        if self._heartbeat_task is not None:
            self._heartbeat_task.stop()  # type: ignore[no-untyped-call]
            self._heartbeat_task = None

    def _stop_tpdo(self) -> None:
        if self._tpdo_running:
            self._node.tpdo[1].stop()
            self._tpdo_running = False

    def _publish(self) -> None:
        """Statusword and the values it depends on into the OD and TPDO1 (sent on change)."""
        statusword = self._machine.statusword
        changed = statusword != self._get(0x6041)
        self._set(0x6041, statusword)
        self._set(0x6061, self._get(0x6060))
        self._update_motion(publish=False)
        tpdo = self._node.tpdo[1]
        tpdo["Statusword"].raw = statusword
        tpdo["Modes of operation display"].raw = self._get(0x6061)
        tpdo["Velocity actual value"].raw = self._get(0x606C)
        if self._nmt is not NmtState.OPERATIONAL or self._faults.missing:
            self._stop_tpdo()
            return
        if not self._tpdo_running:
            # Transmission type 255 with its event timer (0x1800:5): cyclic, as real drives
            # are (an event-only TPDO confuses canopen's BaseNode402), and sent on change.
            tpdo.start(max(1, self._get(0x1800, 5)) / 1000)
            self._tpdo_running = True
            return
        tpdo.update()
        if changed:
            tpdo.transmit()

    def _update_motion(self, *, publish: bool = True) -> None:
        moving = self._cell_moving and self._machine.state is State402.OPERATION_ENABLED
        velocity = self._get(0x60FF) if moving else 0
        if velocity != self._get(0x606C):
            self._set(0x606C, velocity)
            if publish:
                self._publish()

    # -- faults ------------------------------------------------------------------------------

    def _raise_emcy(self, code: int) -> None:
        register = error_register_for(code)
        self._machine.fault()
        self._set(0x603F, code)
        self._set(0x1001, register)
        # The pre-defined error field keeps the newest error at sub-index 1 (CiA 301 7.5.2.3).
        count = min(self._get(0x1003, 0) + 1, 4)
        for sub in range(count, 1, -1):
            self._set(0x1003, self._get(0x1003, sub - 1), sub)
        self._set(0x1003, code, 1)
        self._set(0x1003, count, 0)
        if self._nmt in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            self._node.emcy.send(code, register, b"\x00" * 5)
            self._emcy_sent = True

    def _fault_reset_done(self) -> None:
        self._set(0x603F, 0)
        self._set(0x1001, 0)
        if self._emcy_sent and self._nmt in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            self._node.emcy.reset()  # "error reset / no error" (code 0x0000)
        self._emcy_sent = False

    def _controlword(self, word: int) -> None:
        before = self._machine.state
        after = self._machine.controlword(word)
        if before is State402.FAULT and after is not State402.FAULT:
            self._fault_reset_done()
        elif before is State402.FAULT and word & CONTROLWORD_FAULT_RESET:
            _log.info(
                "fault reset refused, fault still present",
                extra={"fields": {"drive": self.spec.name}},
            )
        self._set(0x6040, word)
        self._publish()

    # -- canopen callbacks (notifier thread) ---------------------------------------------------

    def _receive(self, cob_id: int, data: bytes, timestamp: float) -> bool:
        """The gate: journal a frame addressed to this drive, say whether canopen gets it."""
        record = decode_frame(cob_id, data, self.spec.node_id, self.spec.name)
        if record is None:
            return False
        with self._lock:
            dropped = ""
            if self._faults.missing or self._closed:
                dropped = "missing"
            elif record.kind is FrameKind.SDO and self._nmt is NmtState.STOPPED:
                dropped = "nmt-stopped"  # SDO is not served in STOPPED (CiA 301 7.3.2.2)
            elif record.kind is FrameKind.RPDO and self._nmt is not NmtState.OPERATIONAL:
                dropped = "not-operational"
            if dropped:
                self._journal.record(replace(record, dropped=dropped), timestamp)
                return False
            self._journal.record(record, timestamp)
            if record.kind is FrameKind.NMT and record.nmt_command is not None:
                self._on_nmt(record.nmt_command)
                return False
            return record.kind in (FrameKind.SDO, FrameKind.RPDO)

    def _on_rpdo(self, pdo: object) -> None:
        with self._lock:
            self._controlword(int(self._node.rpdo[1]["Controlword"].raw))

    def _on_sdo_write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        value = od.decode_raw(data)
        with self._lock:
            if index == 0x6040:
                self._controlword(int(value))
            elif index == 0x1017:
                self._set(0x1017, int(value))
                self._sync_heartbeat()
            elif index in (0x6060, 0x60FF):
                self._set(index, int(value))
                self._publish()

    # -- object dictionary -------------------------------------------------------------------

    def _variable(self, index: int, subindex: int) -> ODVariable:
        entry = self._node.object_dictionary[index]
        return entry if isinstance(entry, ODVariable) else entry[subindex]

    def _get(self, index: int, subindex: int = 0) -> int:
        raw = self._node.get_data(index, subindex)
        return int(self._variable(index, subindex).decode_raw(raw))

    def _set(self, index: int, value: int | str, subindex: int = 0) -> None:
        encoded = self._variable(index, subindex).encode_raw(value)
        self._node.data_store.setdefault(index, {})[subindex] = encoded

    def _send(self, cob_id: int, data: bytes) -> None:
        self._network.send_message(cob_id, data)
