"""The simulated drives as a CANopen master sees them: python-can's socketcand interface and
canopen's RemoteNode/BaseNode402 against a served mock, with its drive faults.

One served mock and one CAN connection for the module; each test starts from cleared faults
and drives freshly reset by NMT.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TypeVar

import canopen
import pytest
from canopen.emcy import EmcyError
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from pymodbus.client import ModbusTcpClient

from mockplc import EDS_PATH, ConveyorState, GripperState, Reg
from tests.mockplc.conftest import ServedCanMock

pytestmark = pytest.mark.timeout(90)
T = TypeVar("T")
SOD, RTSO, SO, OE, FAULT = 0x0250, 0x0231, 0x0233, 0x0237, 0x0218


def eventually(probe: Callable[[], T | None], timeout_s: float = 3.0, what: str = "") -> T:
    deadline = time.monotonic() + timeout_s
    while True:
        value = probe()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}; last {value!r}"
        time.sleep(0.01)


@dataclass
class Heard:
    """What the master heard from one node, from canopen's notifier thread."""

    heartbeats: list[tuple[float, int]] = field(default_factory=list)
    emcys: list[EmcyError] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def states_since(self, t_s: float) -> list[int]:
        with self.lock:
            return [state for at, state in self.heartbeats if at >= t_s]

    def emcy_codes(self) -> list[int]:
        with self.lock:
            return [emcy.code for emcy in self.emcys]


@dataclass
class Master:
    """The supervisor side: one canopen network over socketcand and a node per drive."""

    network: canopen.Network
    nodes: dict[str, canopen.BaseNode402]
    heard: dict[str, Heard]
    mock: ServedCanMock
    modbus: ModbusTcpClient

    def register(self, reg: Reg) -> int:
        reply = self.modbus.read_holding_registers(int(reg), count=1, device_id=1)
        assert not reply.isError(), reply
        return int(reply.registers[0])


@pytest.fixture(scope="module")
def master_net(can_mock: ServedCanMock) -> Iterator[Master]:
    network = canopen.Network()
    network.connect(
        interface="socketcand",
        channel=can_mock.can_bus,
        host=can_mock.can_host,
        port=can_mock.can_port,
    )
    nodes, heard = {}, {}
    for name, node_id in (("conveyor", 2), ("gripper", 3)):
        node = canopen.BaseNode402(node_id, canopen.import_od(str(EDS_PATH), node_id))
        network.add_node(node)
        node.sdo.MAX_RETRIES = 1  # 0 would loop forever on a missing node
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)
        seen = Heard()

        def on_heartbeat(state: int, seen: Heard = seen) -> None:
            with seen.lock:
                seen.heartbeats.append((time.monotonic(), state))

        def on_emcy(emcy: EmcyError, seen: Heard = seen) -> None:
            with seen.lock:
                seen.emcys.append(emcy)

        node.nmt.add_heartbeat_callback(on_heartbeat)
        node.emcy.add_callback(on_emcy)
        nodes[name], heard[name] = node, seen
    modbus = ModbusTcpClient(can_mock.control.host, port=can_mock.control.port, timeout=1)
    assert modbus.connect()  # type: ignore[no-untyped-call]
    try:
        yield Master(network, nodes, heard, can_mock, modbus)
    finally:
        modbus.close()  # type: ignore[no-untyped-call]
        network.disconnect()


@pytest.fixture
def master(master_net: Master) -> Master:
    """The master with both drives reset (booted, pre-operational, switch on disabled)."""
    master_net.mock.control.clear(everything=True)
    master_net.mock.control.inject("mode", mode="t1")  # aborts a program a test left running
    master_net.mock.control.clear("mode")
    t_s = time.monotonic()
    master_net.network.nmt.send_command(0x81)
    for name in ("conveyor", "gripper"):
        heard = master_net.heard[name]
        eventually(lambda h=heard: 127 in h.states_since(t_s), what=f"{name} boot")
        with heard.lock:
            heard.emcys.clear()
    return master_net


def sdo_walk(node: canopen.BaseNode402, *steps: tuple[int, int]) -> None:
    for controlword, statusword in steps:
        node.sdo[0x6040].raw = controlword
        assert node.sdo[0x6041].raw == statusword, hex(controlword)


def test_sdo_uploads_identify_each_drive(master: Master) -> None:
    conveyor, gripper = master.nodes["conveyor"], master.nodes["gripper"]
    assert conveyor.sdo[0x1000].raw == 0x00020192  # CiA 402 drive
    assert conveyor.sdo[0x1008].raw == "SIM-CONVEYOR"  # longer than 4 bytes: segmented
    assert gripper.sdo[0x1008].raw == "SIM-GRIPPER"
    identity = [conveyor.sdo[0x1018][sub].raw for sub in range(5)]
    assert identity == [4, 0, 0x402, 0x00010000, 0x5C0002]
    assert gripper.sdo[0x1018][4].raw == 0x5C0003
    assert gripper.sdo[0x1017].raw == 100
    with pytest.raises(SdoAbortedError) as read_only:
        gripper.sdo[0x6041].raw = 0
    assert read_only.value.code == 0x06010002
    with pytest.raises(SdoAbortedError) as missing:
        gripper.sdo.upload(0x2000, 0)
    assert missing.value.code == 0x06020000


