"""The mock's socketcand endpoint, read by a client written from the protocol alone.

One served mock for the module; every test starts from cleared faults and freshly reset drives.
"""

from __future__ import annotations

import itertools
import statistics
import threading
import time
from collections.abc import Iterator

import pytest

from tests.mockplc.conftest import ServedCanMock
from tests.mockplc.socketcand_client import Frame, RawCanClient

pytestmark = pytest.mark.timeout(60)

HEARTBEAT_S = 0.1  # 0x1017 default in the mock's EDS
SOD, RTSO, SO, OE = 0x0250, 0x0231, 0x0233, 0x0237


def raw_client(mock: ServedCanMock) -> RawCanClient:
    client = RawCanClient(mock.can_host, mock.can_port)
    client.open_raw(mock.can_bus)
    return client


@pytest.fixture
def bus(can_mock: ServedCanMock) -> Iterator[RawCanClient]:
    """A raw-mode client on freshly reset drives (both booted, pre-operational)."""
    can_mock.control.clear(everything=True)
    with raw_client(can_mock) as client:
        client.send(0x000, bytes([0x81, 0]))  # reset node, every node
        client.wait_for_each({(0x702, b"\x00"), (0x703, b"\x00")})
        yield client


def test_greeting_and_an_unknown_bus(can_mock: ServedCanMock) -> None:
    with RawCanClient(can_mock.can_host, can_mock.can_port) as client:
        client.expect(b"< hi >")
        client.command("open can9")
        assert client.next_element().startswith(b"< error ")
        assert client.next_element() == b""  # and the server ends the connection
    with RawCanClient(can_mock.can_host, can_mock.can_port) as client:
        client.expect(b"< hi >")
        client.command("echo")
        client.expect(b"< echo >")


def test_heartbeats_of_both_drives_at_the_0x1017_period(bus: RawCanClient) -> None:
    frames = bus.frames(1.5)
    for node in (2, 3):
        beats = [f for f in frames if f.can_id == 0x700 + node]
        assert {f.data for f in beats} == {b"\x7f"}  # pre-operational
        # 15 expected; wide bounds, a loaded 2-core machine delays some.
        assert 8 <= len(beats) <= 20, len(beats)
        gaps = [b.time_s - a.time_s for a, b in itertools.pairwise(beats)]
        assert 0.6 * HEARTBEAT_S <= statistics.median(gaps) <= 2 * HEARTBEAT_S, gaps
    assert not [f for f in frames if f.can_id in (0x182, 0x183)]  # no PDOs in pre-operational


def test_nmt_start_gives_cyclic_tpdos_with_the_statusword_and_stop_ends_them(
    bus: RawCanClient,
) -> None:
    bus.send(0x000, bytes([0x01, 0]))  # start every node
    frames = bus.frames(1.0)
    for node in (2, 3):
        tpdos = [f for f in frames if f.can_id == 0x180 + node]
        assert len(tpdos) >= 8, len(tpdos)  # 0x1800:5 = 50 ms: about 20
        assert {int.from_bytes(f.data[:2], "little") for f in tpdos} == {SOD}
        assert {f.data[2] for f in tpdos} == {3}  # modes of operation display: profile velocity
        assert [f for f in frames if f.can_id == 0x700 + node][-1].data == b"\x05"
    bus.send(0x000, bytes([0x02, 3]))  # stop the gripper alone
    bus.wait_for(0x703, data=b"\x04")
    later = bus.frames(0.5)
    assert not [f for f in later if f.can_id == 0x183]
    assert [f for f in later if f.can_id == 0x182]


def test_controlword_by_rpdo_moves_the_statusword_in_the_tpdo(bus: RawCanClient) -> None:
    bus.send(0x000, bytes([0x01, 2]))
    for controlword, statusword in ((0x06, RTSO), (0x07, SO), (0x0F, OE), (0x00, SOD)):
        bus.send(0x202, controlword.to_bytes(2, "little"))
        deadline = time.monotonic() + 2
        while True:
            frame = bus.wait_for(0x182)
            if int.from_bytes(frame.data[:2], "little") == statusword:
                break
            assert time.monotonic() < deadline, f"no statusword 0x{statusword:04X}"


def test_boot_up_frames_on_a_reset_and_the_drive_state_back_to_switch_on_disabled(
    bus: RawCanClient, can_mock: ServedCanMock
) -> None:
    bus.send(0x000, bytes([0x01, 3]))
    bus.send(0x203, (0x06).to_bytes(2, "little"))
    bus.wait_for(0x183, data=RTSO.to_bytes(2, "little") + b"\x03" + bytes(4))
    bus.send(0x000, bytes([0x82, 3]))  # reset communication, gripper
    bus.wait_for(0x703, data=b"\x00")
    assert bus.wait_for(0x703).data == b"\x7f"
    gripper = can_mock.control.drives()["gripper"]
    assert gripper["nmt_state"] == "PRE-OPERATIONAL"
    assert gripper["state"] == "SWITCH ON DISABLED" and gripper["statusword"] == SOD


