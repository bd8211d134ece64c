"""A test's hands on the mock PLC: its control socket and a plain Modbus read, both real."""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass

from pymodbus.client import ModbusTcpClient


@dataclass
class MockPlc:
    """The running mock PLC of a test cell."""

    control_path: str
    host: str
    port: int

    def request(self, message: dict[str, object]) -> dict[str, object]:
        """One request on the control socket."""
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
            conn.settimeout(5)
            conn.connect(self.control_path)
            conn.sendall(json.dumps(message).encode() + b"\n")
            data = b""
            while not data.endswith(b"\n"):
                chunk = conn.recv(65536)
                if not chunk:
                    break
                data += chunk
        answer = json.loads(data)
        assert isinstance(answer, dict)
        return answer

    def inject(self, kind: str, **args: object) -> dict[str, object]:
        """Inject a fault; fails the test if the mock refuses."""
        answer = self.request({"op": "inject", "kind": kind, "args": args})
        assert answer.get("ok"), answer
        return answer

    def clear(self, kind: str = "", *, everything: bool = False) -> dict[str, object]:
        """Clear one fault or all of them."""
        message: dict[str, object] = {"op": "clear", "kind": kind}
        if everything:
            message = {"op": "clear", "all": True}
        answer = self.request(message)
        assert answer.get("ok"), answer
        return answer

    def journal(self, since: int = 0) -> list[dict[str, object]]:
        """The commands the mock executed, entries with an index above `since`, oldest first."""
        answer = self.request({"op": "journal", "since": since})
        assert answer.get("ok"), answer
        entries = answer["entries"]
        assert isinstance(entries, list) and all(isinstance(e, dict) for e in entries), answer
        return entries

    def can_journal(self, since: int = 0) -> list[dict[str, object]]:
        """The frames the simulated drives received, entries with an index above `since`."""
        answer = self.request({"op": "can-journal", "since": since})
        assert answer.get("ok"), answer
        entries = answer["entries"]
        assert isinstance(entries, list) and all(isinstance(e, dict) for e in entries), answer
        return entries

    def can_journal_next(self) -> int:
        """The index of the newest CAN journal entry: the `since` that skips what came before."""
        answer = self.request({"op": "can-journal", "since": 0})
        assert answer.get("ok"), answer
        next_index = answer["next"]
        assert isinstance(next_index, int), answer
        return next_index

    def drives(self) -> dict[str, dict[str, object]]:
        """The simulated drives' states, by drive name."""
        answer = self.request({"op": "drives"})
        assert answer.get("ok"), answer
        drives = answer["drives"]
        assert isinstance(drives, list), answer
        return {str(drive["name"]): drive for drive in drives}

    def registers(self, address: int, count: int) -> list[int]:
        """Read holding registers with a plain synchronous Modbus client."""
        client = ModbusTcpClient(self.host, port=self.port, timeout=1, retries=0)
        try:
            assert client.connect(), "mock PLC not reachable"
            response = client.read_holding_registers(address, count=count, device_id=1)
            assert not response.isError(), response
            return list(response.registers)
        finally:
            client.close()