def test_the_journal_records_what_each_drive_received(master: Master) -> None:
    control = master.mock.control
    since = control.can_journal_next()
    sdo_walk(master.nodes["gripper"], (0x06, RTSO), (0x07, SO), (0x0F, OE))
    entries = control.can_journal(since)
    assert {entry["node"] for entry in entries} == {3}  # nothing for the conveyor
    writes = [e for e in entries if e["kind"] == "sdo" and e["write"]]
    assert [(e["od_index"], e["od_subindex"], e["value"]) for e in writes] == [
        (0x6040, 0, 0x06),
        (0x6040, 0, 0x07),
        (0x6040, 0, 0x0F),
    ]
    reads = [e for e in entries if e["kind"] == "sdo" and e["sdo_command"] == "upload"]
    assert [e["od_index"] for e in reads] == [0x6041] * 3
    assert all(e["drive"] == "gripper" and e["cob_id"] == 0x603 for e in entries)
    since = control.can_journal_next()
    master.network.nmt.send_command(0x80)  # every node: one entry per drive

    def both() -> list[dict[str, object]] | None:
        entries = control.can_journal(since)
        return entries if len(entries) >= 2 else None

    nmt = eventually(both, what="an NMT entry for each drive")
    assert sorted((e["drive"], e["kind"], e["nmt_command"]) for e in nmt) == [
        ("conveyor", "nmt", 0x80),
        ("gripper", "nmt", 0x80),
    ]


def test_base_node_402_walks_to_operation_enabled_by_rpdo(master: Master) -> None:
    conveyor = master.nodes["conveyor"]
    since = master.mock.control.can_journal_next()
    conveyor.nmt.state = "OPERATIONAL"
    eventually(lambda: 5 in master.heard["conveyor"].states_since(time.monotonic() - 0.15))
    conveyor.setup_402_state_machine(read_pdos=False)
    conveyor.tpdo[1].wait_for_reception(1.0)
    conveyor.state = "OPERATION ENABLED"
    assert conveyor.state == "OPERATION ENABLED" and conveyor.statusword == OE
    rpdos = [e for e in master.mock.control.can_journal(since) if e["kind"] == "rpdo"]
    assert [e["controlword"] for e in rpdos][-3:] == [0x06, 0x07, 0x0F]
    assert master.mock.control.drives()["conveyor"]["state"] == "OPERATION ENABLED"


def test_an_rpdo_outside_operational_is_journalled_and_ignored(master: Master) -> None:
    since = master.mock.control.can_journal_next()
    master.network.send_message(0x203, b"\x06\x00")  # gripper is pre-operational
    entry = eventually(lambda: master.mock.control.can_journal(since), what="rpdo entry")[0]
    assert entry["kind"] == "rpdo" and entry["dropped"] == "not-operational"
    assert master.nodes["gripper"].sdo[0x6041].raw == SOD


def test_emcy_with_its_error_register_and_fault_reset_only_after_clear(master: Master) -> None:
    gripper, control = master.nodes["gripper"], master.mock.control
    sdo_walk(gripper, (0x06, RTSO), (0x07, SO), (0x0F, OE))
    control.inject("drive-emcy", drive="gripper", code=0x2310)
    emcy = eventually(lambda: master.heard["gripper"].emcys, what="EMCY")[0]
    assert (emcy.code, emcy.register, emcy.data) == (0x2310, 0x03, bytes(5))  # generic+current
    assert gripper.sdo[0x6041].raw == FAULT
    assert gripper.sdo[0x603F].raw == 0x2310 and gripper.sdo[0x1001].raw == 0x03
    assert (gripper.sdo[0x1003][0].raw, gripper.sdo[0x1003][1].raw) == (1, 0x2310)
    assert master.register(Reg.GRIPPER_STATE) == GripperState.FAULT
    assert control.drives()["gripper"]["emcy_code"] == 0x2310
    sdo_walk(gripper, (0x00, FAULT), (0x80, FAULT))  # refused while the fault is active
    control.clear("drive-emcy")
    assert gripper.sdo[0x6041].raw == FAULT  # clearing the cause is not a reset
    sdo_walk(gripper, (0x00, FAULT), (0x80, SOD))
    eventually(lambda: 0x0000 in master.heard["gripper"].emcy_codes(), what="EMCY reset")
    assert gripper.sdo[0x603F].raw == 0 and gripper.sdo[0x1001].raw == 0
    eventually(lambda: master.register(Reg.GRIPPER_STATE) != GripperState.FAULT)
    assert master.heard["conveyor"].emcys == []