def test_a_frame_from_one_client_reaches_the_others_and_never_its_sender(
    bus: RawCanClient, can_mock: ServedCanMock
) -> None:
    with raw_client(can_mock) as other:
        bus.send(0x123, b"\x01\xf1")
        frame = other.wait_for(0x123)
        assert frame.data == b"\x01\xf1"
        assert not [f for f in bus.frames(0.3) if f.can_id == 0x123]


def test_hostile_clients_leave_the_server_and_the_other_clients_unharmed(
    bus: RawCanClient, can_mock: ServedCanMock
) -> None:
    with RawCanClient(can_mock.can_host, can_mock.can_port) as garbage:
        garbage.expect(b"< hi >")
        garbage.sock.sendall(b"\x00\xff garbage >>> < send zz 9 1 > < bogus > < open can0 ")
        garbage.sock.sendall(
            b"> < rawmode > < send 7ff 3 1 2 > < send 7ff 2 1 2 > < send 800 1 0 >"
        )
        for _ in ("send before open", "bogus"):
            assert garbage.next_element() == b"< error unknown command >"
        garbage.expect(b"< ok >")
        garbage.expect(b"< ok >")
        assert bus.wait_for(0x7FF).data == b"\x01\x02"  # the one valid send got through
        assert not [f for f in bus.frames(0.2) if f.can_id in (0x7FF, 0x800)]
    with RawCanClient(can_mock.can_host, can_mock.can_port) as long_line:
        long_line.expect(b"< hi >")
        long_line.sock.sendall(b"< " + b"A" * 8000)
        assert long_line.next_element().startswith(b"< error")
        assert long_line.next_element() == b""
    silent = raw_client(can_mock)  # never reads again
    drained: list[Frame] = []

    def drain() -> None:
        deadline, flooded = time.monotonic() + 15, 0
        while flooded < 20_000 and time.monotonic() < deadline:
            batch = bus.frames(0.2)
            drained.extend(batch)
            flooded += sum(f.can_id == 0x321 for f in batch)

    reader = threading.Thread(target=drain)
    reader.start()
    flood = "".join(f"< send 321 8 {i & 0xFF:x} 0 0 0 0 0 0 0 >" for i in range(20_000))
    with raw_client(can_mock) as flooder:
        flooder.sock.sendall(flood.encode())
        # The server drops the client that does not read; the one that reads keeps its frames.
        deadline = time.monotonic() + 20
        while not socketcand_statistics(can_mock)["clients_dropped"]:
            assert time.monotonic() < deadline, "the client that never reads was not dropped"
            time.sleep(0.1)
        reader.join()  # before the flooder closes: its close would reset what is still unread
    silent.close()
    assert sum(f.can_id == 0x321 for f in drained) == 20_000  # every frame, none lost
    assert bus.wait_for(0x702, timeout_s=2).data == b"\x7f"
    with raw_client(can_mock) as late:
        assert late.wait_for(0x703, timeout_s=2).data == b"\x7f"


def socketcand_statistics(mock: ServedCanMock) -> dict[str, int]:
    can = mock.control.request({"op": "status"})["can"]
    assert isinstance(can, dict) and isinstance(can["statistics"], dict), can
    return can["statistics"]


def test_clients_past_the_cap_are_refused_and_served_again_when_one_leaves(
    bus: RawCanClient, can_mock: ServedCanMock
) -> None:
    clients = []
    try:
        while True:  # the server serves 16 at once; `bus` is one of them
            client = RawCanClient(can_mock.can_host, can_mock.can_port)
            clients.append(client)
            greeting = client.next_element()
            if greeting != b"< hi >":
                break
            assert len(clients) < 16, "no cap on clients"
        assert greeting == b"< error too many clients >"
        assert client.next_element() == b""
        assert len(clients) == 16  # 15 served beside `bus`, the 16th refused
        clients.pop().close()
        clients.pop().close()
        deadline = time.monotonic() + 3
        while True:  # the server learns of the close a moment later
            with RawCanClient(can_mock.can_host, can_mock.can_port) as again:
                if again.next_element() == b"< hi >":
                    break
            assert time.monotonic() < deadline, "a client that left still counts"
            time.sleep(0.05)
        assert bus.wait_for(0x702).data == b"\x7f"
    finally:
        for client in clients:
            client.close()
