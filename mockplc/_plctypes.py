"""The mock PLC's value types: how it is configured, what a control action answers, its counters."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from mockplc._journal import JOURNAL_CAPACITY
from mockplc._opcua_security import MockOpcUaSecurity
from mockplc._socketcand import DEFAULT_BUS_NAME


@dataclass(frozen=True, slots=True)
class MockPlcConfig:
    """Where the mock PLC listens and how it runs."""

    address: str = "127.0.0.1"
    port: int = 5020
    scan_period_ms: int = 10
    seed: int = 0
    # None: no OPC UA endpoint; 0: any free port. Served on `address`, behind its own fault proxy.
    opcua_port: int | None = None
    # None: no control socket; in-process users call `MockPlc.inject` directly.
    control_path: Path | None = None
    # None: the OPC UA endpoint is NoSecurity; else SignAndEncrypt only (`_opcua_security`).
    opcua_security: MockOpcUaSecurity | None = None
    # How many journal entries are kept; older ones are dropped, the index keeps counting.
    journal_capacity: int = JOURNAL_CAPACITY
    # None: the simulated drives run on the mock's own bus only; else the socketcand port
    # (0: any free port) on `address`, and the bus name its clients open.
    can_port: int | None = None
    can_bus_name: str = DEFAULT_BUS_NAME


@dataclass(frozen=True, slots=True)
class ControlReply:
    """Outcome of a control action; refusals (a safety reset with a cause left) are not errors."""

    ok: bool
    error: str = ""
    detail: Mapping[str, object] = field(default_factory=dict)

    def to_json(self) -> dict[str, object]:
        """The reply as the control protocol sends it."""
        reply: dict[str, object] = {"ok": self.ok, **self.detail}
        if self.error:
            reply["error"] = self.error
        return reply


@dataclass(frozen=True, slots=True)
class MockPlcStatistics:
    """Counters for diagnostics and tests."""

    scans: int
    scan_overruns: int
    requests_served: int
    writes_refused: int
    exceptions_injected: int
    connections_open: int
    connections_total: int
    connections_reset: int
    bytes_swallowed: int
    faults_active: int