def test_drive_fault_is_a_fault_by_statusword_alone(master: Master) -> None:
    conveyor, control = master.nodes["conveyor"], master.mock.control
    control.inject("drive-fault", drive="conveyor")
    assert conveyor.sdo[0x6041].raw == FAULT
    assert master.register(Reg.CONVEYOR_STATE) == ConveyorState.FAULT
    time.sleep(0.2)
    assert master.heard["conveyor"].emcys == []
    control.clear("drive-fault")
    sdo_walk(conveyor, (0x80, SOD))
    assert master.heard["conveyor"].emcys == []  # nothing was signalled, nothing to reset


def test_heartbeat_loss_stops_heartbeats_only(master: Master) -> None:
    conveyor, heard = master.nodes["conveyor"], master.heard["conveyor"]
    conveyor.nmt.state = "OPERATIONAL"
    master.mock.control.inject("drive-heartbeat-loss", drive="conveyor")
    time.sleep(0.3)  # a heartbeat already on its way may still arrive
    t_s = time.monotonic()
    assert conveyor.tpdo[1].wait_for_reception(1.0) is not None  # PDOs go on
    assert conveyor.sdo[0x6041].raw == SOD  # and SDO
    time.sleep(0.5)
    assert heard.states_since(t_s) == []
    assert master.heard["gripper"].states_since(t_s)  # the other drive beats on
    assert master.mock.control.drives()["conveyor"]["heartbeat"] is False
    master.mock.control.clear("drive-heartbeat-loss")
    eventually(lambda: 5 in heard.states_since(t_s), what="heartbeats back")
    assert master.mock.control.drives()["conveyor"]["heartbeat"] is True


def test_a_missing_drive_is_silent_and_boots_again_when_plugged_in(master: Master) -> None:
    conveyor, heard = master.nodes["conveyor"], master.heard["conveyor"]
    control = master.mock.control
    sdo_walk(conveyor, (0x06, RTSO))
    control.inject("drive-missing", drive="conveyor")
    started = time.monotonic()
    with pytest.raises(SdoCommunicationError):
        _ = conveyor.sdo[0x6041].raw
    assert time.monotonic() - started < 2.0
    t_s = time.monotonic()  # a heartbeat sent before the unplugging is in by now
    time.sleep(0.4)
    assert heard.states_since(t_s) == []
    assert master.register(Reg.CONVEYOR_STATE) == ConveyorState.FAULT
    assert control.drives()["conveyor"]["missing"] is True
    dropped = [e for e in control.can_journal(0) if e["dropped"] == "missing"]
    assert [e["sdo_command"] for e in dropped if e["od_index"] == 0x6041][:1] == ["upload"]
    control.clear("drive-missing")
    eventually(lambda: heard.states_since(t_s)[:2] == [0, 127], what="boot-up, pre-operational")
    assert conveyor.sdo[0x6041].raw == SOD  # it forgot it was ready to switch on
    eventually(lambda: master.register(Reg.CONVEYOR_STATE) == ConveyorState.STOPPED)


def test_the_conveyor_runs_with_the_cycle_only_when_its_drive_is_enabled(
    master: Master,
) -> None:
    conveyor, control = master.nodes["conveyor"], master.mock.control
    conveyor.nmt.state = "OPERATIONAL"
    sdo_walk(conveyor, (0x06, RTSO), (0x07, SO), (0x0F, OE))
    velocities: list[int] = []
    conveyor.tpdo[1].add_callback(
        lambda pdo: velocities.append(int(pdo["Velocity actual value"].raw))
    )
    control.inject("local-start", program=1)  # a cycle of 1 s, the conveyor moves in its start

    def running() -> dict[str, object] | None:
        if master.register(Reg.CONVEYOR_STATE) != ConveyorState.RUNNING:
            return None
        return control.drives()["conveyor"]

    drive = eventually(running, timeout_s=3, what="CONVEYOR_STATE running")
    assert drive["velocity_actual"] in (0, 1000)  # the conveyor phase may end in between
    eventually(lambda: 1000 in velocities, what="velocity actual 1000 in TPDO1")
    control.inject("drive-fault", drive="conveyor")
    assert master.register(Reg.CONVEYOR_STATE) == ConveyorState.FAULT
    control.clear("drive-fault")
    sdo_walk(conveyor, (0x80, SOD))
    eventually(lambda: master.register(Reg.CONVEYOR_STATE) != ConveyorState.FAULT)
    seen = set()
    deadline = time.monotonic() + 1.5  # more than a cycle: the conveyor phase comes by
    while time.monotonic() < deadline:
        seen.add(master.register(Reg.CONVEYOR_STATE))
        time.sleep(0.01)
    assert seen == {ConveyorState.STOPPED}
    assert control.drives()["conveyor"]["velocity_actual"] == 0
