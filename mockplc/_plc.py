"""The running mock PLC: scan task, Modbus and OPC UA servers, fault proxies and control socket."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, replace
from pathlib import Path
from types import TracebackType
from typing import Self

from mockplc._canbus import CanFace
from mockplc._cell import CellEvent, CommandRecord, FieldInputs, SimulatedCell
from mockplc._control import ControlServer
from mockplc._faultargs import fault_spec, parse_fault_args
from mockplc._faults import FaultState
from mockplc._faulttypes import FaultError, FaultKind, FaultValue
from mockplc._journal import (
    STATUS_JOURNAL_ENTRIES,
    CommandJournal,
    JournalEntry,
)
from mockplc._opcua import OpcUaFace
from mockplc._plccontrol import answer_control
from mockplc._plctypes import ControlReply, MockPlcConfig, MockPlcStatistics
from mockplc._proxy import FaultProxy
from mockplc._registers import ConveyorState, Reg, decode_points
from mockplc._server import ModbusFace, bound_port, build_modbus_server

_log = logging.getLogger("mockplc")
# The internal pymodbus server is only ever reached through the proxy on the same host.
_INTERNAL_HOST = "127.0.0.1"


class MockPlc:
    """A mock cell PLC: a real Modbus TCP server over a simulated cell, with fault injection."""

    def __init__(
        self,
        config: MockPlcConfig | None = None,
        *,
        monotonic: Callable[[], float] = time.monotonic,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self._config = config or MockPlcConfig()
        if self._config.scan_period_ms < 1:
            raise ValueError("scan_period_ms must be at least 1")
        self._monotonic = monotonic
        self._wall_clock_ns = wall_clock_ns
        self._journal = CommandJournal(self._config.journal_capacity)
        self._faults = FaultState()
        self._cell = SimulatedCell(boot_s=monotonic(), seed=self._config.seed)
        self._face = ModbusFace(self._faults.exception_for_request)
        self._can: CanFace | None = None
        self._proxy: FaultProxy | None = None
        self._opcua: OpcUaFace | None = None
        self._opcua_proxy: FaultProxy | None = None
        self._runner: asyncio.Task[None] | None = None
        self._ready: asyncio.Future[None] | None = None
        self._scans = 0
        self._scan_overruns = 0

    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    @property
    def modbus_address(self) -> tuple[str, int]:
        """The public Modbus TCP endpoint (host, bound port)."""
        if self._proxy is None:
            raise RuntimeError("the mock PLC is not running")
        return self._config.address, self._proxy.port

    @property
    def opcua_address(self) -> tuple[str, int] | None:
        """The public OPC UA endpoint (host, bound port), None when not served."""
        if self._opcua_proxy is None:
            return None
        return self._config.address, self._opcua_proxy.port

    @property
    def opcua_endpoint(self) -> str | None:
        """The OPC UA endpoint URL, None when not served."""
        address = self.opcua_address
        return None if address is None else f"opc.tcp://{address[0]}:{address[1]}/"

    @property
    def can_address(self) -> tuple[str, int] | None:
        """The socketcand endpoint (host, bound port), None when not served."""
        return None if self._can is None else self._can.address

    @property
    def can_bus_name(self) -> str:
        """The CAN bus name socketcand clients open."""
        return self._config.can_bus_name

    @property
    def can(self) -> CanFace:
        """The simulated drives, their bus and its journal."""
        if self._can is None:
            raise RuntimeError("the mock PLC is not running")
        return self._can

    @property
    def control_path(self) -> Path | None:
        """The control socket, if one was configured."""
        return self._config.control_path

    async def start(self) -> None:
        """Start serving; returns once Modbus (and the control socket) listen."""
        if self._runner is not None:
            raise RuntimeError("the mock PLC was already started")
        loop = asyncio.get_running_loop()
        self._ready = loop.create_future()
        self._runner = asyncio.create_task(self._run(), name="mockplc")
        done, _ = await asyncio.wait(
            {self._ready, self._runner}, return_when=asyncio.FIRST_COMPLETED
        )
        if self._runner in done:
            runner, self._runner = self._runner, None
            runner.result()  # start-up failed: raise its error here
            raise RuntimeError("the mock PLC stopped during start-up")

    async def aclose(self) -> None:
        """Stop everything and release the ports and the socket; safe to call twice."""
        runner, self._runner = self._runner, None
        if runner is None:
            return
        runner.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await runner

    async def wait_closed(self) -> None:
        """Wait until the mock has stopped; raises the error it stopped on, if any."""
        runner = self._runner
        if runner is None:
            return
        await asyncio.wait({runner})
        if not runner.cancelled() and (error := runner.exception()) is not None:
            raise error

    async def _run(self) -> None:
        # Each resource is released in reverse order even when releasing another one fails.
        async with contextlib.AsyncExitStack() as resources:
            self._can = CanFace(
                host=self._config.address,
                port=self._config.can_port,
                bus_name=self._config.can_bus_name,
            )
            resources.push_async_callback(self._can.aclose)
            await self._can.start()
            # One scan before listening, so the very first read sees a valid image.
            self._scan_once()
            server = build_modbus_server(self._face, _INTERNAL_HOST, 0)
            await server.serve_forever(background=True)
            resources.push_async_callback(server.shutdown)
            self._proxy = FaultProxy(
                listen_host=self._config.address,
                listen_port=self._config.port,
                upstream_host=_INTERNAL_HOST,
                upstream_port=bound_port(server),
                link_faults=self._faults.link_faults,
            )
            resources.push_async_callback(self._proxy.aclose)
            await self._proxy.start()
            if self._config.opcua_port is not None:
                await self._start_opcua(resources, self._config.opcua_port)
            if self._config.control_path is not None:
                control = ControlServer(self._config.control_path, self.handle_control)
                resources.push_async_callback(control.aclose)
                await control.start()
            async with asyncio.TaskGroup() as group:
                group.create_task(self._scan_forever(), name="mockplc-scan")
                assert self._ready is not None
                self._ready.set_result(None)

    async def _start_opcua(self, resources: contextlib.AsyncExitStack, port: int) -> None:
        # The same memory behind a second face, and the same link faults in front of it.
        opcua = OpcUaFace(self._face, self._config.opcua_security)
        resources.push_async_callback(opcua.aclose)
        await opcua.start(_INTERNAL_HOST)
        self._opcua = opcua
        self._opcua_proxy = FaultProxy(
            listen_host=self._config.address,
            listen_port=port,
            upstream_host=_INTERNAL_HOST,
            upstream_port=opcua.port,
            link_faults=self._faults.link_faults,
            modbus_frames=False,
        )
        resources.push_async_callback(self._opcua_proxy.aclose)
        await self._opcua_proxy.start()

    @property
    def opcua_certificate(self) -> Path | None:
        """The secured OPC UA endpoint's certificate file; None when NoSecurity or off."""
        return None if self._opcua is None else self._opcua.certificate_path

    def _proxies(self) -> tuple[FaultProxy, ...]:
        return tuple(p for p in (self._proxy, self._opcua_proxy) if p is not None)

    async def _show(self) -> None:
        """Let the OPC UA face show what the last scan or write published."""
        if self._opcua is not None:
            await self._opcua.refresh()

    async def _scan_forever(self) -> None:
        loop = asyncio.get_running_loop()
        period_s = self._config.scan_period_ms / 1000
        # Never two scans closer than half a period: a host stall that wakes the loop late makes
        # that cycle late, not the next one follow it in a burst, as a PLC's cyclic task would not.
        min_gap_s = period_s / 2
        deadline = loop.time()
        last_scan_at: float | None = None
        while True:
            deadline += period_s
            if deadline < loop.time():
                # Late (a busy host): skip ahead rather than scan in a burst to catch up.
                self._scan_overruns += 1
                deadline = loop.time()
            if last_scan_at is not None:
                deadline = max(deadline, last_scan_at + min_gap_s)
            await asyncio.sleep(max(0.0, deadline - loop.time()))
            last_scan_at = loop.time()
            self._scan_once()
            await self._show()

    def _inputs(self, now_s: float) -> FieldInputs:
        inputs = self._faults.field_inputs(now_s)
        if self._can is None:
            return inputs
        conveyor, gripper = self._can.readiness()
        return replace(inputs, conveyor_drive=conveyor, gripper_drive=gripper)

    def _scan_once(self) -> None:
        now_s = self._monotonic()
        result = self._cell.scan(
            now_s,
            self._face.supervisor_requests(),
            self._inputs(now_s),
            self._faults.image_faults(),
        )
        self._face.publish(self._faults.published_status(result.status), result.speed_override_pct)
        if self._can is not None:
            # The cell's own image (not a garbage one published over it) runs the conveyor.
            running = result.status[Reg.CONVEYOR_STATE] == ConveyorState.RUNNING
            self._can.follow_cell(running)
        self._scans += 1
        for record in result.commands:
            self._journal_record(record, now_s)
        self._log_events(result.events)

    def _journal_record(self, record: CommandRecord, now_s: float) -> JournalEntry:
        # Stamped with the scan's own time: the moment the PLC acted, on the clock it acts by.
        return self._journal.record(
            record, wall_time_ns=self._wall_clock_ns(), monotonic_ns=round(now_s * 1e9)
        )

    @staticmethod
    def _log_events(events: tuple[CellEvent, ...]) -> None:
        for event in events:
            # Cycle completions are routine; everything else changes what an operator sees.
            level = logging.DEBUG if event.name == "cycle_completed" else logging.INFO
            _log.log(level, event.name, extra={"fields": dict(event.fields)})

    # -- observation -------------------------------------------------------------------------

    def registers(self) -> tuple[int, ...]:
        """The full register image as a client would read it now."""
        return self._face.snapshot()

    def active_faults(self) -> list[dict[str, object]]:
        """The faults in force, as the control protocol reports them."""
        now_s = self._monotonic()
        faults: list[dict[str, object]] = [
            {
                "kind": fault.kind.value,
                "args": dict(fault.args),
                "active_for_s": round(now_s - fault.since_s, 3),
            }
            for fault in self._faults.active()
        ]
        if self._cell.robot_fault_code:
            faults.append(
                {"kind": FaultKind.ROBOT_FAULT.value, "args": {"code": self._cell.robot_fault_code}}
            )
        return faults

    def status(self) -> dict[str, object]:
        """Faults, named registers, endpoint and counters, JSON-ready."""
        host, port = self.modbus_address
        opcua = self.opcua_address
        return {
            "modbus": {"address": host, "port": port, "unit": 1},
            "opcua": None if opcua is None else {"endpoint": self.opcua_endpoint},
            "can": self._can_status(),
            "faults": self.active_faults(),
            "registers": decode_points(self._face.snapshot()),
            "drives": [drive.to_json() for drive in self.can.snapshots()],
            "statistics": asdict(self.statistics()),
            "journal": {
                "total": self._journal.total,
                "newest": [e.to_json() for e in self._journal.newest(STATUS_JOURNAL_ENTRIES)],
            },
        }

    def _can_status(self) -> dict[str, object] | None:
        address = self.can_address
        if address is None:
            return None
        statistics = self.can.statistics()
        return {
            "address": address[0],
            "port": address[1],
            "bus": self.can_bus_name,
            "statistics": None if statistics is None else asdict(statistics),
        }

    def journal(self, since: int = 0) -> tuple[JournalEntry, ...]:
        """The journal entries with an index above `since` that are still kept, oldest first."""
        return self._journal.since(since)

    def statistics(self) -> MockPlcStatistics:
        """Counters since start."""
        proxy = self._proxy.statistics() if self._proxy is not None else None
        return MockPlcStatistics(
            scans=self._scans,
            scan_overruns=self._scan_overruns,
            requests_served=self._face.requests_served,
            writes_refused=self._face.writes_refused,
            exceptions_injected=self._face.exceptions_injected,
            connections_open=proxy.connections_open if proxy else 0,
            connections_total=proxy.connections_total if proxy else 0,
            connections_reset=proxy.connections_reset if proxy else 0,
            bytes_swallowed=proxy.bytes_swallowed if proxy else 0,
            faults_active=len(self.active_faults()),
        )

    # -- fault injection ---------------------------------------------------------------------

    async def inject(self, kind: str, **args: FaultValue) -> ControlReply:
        """Inject a fault or press a button (safety-reset, local-start); FaultError if bad."""
        return await self._inject(kind, args)

    async def _inject(self, kind: str, args: Mapping[str, object]) -> ControlReply:
        spec, parsed = parse_fault_args(kind, args)
        now_s = self._monotonic()
        fields: dict[str, object] = {"kind": kind, **parsed}
        if spec.kind is FaultKind.SAFETY_RESET:
            outcome = self._cell.press_safety_reset(self._inputs(now_s))
            if not outcome.accepted:
                causes = list(outcome.remaining_causes)
                _log.info("safety reset refused", extra={"fields": {"causes": causes}})
                return ControlReply(
                    False,
                    "safety reset refused, cause still present: " + "; ".join(causes),
                    {"refused": True, "remaining_causes": causes},
                )
            _log.info("safety reset", extra={"fields": {"was_required": outcome.was_required}})
            self._sense(now_s)
            await self._show()
            return ControlReply(True, detail={"was_required": outcome.was_required})
        if spec.kind is FaultKind.LOCAL_START:
            program = parsed.get("program")
            return await self._start_locally(None if program is None else int(program), now_s)
        _log.info("fault injected", extra={"fields": fields})
        if spec.kind is FaultKind.ROBOT_FAULT:
            self._log_events(self._cell.raise_robot_fault(int(parsed["code"])))
        else:
            self._faults.activate(spec, parsed, now_s)
            self._apply_drive_faults()
        self._sense(now_s)
        await self._show()
        if spec.kind is FaultKind.DROP_LINK:
            for proxy in self._proxies():
                await proxy.drop_link()
        return ControlReply(True)

    async def _start_locally(self, program: int | None, now_s: float) -> ControlReply:
        # The panel reads the inputs as they are now, so a trip since the last scan counts.
        self._sense(now_s)
        outcome = self._cell.start_locally(now_s, program)
        entry = self._journal_record(outcome.record, now_s)
        self._log_events(outcome.events)
        self._sense(now_s)
        await self._show()
        detail: dict[str, object] = {"program": outcome.record.program, "index": entry.index}
        if outcome.accepted:
            return ControlReply(True, detail=detail)
        return ControlReply(
            False,
            f"local start refused: {outcome.refusal}",
            {"refused": True, "result": outcome.record.result.name, **detail},
        )

    def _sense(self, now_s: float) -> None:
        # The safety PLC sees an input change at once, so even an e-stop cleared again before
        # the next scan has latched its trip, as the real (mechanically latching) button would;
        # and a client reads the effect of an injection without waiting for the next scan.
        result = self._cell.sense(now_s, self._inputs(now_s), self._faults.image_faults())
        self._face.publish(self._faults.published_status(result.status), result.speed_override_pct)
        self._log_events(result.events)

    async def clear(self, kind: str) -> ControlReply:
        """Remove every instance of one fault kind; FaultError for an unknown kind."""
        spec = fault_spec(kind)
        if spec.momentary:
            raise FaultError(f"{kind} is a momentary button press; there is nothing to clear")
        if spec.kind is FaultKind.ROBOT_FAULT:
            was_active = bool(self._cell.robot_fault_code)
            self._cell.clear_robot_fault()
        else:
            was_active = self._faults.clear(spec.kind)
        await self._after_clear()
        _log.info("fault cleared", extra={"fields": {"kind": kind, "was_active": was_active}})
        return ControlReply(True, detail={"was_active": was_active})

    async def clear_all(self) -> ControlReply:
        """Remove every fault; never presses the safety-reset button."""
        kinds = [kind.value for kind in self._faults.clear_all()]
        if self._cell.robot_fault_code:
            self._cell.clear_robot_fault()
            kinds.append(FaultKind.ROBOT_FAULT.value)
        await self._after_clear()
        _log.info("all faults cleared", extra={"fields": {"kinds": kinds}})
        return ControlReply(True, detail={"cleared": kinds})

    def _apply_drive_faults(self) -> None:
        if self._can is not None:
            self._can.apply_faults(self._faults.active())

    async def _after_clear(self) -> None:
        self._apply_drive_faults()
        self._sense(self._monotonic())
        await self._show()
        if not self._faults.link_faults().link_down:
            for proxy in self._proxies():
                await proxy.restore_link()

    # -- control protocol --------------------------------------------------------------------

    async def handle_control(self, request: Mapping[str, object]) -> dict[str, object]:
        """Answer one control-protocol request (see docs/mockplc.md)."""
        return await answer_control(self, request)

    async def inject_from_json(self, kind: str, args: Mapping[str, object]) -> ControlReply:
        """`inject` with arguments as the control protocol carries them (checked here)."""
        return await self._inject(kind, args)

    @property
    def journal_total(self) -> int:
        """The index of the newest command journal entry, 0 when none."""
        return self._journal.total
